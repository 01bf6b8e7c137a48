"""The closed-loop state machine against a fake robot and a scripted observer."""

import itertools
from dataclasses import replace

import numpy as np
import pytest

from navigator import loop as L
from navigator.errors import RobotError

MM_PER_PX = 0.5


def straight_plan(n=5, step_mm=4.0):
    """Nodes along +z every step_mm, steps inserting the guidewire by step_mm each."""
    nodes = [{"point": [0.0, 0.0, i * step_mm], "normal": [1, 0, 0], "face": 0,
              "primitive": "start" if i == 0 else "glide"} for i in range(n)]
    steps = []
    for i in range(n - 1):
        ab = dict.fromkeys(L.AXES, 0.0)
        ab["guidewire_insertion_mm"] = (i + 1) * step_mm
        rel = dict.fromkeys(L.AXES, 0.0)
        rel["guidewire_insertion_mm"] = step_mm
        steps.append({"index": i, "primitive": "glide", "absolute": ab, "relative": rel})
    return {"nodes": nodes, "steps": steps}


def project(points):
    """Orthographic test camera: x, z in mm -> px at MM_PER_PX."""
    p = np.atleast_2d(np.asarray(points, float))
    return np.stack([p[:, 0], p[:, 2]], axis=1) / MM_PER_PX


class FakeRobot:
    def __init__(self, fail_on_move=None, interrupt_on_move=None):
        self.moves, self.held = [], False
        self.fail_on_move, self.interrupt_on_move = fail_on_move, interrupt_on_move
        self.insertion = 0.0

    def move(self, target, move_id):
        if len(self.moves) == self.fail_on_move:
            raise RobotError("ALARM:1 hard limit during move " + move_id)
        if len(self.moves) == self.interrupt_on_move:
            raise KeyboardInterrupt
        self.moves.append((move_id, target))
        self.insertion = target.guidewire_insertion_mm

    def wait_idle(self, timeout_s):
        return None

    def hold(self):
        self.held = True


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class TipFollowsInsertion:
    """The tip is where the insertion says, scaled by `gain` (slip) plus a lateral offset."""

    def __init__(self, robot, clock, gain=1.0, lateral_mm=0.0, visible=lambda i: True,
                 frames=lambda i: True, dt=0.05):
        self.robot, self.clock, self.gain, self.lateral = robot, clock, gain, lateral_mm
        self.visible, self.frames, self.dt, self.i = visible, frames, dt, 0

    def observe(self, after):
        self.clock.t += self.dt
        self.i += 1
        if not self.frames(self.i):
            return L.Observation(self.clock.t, False, event="timeout")
        if not self.visible(self.i):
            return L.Observation(self.clock.t, False, frame_index=self.i, arrival=self.clock.t)
        tip = np.array([self.lateral, 0.0, self.gain * self.robot.insertion])
        return L.Observation(self.clock.t, True, project(tip)[0], tip, self.i, self.clock.t)


def back_on_route(obs, catheter_gap_mm=None):
    """A replan that brings `obs`'s tip back onto the route: 4 steps on from the start, the
    catheter following 10 mm behind (its plan insertions catheter_gap_mm behind the wire's,
    None: 0)."""
    def replan(start_mm, direction):
        obs.lateral = 0.0
        plan = straight_plan(n=5)
        plan["execution"] = {"follow_gap_mm": 10.0}
        for n in plan["nodes"]:
            n["point"][2] += start_mm[2]
        for s in plan["steps"] if catheter_gap_mm is not None else ():
            s["absolute"]["catheter_insertion_mm"] = max(
                0.0, s["absolute"]["guidewire_insertion_mm"] - catheter_gap_mm)
        return plan

    return replan


def make_loop(robot, observer, clock, plan=None, replan=None, in_wrong_branch=None, **limits):
    plan = plan or straight_plan()
    goal = np.asarray(plan["nodes"][-1]["point"], float)
    return L.NavigationLoop(
        robot, observer, plan, project, MM_PER_PX,
        at_goal=lambda tip_mm, tip_px: tip_mm is not None and np.linalg.norm(tip_mm - goal) < 0.5,
        replan=replan, limits=L.LoopLimits(**limits), clock=clock,
        in_wrong_branch=in_wrong_branch)


def test_perfect_execution_reaches_goal_without_corrections_and_no_motion_repeats():
    clock, robot = Clock(), FakeRobot()
    out = make_loop(robot, TipFollowsInsertion(robot, clock), clock).run()
    assert out.stop == L.GOAL and out.success
    assert out.corrections == 0 and out.replans == 0
    ids = [m[0] for m in robot.moves]
    targets = [m[1] for m in robot.moves]
    assert len(set(ids)) == len(ids) == 4
    assert len(set(targets)) == len(targets)
    assert not robot.held


def test_a_tip_in_the_goal_region_but_short_of_the_routes_end_is_not_at_the_goal_yet():
    """A target vessel running along the beam projects a tip short of the goal inside the
    goal ball: at_goal alone is not the goal; the tip must also be within goal_mm of the
    route's end along the projected route, else the last step's lag is corrected."""
    plan = straight_plan(n=5)  # nodes at z = 0, 4, ..., 16 mm
    pts = L.node_centres(plan)

    def at_last_step(z, **limits):
        tip = np.array([0.0, 0.0, z])
        obs = L.Observation(0.0, True, project(tip)[0], tip, 0, 0.0)
        return L.decide(obs, project(pts[4])[0], pts[4], pts, 4, MM_PER_PX,
                        L.LoopLimits(**limits), L.LoopState(), 0.0, True, True, project(pts),
                        2.0)

    assert at_last_step(16.0 - 1.5).kind == "goal"
    short = at_last_step(16.0 - 3.0)
    assert short.kind == "correct" and short.shortfall_mm > 0
    assert at_last_step(16.0 - 3.0, goal_mm=float("inf")).kind == "goal"  # the rule off


def test_the_loop_pushes_a_slipping_tip_from_the_goal_balls_edge_to_the_goal():
    """The goal ball (5 mm around the route's end, judged on the tip alone) is entered at
    its edge; the loop goes on correcting until the tip is within goal_mm of the end."""
    end = 16.0

    def run(**limits):
        clock, robot = Clock(), FakeRobot()
        loop = make_loop(robot, TipFollowsInsertion(robot, clock, gain=0.7), clock,
                         correct_mm=2.0, **limits)
        loop.at_goal = lambda tip_mm, tip_px: abs(tip_mm[2] - end) <= 5.0
        out = loop.run()
        return out, 0.7 * robot.insertion

    out, tip_z = run()
    assert out.stop == L.GOAL and end - tip_z <= 2.0 + 1e-9
    out_off, tip_off = run(goal_mm=float("inf"))
    assert out_off.stop == L.GOAL and end - tip_off > 2.0  # stopped at the ball's edge


class TipHeldAt(TipFollowsInsertion):
    """The tip follows the insertion up to `held_z` mm, where the wall holds it."""

    def __init__(self, robot, clock, held_z):
        super().__init__(robot, clock)
        self.held_z = held_z

    def observe(self, after):
        obs = super().observe(after)
        tip = np.array([0.0, 0.0, min(self.robot.insertion, self.held_z)])
        return L.Observation(obs.timestamp, True, project(tip)[0], tip, obs.frame_index,
                             obs.arrival)


def test_a_tip_held_short_in_the_goal_region_is_at_the_goal_once_goal_stall_mm_is_fed():
    """A tip held 3 mm short of the route's end (goal_mm 2) inside the goal ball: the last
    step's corrections feed wire it does not follow; once goal_stall_mm more has been fed
    than it advanced, it is at the goal (pushed on, it only buckles the wire)."""
    end = 16.0

    def run(**limits):
        clock, robot = Clock(), FakeRobot()
        loop = make_loop(robot, TipHeldAt(robot, clock, end - 3.0), clock, **limits)
        loop.at_goal = lambda tip_mm, tip_px: abs(tip_mm[2] - end) <= 5.0
        return loop.run(), robot

    out, robot = run(goal_stall_mm=8.0)
    assert out.stop == L.GOAL and "held there" in out.reason
    fed = robot.insertion - 12.0  # since the tip was last on schedule, at node 3
    assert 8.0 < fed - 1.0 <= 8.0 + 0.6 * 3.0 + 1e-9  # it advanced 1 mm; one correction more
    out_off, robot_off = run(goal_stall_mm=float("inf"))
    assert out_off.stop == L.STEPS_EXHAUSTED  # the final corrections all spent on it
    assert out_off.corrections == L.LoopLimits().final_corrections
    assert robot_off.insertion > robot.insertion + 10.0


class StandInAtTheEnd(TipFollowsInsertion):
    """The tip follows the insertion; once the wire is in by `from_mm`, perception reports a
    stand-in at `at_z` mm (meta tip_from `tip_from`: "catheter_end" where only the
    catheter's end was seen, "wire" where the wire's own tip was)."""

    def __init__(self, robot, clock, from_mm, at_z, tip_from):
        super().__init__(robot, clock)
        self.from_mm, self.at_z, self.tip_from = from_mm, at_z, tip_from

    def observe(self, after):
        obs = super().observe(after)
        if self.robot.insertion < self.from_mm:
            return obs
        tip = np.array([0.0, 0.0, self.at_z])
        return L.Observation(obs.timestamp, True, project(tip)[0], tip, obs.frame_index,
                             obs.arrival, meta={"tip_from": self.tip_from})


def test_a_goal_is_claimed_on_the_wires_own_tip_never_on_the_catheters_end_in_its_place():
    """Vertebral RCCA 217 (held-out 216-221) claimed a goal on a frame where only the
    catheter was seen and its end stood in for the tip, well behind the true tip: the
    goal region holds that end, but the goal needs the wire's tip seen there."""
    def run(tip_from):
        clock, robot = Clock(), FakeRobot()
        loop = make_loop(robot, StandInAtTheEnd(robot, clock, 16.0, 15.0, tip_from), clock)
        loop.at_goal = lambda tip_mm, tip_px: abs(tip_mm[2] - 16.0) <= 5.0
        return loop.run(), [d["kind"] for d in loop.decisions]

    out, kinds = run("wire")
    assert out.stop == L.GOAL and kinds[-1] == "goal"  # 1 mm short of the end (goal_mm 2)
    out, kinds = run("catheter_end")
    assert out.stop == L.STEPS_EXHAUSTED and "goal" not in kinds
    at_goal = lambda tip_mm, tip_px: True
    obs = L.Observation(0.0, True, np.zeros(2), np.zeros(3), meta={"tip_from": "catheter_end"})
    assert not L.goal_seen(obs, at_goal)
    assert L.goal_seen(replace(obs, meta={"tip_from": "wire"}), at_goal)
    assert L.goal_seen(replace(obs, meta={}), at_goal)  # observers that do not say
    assert not L.goal_seen(replace(obs, found=False), at_goal)


def test_insertion_slip_is_corrected_by_extra_insertion_and_reaches_goal():
    clock, robot = Clock(), FakeRobot()
    out = make_loop(robot, TipFollowsInsertion(robot, clock, gain=0.8), clock,
                    correct_mm=0.5, replan_mm=3.0, corrections_per_step=3).run()
    assert out.stop == L.GOAL
    assert out.corrections >= 1
    assert robot.moves[-1][1].guidewire_insertion_mm > 16.0  # inserted more than planned
    assert len({m[0] for m in robot.moves}) == len(robot.moves)


def test_no_wire_is_sent_beyond_the_routes_full_insertion_plus_max_overfeed_mm():
    """The slipping tip above needs the wire about 4 mm past the route's full 16 mm; with
    2 mm allowed the loop holds before sending that step."""
    clock, robot = Clock(), FakeRobot()
    out = make_loop(robot, TipFollowsInsertion(robot, clock, gain=0.8), clock,
                    correct_mm=0.5, replan_mm=3.0, corrections_per_step=3,
                    max_overfeed_mm=2.0).run()
    assert out.stop == L.OVERFEED and robot.held
    assert "beyond the route's full insertion" in out.reason
    assert max(m[1].guidewire_insertion_mm for m in robot.moves) <= 16.0 + 2.0


def test_tip_lost_longer_than_limit_holds_with_reason():
    """A tip that stays hidden in the view: two looks (turns in place), then one retry
    (max_hidden_retries), then the hold."""
    clock, robot = Clock(), FakeRobot()
    obs = TipFollowsInsertion(robot, clock, visible=lambda i: i < 2)
    out = make_loop(robot, obs, clock, tip_lost_s=0.5).run()
    assert out.stop == L.TIP_LOST and robot.held
    assert "not seen" in out.reason
    acts = [d for d in out.decisions if d["kind"] != "continue"]
    assert [d["kind"] for d in acts] == ["look", "look", "retry", "hold"]
    assert "after 2 looks: retract and rotate" in acts[2]["reason"]
    out = make_loop(robot, TipFollowsInsertion(robot, clock, visible=lambda i: i < 2), clock,
                    tip_lost_s=0.5, max_hidden_retries=0).run()
    assert [d["kind"] for d in out.decisions if d["kind"] != "continue"] == ["look", "look", "hold"]


def test_a_tip_hidden_after_its_looks_is_drawn_into_the_catheter_and_found_again():
    """Hidden past 20 mm (the wire hooked back along the catheter) until the wire is drawn
    into the catheter: the hidden-tip retry pulls both tools back, sheathes the wire,
    turns and re-advances, the tip shows again, and the run reaches the goal; the count
    restarts once the tip is seen."""
    clock, robot = Clock(), RollRobot()
    plan = straight_plan(n=11)
    plan["execution"] = {"follow_gap_mm": 6.0}
    for st in plan["steps"]:
        st["absolute"]["catheter_insertion_mm"] = max(
            0.0, st["absolute"]["guidewire_insertion_mm"] - 6.0)

    class HookedUntilSheathed(TipFollowsInsertion):
        def observe(self, after):
            sheathed = any(m.guidewire_insertion_mm <= m.catheter_insertion_mm
                           and m.guidewire_insertion_mm > 0 for _mid, m in robot.moves)
            self.visible = lambda i: robot.insertion <= 20.0 or sheathed
            return super().observe(after)

    loop = make_loop(robot, HookedUntilSheathed(robot, clock), clock, plan=plan,
                     tip_lost_s=0.3)
    out = loop.run()
    assert out.stop == L.GOAL
    acts = [d["kind"] for d in out.decisions if d["kind"] not in ("continue", "correct")]
    assert acts[:3] == ["look", "look", "retry"]
    ids = [mid for mid, _m in robot.moves]
    sheathe = next(i for i, mid in enumerate(ids) if "-sheathe-" in mid)
    back, sheathed = robot.moves[sheathe - 1][1], robot.moves[sheathe][1]
    assert "-back" in ids[sheathe - 1] and "-turn-" in ids[sheathe + 1]
    assert sheathed.guidewire_insertion_mm == pytest.approx(back.catheter_insertion_mm)
    assert sheathed.catheter_insertion_mm == back.catheter_insertion_mm
    assert loop.state.hidden_retries == 0


def test_the_queued_logging_is_done_while_the_loop_coasts_on_a_missed_tip():
    """Frames 3-8 miss the tip: the loop waits for it without a command, and does the
    queued logging (idle) after each missed frame, so that none piles up to delay the
    command that follows the coast (the recording drains a full queue inside a frame)."""
    clock, robot, calls = Clock(), FakeRobot(), []
    obs = TipFollowsInsertion(robot, clock, visible=lambda i: not 3 <= i <= 8)
    seen = obs.observe
    obs.observe = lambda after: (calls.append("observe"), seen(after))[1]
    loop = make_loop(robot, obs, clock)
    loop.idle = lambda: calls.append("idle")
    assert loop.run().stop == L.GOAL
    observes = [i for i, c in enumerate(calls) if c == "observe"]
    coast = observes[2:8]  # the six missed frames, each followed by the next observe
    assert all(calls[i + 1] == "idle" for i in coast)


def test_no_frames_longer_than_limit_holds():
    clock, robot = Clock(), FakeRobot()
    obs = TipFollowsInsertion(robot, clock, frames=lambda i: i < 3)
    out = make_loop(robot, obs, clock, no_frame_s=0.3, tip_lost_s=5.0).run()
    assert out.stop == L.NO_FRAME and robot.held


def test_deviation_beyond_limit_holds_without_further_motion():
    clock, robot = Clock(), FakeRobot()
    obs = TipFollowsInsertion(robot, clock, lateral_mm=12.0)  # 9 mm outside the 3 mm corridor
    out = make_loop(robot, obs, clock, max_deviation_mm=8.0).run()
    assert out.stop == L.DEVIATION and robot.held
    assert len(robot.moves) == 1


def test_robot_fault_holds_and_reports_the_controller_message():
    clock, robot = Clock(), FakeRobot(fail_on_move=2)
    out = make_loop(robot, TipFollowsInsertion(robot, clock), clock).run()
    assert out.stop == L.ROBOT_FAULT and robot.held
    assert "ALARM:1" in out.reason


def test_ctrl_c_holds_the_robot():
    clock, robot = Clock(), FakeRobot(interrupt_on_move=1)
    out = make_loop(robot, TipFollowsInsertion(robot, clock), clock).run()
    assert out.stop == L.USER_INTERRUPT and robot.held


def test_large_deviation_replans_from_observed_tip_and_rebases_steps():
    clock, robot = Clock(), FakeRobot()
    obs = TipFollowsInsertion(robot, clock, lateral_mm=4.0)
    calls = []

    def replan(start_mm, direction):
        calls.append(start_mm.copy())
        obs.lateral = 0.0  # the new plan starts where the tip is: no lateral offset any more
        plan = straight_plan(n=5)  # from the tip at z=4 to the original goal at z=20
        for n in plan["nodes"]:
            n["point"][2] += start_mm[2]
        return plan

    out = make_loop(robot, obs, clock, replan=replan, plan=straight_plan(n=6, step_mm=4.0),
                    max_retries=0).run()
    assert calls[0][2] == pytest.approx(4.0)
    assert len(calls) == 1 and out.replans == 1
    assert out.stop == L.GOAL
    # first move of the new plan goes beyond the insertion at which we replanned
    assert robot.moves[1][1].guidewire_insertion_mm == pytest.approx(8.0)


def test_replan_that_finds_nothing_stops_with_plan_failed():
    clock, robot = Clock(), FakeRobot()
    obs = TipFollowsInsertion(robot, clock, lateral_mm=4.0)
    events = []
    loop = make_loop(robot, obs, clock, replan=lambda s, d: None, max_retries=1, max_replans=3)
    loop.sink = events.append
    out = loop.run()
    assert out.stop == L.PLAN_FAILED and robot.held
    # before giving up, the rolls were searched again from turned bases, bounded by max_replans
    again = [e for e in events if e["type"] == "search_again"]
    assert len(again) >= 1 and out.replans >= 3
    first = events.index(again[0])
    assert any(e["type"] == "retry" for e in events[first:])  # and the search did run


def test_replan_inside_a_wrong_branch_pulls_back_into_the_route_and_plans_from_there():
    """Past z = 6 mm the tip goes 4 mm sideways (a wrong branch): the loop does not plan from
    a tip off the route (one view's back-projection of it is unreliable) but pulls the tools
    back into the route and plans from the tip seen there."""
    clock, robot = Clock(), FakeRobot()

    class WrongBranch(TipFollowsInsertion):
        def observe(self, after):
            self.lateral = 4.0 if robot.insertion > 6.0 and not calls else 0.0
            return super().observe(after)

    calls, starts = [], []

    def replan(start_mm, direction):
        starts.append(start_mm.copy())
        if abs(start_mm[0]) > 1.0:
            return None  # from inside the branch: no route
        calls.append(1)
        plan = straight_plan(n=int(round((20.0 - start_mm[2]) / 4.0)) + 1)  # on to z = 20
        for n in plan["nodes"]:
            n["point"][2] += start_mm[2]
        return plan

    out = make_loop(robot, WrongBranch(robot, clock), clock, replan=replan,
                    plan=straight_plan(n=6, step_mm=4.0), max_retries=0, retract_mm=4.0).run()
    assert out.stop == L.GOAL and out.replans == 1
    assert len(starts) == 1 and abs(starts[0][0]) < 1e-9
    assert any("replan-back" in m[0] for m in robot.moves)
    assert len({m[0] for m in robot.moves}) == len(robot.moves)


def test_a_replan_failing_in_a_wrong_branch_pulls_the_tools_out_of_it_and_plans_again():
    """Past z = 14 mm the tip turns 4 mm into a branch whose band reaches back to z = 6 mm:
    no route starts inside it. Pulled back into the route's corridor (z = 10) the tip is
    still in the band, so the loop pulls back until it is out and plans from there."""
    clock, robot = Clock(), FakeRobot()
    planned = []

    class IntoBranch(TipFollowsInsertion):
        def observe(self, after):
            self.lateral = 4.0 if robot.insertion > 14.0 and not planned else 0.0
            return super().observe(after)

    starts, events = [], []
    in_branch = lambda tip: not planned and tip[2] > 6.0 + 1e-9  # noqa: E731

    def replan(start_mm, direction):
        starts.append(start_mm.copy())
        if in_branch(start_mm):
            return None
        planned.append(1)
        plan = straight_plan(n=int(round((28.0 - start_mm[2]) / 2.0)) + 1, step_mm=2.0)
        for n in plan["nodes"]:
            n["point"][2] += start_mm[2]
        return plan

    loop = make_loop(robot, IntoBranch(robot, clock), clock, replan=replan,
                     plan=straight_plan(n=8, step_mm=4.0), in_wrong_branch=in_branch,
                     max_retries=0, retract_mm=2.0, retract_step_mm=2.0)
    loop.sink = events.append
    out = loop.run()
    assert out.stop == L.GOAL and out.replans == 2
    assert [round(float(s[2])) for s in starts] == [10, 6]  # never from the branch itself
    checks = [e for e in events if e["type"] == "retract_check"]
    assert [c["wrong_branch"] for c in checks] == [False, True, True, False]
    assert len({m[0] for m in robot.moves}) == len(robot.moves)
    looked = [e["frame_index"] for e in events if e["type"] in L.LOOK_EVENTS]
    assert sorted(looked) == list(range(1, loop.observer.i + 1))  # the replans' looks too


def test_a_step_sent_in_parts_is_watched_and_ends_where_the_tip_leaves_the_route():
    """A plan step inserting 50 mm goes out as three moves (max_insertion_step_mm 20) and the
    tip leaves the route beyond 30 mm: the loop looks after each move ("watch", a logged
    look) and sends nothing after the move that took the tip off the route. With
    watch_steps off the whole 50 mm went out unseen."""
    def run(**limits):
        clock, robot = Clock(), FakeRobot()

        class OffBeyond30(TipFollowsInsertion):
            def observe(self, after):
                self.lateral = 20.0 if robot.insertion > 30.0 else 0.0
                return super().observe(after)

        obs = OffBeyond30(robot, clock)
        loop = make_loop(robot, obs, clock, plan=straight_plan(n=3, step_mm=50.0),
                         max_retries=0, **limits)
        events = []
        loop.sink = events.append
        out = loop.run()
        looked = [e["frame_index"] for e in events if e["type"] in L.LOOK_EVENTS]
        assert sorted(looked) == list(range(1, obs.i + 1))
        return out, [m[1].guidewire_insertion_mm for m in robot.moves], events

    out, inserted, events = run()
    assert out.stop == L.DEVIATION and "beside the route" in out.reason
    assert inserted == pytest.approx([50 / 3, 100 / 3])
    assert [w["on_route"] for w in events if w["type"] == "watch"] == [True, False]
    out, inserted, events = run(watch_steps=False)
    assert inserted == pytest.approx([50 / 3, 100 / 3, 50.0])
    assert not [e for e in events if e["type"] == "watch"]


def test_every_frame_the_loop_looks_at_is_logged_as_a_look_even_with_the_tip_hidden():
    """A replay of the twin's mechanics solves once per logged look (`LOOK_EVENTS`): a
    frame looked at but not logged (the tip hidden while the tools are pulled back) left
    the replay a solve behind the run, and it drifted from the recorded truth from there."""
    clock, robot = Clock(), FakeRobot()
    events, off = [], []

    class OffThenHidden(TipFollowsInsertion):
        def observe(self, after):
            self.lateral = 12.0 if robot.insertion > 10.0 and not off else 0.0
            if self.lateral:
                off.append(self.i + 1)
            return super().observe(after)

    obs = OffThenHidden(robot, clock, visible=lambda i: not off or i != off[0] + 1)
    loop = make_loop(robot, obs, clock, plan=straight_plan(n=6), retract_mm=2.0)
    loop.sink = events.append
    out = loop.run()
    assert out.stop == L.GOAL and len(off) == 1
    hidden = [e for e in events if e["type"] == "retract_check" and e["tip_px"] is None]
    assert [e["frame_index"] for e in hidden] == [off[0] + 1]
    looked = [e["frame_index"] for e in events if e["type"] in L.LOOK_EVENTS]
    assert sorted(looked) == list(range(1, obs.i + 1))


def test_a_second_replan_in_a_shorter_new_plan_does_not_index_the_old_plans_steps():
    """The tip was on the route up to step 4 of a 7-step plan, then left it; the new plan
    has 2 steps and the tip leaves it too, where no route starts: pulling back "behind the
    last good step" must not look up step 4 of the old plan in the new one (it used to
    raise IndexError), and the loop holds with a reason."""
    clock, robot = Clock(), RollRobot()
    plans = []

    class OffAfter(TipFollowsInsertion):
        def observe(self, after):
            limit = 22.0 if not plans else plans[-1] + 1.0  # off again at the new step 1
            self.lateral = 4.0 if robot.insertion > limit else 0.0
            return super().observe(after)

    obs = OffAfter(robot, clock)

    def replan(start_mm, direction):
        if plans:
            return None  # from inside the second wrong branch: no route
        plans.append(robot.insertion)
        plan = straight_plan(n=3)
        for n in plan["nodes"]:
            n["point"][2] += start_mm[2]
        return plan

    out = make_loop(robot, obs, clock, plan=straight_plan(n=8), replan=replan, max_retries=0,
                    max_replans=3).run()
    assert len(plans) == 1 and out.replans == 3  # the good one, then two from the branch
    assert out.stop == L.PLAN_FAILED and robot.held


class OffPastEachStart(TipFollowsInsertion):
    """The tip turns 4 mm sideways past z = 22 mm on the first plan and past 1 mm beyond
    each new plan's start at the roll it was planned at, until a retry turns the tools."""

    def __init__(self, robot, clock, plans):
        super().__init__(robot, clock)
        self.plans = plans

    def observe(self, after):
        r = self.robot
        off = (r.insertion > 22.0 and not self.plans) or (
            self.plans and r.insertion > self.plans[-1][0] + 1.0
            and abs(r.rotation - self.plans[-1][1]) < 1e-6)
        self.lateral = 4.0 if off else 0.0
        return super().observe(after)


def replan_straight_on(robot, plans):
    """A replan 3 steps of 4 mm on from the tip; notes (insertion, roll) it was planned at."""
    def replan(start_mm, direction):
        plans.append((robot.insertion, robot.rotation))
        plan = straight_plan(n=4)
        for n in plan["nodes"]:
            n["point"][2] += start_mm[2]
        return plan

    return replan


def test_a_new_plan_gets_its_own_roll_search():
    """The retries spent at step 5 of the old plan, the loop replans; when the tip leaves the
    new plan at its step 1 it is retried (retract and rotate) again, not replanned at once
    (the trouble step used to stay an index into the old plan, the retries spent)."""
    clock, robot, plans = Clock(), RollRobot(), []
    loop = make_loop(robot, OffPastEachStart(robot, clock, plans), clock,
                     plan=straight_plan(n=8), replan=replan_straight_on(robot, plans),
                     max_retries=2, goal_mm=50.0)
    loop.at_goal = lambda m, p: False
    out = loop.run()
    kinds = [d["kind"] for d in out.decisions]
    first = kinds.index("replan")
    assert kinds[:first].count("retry") == 2
    assert "retry" in kinds[first + 1:]  # the new plan's trouble is retried first
    assert out.replans == len(plans) == 1


def test_a_new_plan_starts_with_the_wire_out_of_a_following_catheter():
    """The catheter had been run up to the wire's tip (its launch) when the tip left the
    route; the replanned steps first pull it back min_exposed_mm behind the tip (a wire
    inside the catheter can be neither seen nor steered) and never behind that again."""
    clock, robot = Clock(), RollRobot()
    obs = TipFollowsInsertion(robot, clock, lateral_mm=4.0)
    replan = back_on_route(obs)         # the catheter's plan insertions stay at 0
    plan = straight_plan(n=6)
    plan["execution"] = {"follow_gap_mm": 10.0}
    for s in plan["steps"]:            # the catheter right at the wire's tip
        s["absolute"]["catheter_insertion_mm"] = s["absolute"]["guidewire_insertion_mm"]
    out = make_loop(robot, obs, clock, plan=plan, replan=replan, max_retries=0,
                    min_exposed_mm=6.0).run()
    assert out.replans == 1 and out.stop == L.GOAL
    new = [m for i, m in robot.moves if i.startswith("plan1-")]
    exposed = [m.guidewire_insertion_mm - m.catheter_insertion_mm for m in new]
    assert new and min(exposed) >= 6.0 - 1e-9
    assert all(m.catheter_insertion_mm >= new[0].catheter_insertion_mm - 1e-9 for m in new)


def test_plan_exhausted_without_goal_holds():
    clock, robot = Clock(), FakeRobot()
    plan = straight_plan()
    out = L.NavigationLoop(robot, TipFollowsInsertion(robot, clock), plan, project, MM_PER_PX,
                           at_goal=lambda a, b: False, clock=clock).run()
    assert out.stop == L.STEPS_EXHAUSTED and robot.held


def test_decide_is_pure_and_classifies_by_thresholds():
    lim = L.LoopLimits(correct_mm=2.0, replan_mm=3.0, max_deviation_mm=8.0)
    pts = np.array([[0, 0, 0], [0, 0, 4.0]])
    st = L.LoopState()
    exp_px = project(pts[1])[0]

    def at(dz, dx=0.0):
        tip = np.array([dx, 0, 4.0 + dz])
        return L.Observation(0.0, True, project(tip)[0], tip, 0, 0.0)

    kinds = [L.decide(at(dz, dx), exp_px, pts[1], pts, 1, MM_PER_PX, lim, st, 0.0, False,
                      False).kind for dz, dx in [(0.2, 0), (-2.5, 0), (0, 5.0), (0, 12.0)]]
    assert kinds == ["continue", "correct", "retry", "hold"]
    st.retries = lim.max_retries
    assert L.decide(at(0, 5.0), exp_px, pts[1], pts, 1, MM_PER_PX, lim, st, 0.0, False,
                    False).kind == "replan"
    short = L.decide(at(-2.5), exp_px, pts[1], pts, 1, MM_PER_PX, lim, st, 0.0, False, False)
    assert short.shortfall_mm == pytest.approx(lim.correction_gain * 2.5)
    ahead = L.decide(at(+2.5), exp_px, pts[1], pts, 1, MM_PER_PX, lim, st, 0.0, False, False)
    assert ahead.kind == "continue"  # never pulled back for being ahead


class RollSensitiveTip(TipFollowsInsertion):
    """Past z = 6 mm the tip only stays on the plan when the wire is rolled by `good` deg
    from the plan's roll (it takes the wrong branch otherwise)."""

    good = -45.0

    def observe(self, after):
        roll = self.robot.rotation
        self.lateral = 0.0 if self.robot.insertion <= 6.0 or abs(roll - self.good) < 1e-6 else 5.0
        return super().observe(after)


class RollRobot(FakeRobot):
    rotation = 0.0

    def move(self, target, move_id):
        super().move(target, move_id)
        self.rotation = target.guidewire_rotation_deg


def test_tip_leaving_the_plan_searches_the_roll_nearest_first_until_on_track():
    clock, robot = Clock(), RollRobot()
    out = make_loop(robot, RollSensitiveTip(robot, clock), clock).run()
    assert out.stop == L.GOAL
    backs = [m for m in robot.moves if "-back-" in m[0]]
    turns = [m for m in robot.moves if "-turn-" in m[0] and "-part" not in m[0]]
    # the offsets before -45 failed, -45 worked: retract-and-turn attempts, nearest first
    want = list(L.RETRY_ROLLS_DEG[:L.RETRY_ROLLS_DEG.index(-45.0) + 1])
    assert len(backs) == len(turns) == len(want) >= 3
    assert [t[1].guidewire_rotation_deg for t in turns] == pytest.approx(want)
    assert backs[0][1].guidewire_insertion_mm < 4.0  # pulled back behind the good node
    # the roll turns only once the tools are pulled back, never while pushing
    for b, t in zip(backs, turns):
        assert t[1].guidewire_insertion_mm == pytest.approx(b[1].guidewire_insertion_mm)
        assert b[1].guidewire_rotation_deg != t[1].guidewire_rotation_deg
    assert robot.moves[-1][1].guidewire_rotation_deg == pytest.approx(-45.0)
    assert len({m[0] for m in robot.moves}) == len(robot.moves)
    assert all(a[1] != b[1] for a, b in zip(robot.moves, robot.moves[1:])), \
        "the same target was sent twice in a row"


def test_roll_found_at_one_trouble_spot_is_the_base_of_the_next_search():
    clock, robot = Clock(), RollRobot()
    obs = RollSensitiveTip(robot, clock)
    loop = make_loop(robot, obs, clock, plan=straight_plan(n=8))
    seen = []
    orig = loop._retry

    def spy(axes, *args, **kwargs):
        orig(axes, *args, **kwargs)
        seen.append((loop.state.search_base_deg, loop.state.roll_offset_deg))

    loop._retry = spy
    # once on track at -45, move the "good" roll after z = 16 mm: the search restarts there
    base_observe = obs.observe

    def observe(after):
        if robot.insertion > 16.0:
            obs.good = -60.0
        return base_observe(after)

    obs.observe = observe
    out = loop.run()
    assert out.stop == L.GOAL
    later = [b for b, _r in seen if b != 0.0]
    assert later and later[0] == pytest.approx(-45.0)
    assert seen[-1][1] == pytest.approx(-60.0)  # -45 + (-15): the nearest turn first


def test_insertion_targets_never_go_below_the_start_configuration():
    """A correction or a retract that would pull behind the start is clamped (the robot's
    travel starts there and the driver refuses below)."""
    clock, robot = Clock(), RollRobot()
    out = make_loop(robot, RollSensitiveTip(robot, clock), clock, retract_mm=50.0).run()
    assert out.stop == L.GOAL
    assert min(m[1].guidewire_insertion_mm for m in robot.moves) >= 0.0
    assert min(m[1].catheter_insertion_mm for m in robot.moves) >= 0.0


def test_corridor_accepts_a_tip_on_the_far_wall_and_rejects_one_in_another_vessel():
    """The route's corridor is the vessel radius (+ margin) around the lumen centres: a tip
    riding the opposite wall is in the route, one beyond it is not."""
    lim = L.LoopLimits()
    path = project(np.array([[0, 0, 0], [0, 0, 20.0], [0, 0, 40.0]]))
    radii = np.array([10.0, 10.0, 4.0])
    far_wall = project(np.array([9.5, 0, 10.0]))[0]
    other = project(np.array([14.0, 0, 10.0]))[0]
    narrow = project(np.array([9.5, 0, 38.0]))[0]
    assert L.corridor_excess_mm(far_wall, path, radii, MM_PER_PX, lim)[0] <= 0
    assert L.corridor_excess_mm(other, path, radii, MM_PER_PX, lim)[0] > 0
    assert L.corridor_excess_mm(narrow, path, radii, MM_PER_PX, lim)[0] > 0


def test_shortfall_ignores_a_plan_that_wanders_back_over_itself():
    """A plan looping back (nodes 2..8 far behind node 10) must not make a tip at node 10
    read as lagging or leading by the loop's length."""
    pts = np.array([[0, 0, z] for z in (0, 4, 8, 4, 0, 4, 8, 12, 16, 20, 24, 28)], float)
    px = project(pts)
    tip = project(np.array([0, 0, 24.0]))[0]
    short = L.along_path_shortfall_px(tip, px, 10) * MM_PER_PX
    assert short == pytest.approx(0.0, abs=0.5)


def test_progress_is_measured_along_the_planned_contacts_not_the_zigzag_of_centres():
    """The lumen centres beside the contacts jump where the local radius does (an ostium):
    here they zigzag back and forth along the vessel while the contacts advance 3 mm a node.
    A tip on schedule at node 6's contact is on schedule along the contacts (arc_px); along
    the centres it reads as 12 mm behind and would be pushed on."""
    lim = L.LoopLimits()
    contacts = np.array([[0.0, 0.0, 3.0 * i] for i in range(10)])
    jitter = np.array([0.0, 4.0, -4.0, 5.0, -5.0, 6.0, -6.0, 4.0, -4.0, 0.0])
    centres = contacts + np.stack([np.full(10, 10.0), np.zeros(10), jitter], axis=1)
    st = L.LoopState()
    tip = contacts[6]
    obs = L.Observation(0.0, True, project(tip)[0], tip, 0, 0.0)
    args = (obs, project(centres[6])[0], centres[6], centres, 6, MM_PER_PX, lim, st, 0.0,
            False, False, project(centres), 12.0)
    along_centres = L.decide(*args)
    along_contacts = L.decide(*args, arc_px=project(contacts))
    assert along_centres.kind == "correct"  # read as lagging: pushed on
    assert along_contacts.kind == "continue"
    assert abs(along_contacts.shortfall_mm) < 0.5


def test_a_tip_behind_the_routes_start_lags_by_its_distance_behind_it():
    """The tools start short of the first planned contact (the twin's pre-bent tip ends
    some 7 mm before it): that gap is lag to be inserted, not a tip beside the route."""
    pts = np.array([[0.0, 0.0, 4.0 * i] for i in range(8)])
    px = project(pts)
    behind = project(np.array([0.0, 0.0, -6.0]))[0]
    assert L.along_path_shortfall_px(behind, px, 1) * MM_PER_PX == pytest.approx(10.0)
    assert L.along_path_shortfall_px(behind, px, 2) * MM_PER_PX == pytest.approx(14.0)
    # a node whose search window does not reach the start: its window's own start bounds it
    assert L.along_path_shortfall_px(behind, px, 7) * MM_PER_PX == pytest.approx(24.0)
    beside = project(np.array([6.0, 0.0, 0.0]))[0]
    assert L.along_path_shortfall_px(beside, px, 1) * MM_PER_PX == pytest.approx(4.0)


def test_plan_nodes_with_lumen_centres_are_compared_by_their_centres():
    plan = straight_plan()
    for n in plan["nodes"]:
        n["centre"] = [n["point"][0] - 3.0, 0.0, n["point"][2]]
        n["radius_mm"] = 3.0
    assert np.allclose(L.node_centres(plan)[:, 0], -3.0)
    assert np.allclose(L.node_radii_of(plan), 3.0)
    assert L.node_radii_of(straight_plan()) is None


def test_tip_ahead_of_the_plan_skips_to_its_node_and_is_never_pulled_back():
    """The tools take a shorter route than the planned contacts (tip moves 1.5x the
    insertion): the loop re-issues the remaining steps from the node the tip has reached."""
    clock, robot = Clock(), FakeRobot()
    plan = straight_plan(n=10, step_mm=4.0)
    out = make_loop(robot, TipFollowsInsertion(robot, clock, gain=1.5), clock, plan=plan).run()
    assert out.stop == L.GOAL
    kinds = [d["kind"] for d in out.decisions]
    assert "skip" in kinds and "correct" not in kinds
    ins = [m[1].guidewire_insertion_mm for m in robot.moves]
    assert all(b > a for a, b in itertools.pairwise(ins)), "the wire was pulled back"
    assert len(robot.moves) < len(plan["steps"])


def test_node_reached_finds_the_last_node_behind_the_tip():
    px = project(np.array([[0, 0, z] for z in range(0, 40, 4)], float))
    assert L.node_reached(project(np.array([0, 0, 17.0]))[0], px, 2) == 4
    assert L.node_reached(project(np.array([0, 0, 9.0]))[0], px, 2) == 2


def test_open_loop_without_a_lost_tip_limit_never_waits_for_the_tip():
    """The paper's open loop (no limits) executes every step once even when perception never
    sees the tip (it used to coast on the same frame forever)."""
    import math

    clock, robot = Clock(), FakeRobot()
    obs = TipFollowsInsertion(robot, clock, visible=lambda i: False)
    out = make_loop(robot, obs, clock, correct_mm=math.inf, replan_mm=math.inf,
                    max_deviation_mm=math.inf, tip_lost_s=math.inf, no_frame_s=math.inf).run()
    assert out.stop == L.STEPS_EXHAUSTED
    assert len(robot.moves) == 4 and obs.i == 4


def test_last_step_keeps_correcting_a_lagging_tip_up_to_the_final_budget():
    """Slip leaves the tip short of the goal after the last step: the loop keeps inserting
    (final_corrections) instead of stopping with the steps exhausted."""
    clock, robot = Clock(), FakeRobot()
    out = make_loop(robot, TipFollowsInsertion(robot, clock, gain=0.85), clock,
                    correct_mm=0.3).run()
    assert out.stop == L.GOAL
    finals = [d for d in out.decisions if d["kind"] == "correct" and d["step"] == 4]
    assert 1 < len(finals) <= L.LoopLimits().final_corrections


def test_a_tip_past_the_routes_end_at_the_last_step_is_pulled_back_to_the_goal():
    """The tip runs 25% ahead of the insertion: after the last step it lies 4 mm past the
    route's end (the goal behind it). The loop pulls the wire back instead of holding with
    the steps exhausted, and only there: no step before was pulled back."""
    clock, robot = Clock(), FakeRobot()
    out = make_loop(robot, TipFollowsInsertion(robot, clock, gain=1.25), clock,
                    goal_mm=0.3).run()
    assert out.stop == L.GOAL, out.reason
    backs = [d for d in out.decisions if d["kind"] == "correct" and d["shortfall_mm"] < 0]
    assert backs and all("past the route's end" in d["reason"] for d in backs)
    assert backs[0]["shortfall_mm"] == pytest.approx(-0.6 * 4.0, abs=1e-6)  # the gain's part
    ins = [m[1].guidewire_insertion_mm for m in robot.moves]
    assert ins[:4] == pytest.approx([4.0, 8.0, 12.0, 16.0]) and ins[-1] < 16.0
    assert all(d["step"] == 4 for d in backs)


def test_past_end_is_measured_along_the_last_segment_beyond_its_end():
    path = project(np.array([[0.0, 0, 0], [0, 0, 4], [0, 0, 8]]))
    assert L.past_end_mm(project([0.0, 0, 11])[0], path, MM_PER_PX) == pytest.approx(3.0)
    assert L.past_end_mm(project([1.0, 0, 8])[0], path, MM_PER_PX) == pytest.approx(0.0)
    assert L.past_end_mm(project([0.0, 0, 6])[0], path, MM_PER_PX) == pytest.approx(-2.0)


def test_a_tip_hidden_along_the_beam_is_shown_by_turning_the_wire_before_holding():
    """Past z = 6 mm the tip is only visible with the wire turned by +90 deg: the loop turns
    it (a 'look') instead of holding on a lost tip, and reaches the goal."""
    clock, robot = Clock(), RollRobot()

    class HiddenUnlessTurned(TipFollowsInsertion):
        def observe(self, after):
            self.visible = lambda i: robot.insertion <= 6.0 or abs(robot.rotation - 90.0) < 1e-6
            return super().observe(after)

    out = make_loop(robot, HiddenUnlessTurned(robot, clock), clock, tip_lost_s=0.3).run()
    assert out.stop == L.GOAL
    assert [d["kind"] for d in out.decisions].count("look") == 1
    assert robot.moves[-1][1].guidewire_rotation_deg == pytest.approx(90.0)
    assert len({m[0] for m in robot.moves}) == len(robot.moves)


class CaughtTip(TipFollowsInsertion):
    """The tip stops at z = `stop_mm` (caught on the wall, the wire buckling behind it)
    unless the wire is rolled by `free` deg; then it follows the insertion again."""

    stop_mm, free = 14.0, None

    def observe(self, after):
        obs = super().observe(after)
        if obs.found and (self.free is None or abs(self.robot.rotation - self.free) > 1e-6):
            tip = obs.tip_mm.copy()
            tip[2] = min(tip[2], self.stop_mm)
            return L.Observation(obs.timestamp, True, project(tip)[0], tip, obs.frame_index,
                                 obs.arrival)
        return obs


def test_a_stalled_tip_is_retracted_and_rotated_and_its_useless_insertion_taken_back():
    clock, robot = Clock(), RollRobot()
    obs = CaughtTip(robot, clock)
    obs.free = 15.0  # the first roll the search tries
    out = make_loop(robot, obs, clock, correct_mm=0.5, stall_mm=3.0).run()
    assert out.stop == L.GOAL
    kinds = [d["kind"] for d in out.decisions]
    stall = next(d for d in out.decisions if d["kind"] == "retry")
    assert stall["reason"].startswith("tip stalls") and stall["stall_mm"] > 0
    assert kinds.index("retry") > kinds.index("correct")
    # the buckled length was taken back: the goal is reached without the stalled pushes
    assert robot.moves[-1][1].guidewire_insertion_mm < 16.0 + 1.0
    assert len({m[0] for m in robot.moves}) == len(robot.moves)


def test_a_stall_takes_back_at_most_the_wire_fed():
    """The tip seen at z = 2 mm, 10 mm behind node 3: with the window opened at z = 0 and
    9 mm fed, 7 mm only buckled the wire; opened at z = 8 (the tip now seen behind it) with
    6 mm fed, 12 mm "buckled", but only the 6 mm fed can be taken back (more would pull
    the remaining steps behind the start)."""
    pts = L.node_centres(straight_plan(n=5))
    tip = np.array([0.0, 0.0, 2.0])
    obs = L.Observation(0.0, True, project(tip)[0], tip, 0, 0.0)

    def stall(window_z, fed):
        st = L.LoopState(window_arc_mm=window_z, feed_mm=fed)
        return L.decide(obs, project(pts[3])[0], pts[3], pts, 3, MM_PER_PX,
                        L.LoopLimits(stall_mm=5.0), st, 0.0, False, False, project(pts), 2.0)

    dec = stall(0.0, 9.0)
    assert dec.kind == "retry" and dec.stall_mm == pytest.approx(7.0)
    dec = stall(8.0, 6.0)
    assert dec.kind == "retry" and "advanced -6.0 mm" in dec.reason
    assert dec.stall_mm == pytest.approx(6.0)


def test_a_tip_that_never_advances_holds_once_the_retries_are_spent():
    """Without a planner to replan with, a stall after the retries holds."""
    clock, robot = Clock(), RollRobot()
    out = make_loop(robot, CaughtTip(robot, clock), clock, correct_mm=0.5, max_retries=3,
                    stall_mm=3.0).run()
    assert out.stop == L.DEVIATION and "does not advance" in out.reason
    assert "no planner" in out.reason and robot.held
    assert [d["kind"] for d in out.decisions].count("retry") == 3
    # each retry took its stalled pushes back: the insertion never ran away
    assert max(m[1].guidewire_insertion_mm for m in robot.moves) < 16.0 + 15.0


def test_a_stall_after_the_retries_replans_and_holds_once_the_replans_are_spent():
    """A tip still caught after max_retries is replanned from (the retries count starts
    again); one that the replan frees runs the new plan to its end (the test goal at z = 16
    lies behind it), one that stays caught holds after max_replans."""
    for frees in (True, False):
        clock, robot = Clock(), RollRobot()
        tip = CaughtTip(robot, clock)
        to_route = back_on_route(tip)

        def replan(start_mm, direction):
            if frees:
                tip.stop_mm = 1e9
            return to_route(start_mm, direction)

        # no park (the new plan's catheter follows): a stall near the end would go on with
        # the wire alone, up to the overfeed limit (test_loop_park)
        out = make_loop(robot, tip, clock, replan=replan, correct_mm=0.5, max_retries=2,
                        max_replans=2, stall_mm=3.0, park_within_mm=0.0).run()
        kinds = [d["kind"] for d in out.decisions]
        assert kinds[:kinds.index("replan")].count("retry") == 2
        assert "does not advance" in out.decisions[kinds.index("replan")]["reason"]
        if frees:
            assert out.stop == L.STEPS_EXHAUSTED and out.replans == 1
            assert robot.insertion > CaughtTip.stop_mm + 10.0  # on past where it was caught
        else:
            assert out.stop == L.DEVIATION and out.replans == 2 and robot.held
            assert "does not advance" in out.reason and "2 replans done" in out.reason


def test_logging_work_runs_after_each_move_is_sent_never_before_it():
    """idle (the recording and rerun work) must not delay a command: it runs right after each
    move is sent and once at the end."""
    clock, robot = Clock(), FakeRobot()
    calls = []
    loop = L.NavigationLoop(robot, TipFollowsInsertion(robot, clock), straight_plan(), project,
                            MM_PER_PX, at_goal=lambda m, p: False, clock=clock,
                            idle=lambda: calls.append(len(robot.moves)))
    out = loop.run()
    assert out.commands == len(robot.moves) > 0
    assert calls == list(range(1, len(robot.moves) + 1)) + [len(robot.moves)]


def test_steps_the_tip_cannot_be_observed_run_open_loop_only_a_few_in_a_row():
    """A route that leaves the view: up to max_blind_steps steps run open loop, then hold."""
    clock, robot = Clock(), FakeRobot()
    loop = L.NavigationLoop(robot, TipFollowsInsertion(robot, clock, visible=lambda i: False),
                            straight_plan(n=9), project, MM_PER_PX, at_goal=lambda m, p: False,
                            limits=L.LoopLimits(max_blind_steps=3), clock=clock,
                            observable=lambda px, axes: False)
    out = loop.run()
    assert out.stop == L.TIP_LOST and "not observable for 4 steps" in out.reason
    assert len(robot.moves) == 4 and robot.held
    assert L.decide_blind(1, 3, L.LoopLimits(max_blind_steps=3)).kind == "continue"


def following_plan(gap_mm: float, n: int = 7) -> dict:
    """straight_plan with the catheter following gap_mm behind the wire."""
    plan = straight_plan(n=n)
    plan["execution"] = {"follow_gap_mm": gap_mm}
    for s in plan["steps"]:
        s["absolute"]["catheter_insertion_mm"] = max(
            0.0, s["absolute"]["guidewire_insertion_mm"] - gap_mm)
    return plan


def test_after_the_first_rolls_fail_the_catheter_backs_the_wire_closer():
    """The roll search turns both tools; from the LEAD_AFTER_RETRIES-th attempt on the
    following catheter also comes CATHETER_LEAD_MM closer behind the wire (its angled tip
    directs the wire), and stays there once the search succeeds."""
    clock, robot = Clock(), RollRobot()
    plan = following_plan(12.0)
    out = make_loop(robot, RollSensitiveTip(robot, clock), clock, plan=plan,
                    min_exposed_mm=4.0).run()
    assert out.stop == L.GOAL
    retries = [d for d in out.decisions if d["kind"] == "retry"]
    assert len(retries) > L.LEAD_AFTER_RETRIES  # -45 deg is the 6th roll tried
    last = robot.moves[-1][1]
    assert last.catheter_insertion_mm == pytest.approx(
        last.guidewire_insertion_mm - 12.0 + L.CATHETER_LEAD_MM)
    early = [m[1] for m in robot.moves if "retry1-" in m[0]]
    assert all(m.guidewire_insertion_mm - m.catheter_insertion_mm >= 12.0 - 1e-9 for m in early
               if m.catheter_insertion_mm > 0)


def test_the_catheters_lead_stops_min_exposed_mm_behind_the_wires_tip():
    """With the plan's catheter 12 mm behind the wire, the retries' 6 mm lead would leave
    6 mm of wire out: less than min_exposed_mm (8), where the tip cannot be seen; the
    catheter stops 8 mm behind it."""
    clock, robot = Clock(), RollRobot()
    out = make_loop(robot, RollSensitiveTip(robot, clock), clock, plan=following_plan(12.0),
                    min_exposed_mm=8.0).run()
    assert out.stop == L.GOAL
    last = robot.moves[-1][1]
    assert last.catheter_insertion_mm == pytest.approx(last.guidewire_insertion_mm - 8.0)


def test_a_catheter_floor_yields_to_the_exposed_wire_but_the_plans_own_gap_is_kept():
    st = L.LoopState(catheter_follows=True, catheter_floor_mm=20.0, exposed_mm=8.0)
    step = {"absolute": {**dict.fromkeys(L.AXES, 0.0), "guidewire_insertion_mm": 24.0,
                         "catheter_insertion_mm": 10.0}}
    assert L.target_axes(step, st)["catheter_insertion_mm"] == pytest.approx(16.0)
    step["absolute"]["catheter_insertion_mm"] = 22.0  # a launch: the plan's own 2 mm gap
    assert L.target_axes(step, st)["catheter_insertion_mm"] == pytest.approx(22.0)
    st.exposed_mm = 0.0  # no exposure asked: the floor holds
    step["absolute"]["catheter_insertion_mm"] = 10.0
    assert L.target_axes(step, st)["catheter_insertion_mm"] == pytest.approx(20.0)


def test_whether_the_tip_can_be_seen_is_judged_on_the_axes_sent():
    """Step targets below the start configuration are sent at it (both tools at 0: the wire
    inside the catheter); the tip is not looked for there, though the targets themselves
    (wire -2, catheter -10) would leave 8 mm of wire out."""
    clock, robot, seen_axes = Clock(), FakeRobot(), []
    plan = straight_plan(n=3)
    plan["execution"] = {"follow_gap_mm": 8.0}
    plan["steps"][0]["absolute"].update(guidewire_insertion_mm=-2.0, catheter_insertion_mm=-10.0)

    def observable(px, axes):
        seen_axes.append(dict(axes))
        return axes["guidewire_insertion_mm"] - axes["catheter_insertion_mm"] >= 8.0

    loop = make_loop(robot, TipFollowsInsertion(robot, clock, visible=lambda i: i > 1), clock,
                     plan=plan)
    loop.observable = observable
    loop.run()
    assert seen_axes[0]["guidewire_insertion_mm"] == seen_axes[0]["catheter_insertion_mm"] == 0
    assert "not observable" in loop.decisions[0]["reason"]


def test_roll_offsets_are_taken_back_by_whole_turns_beyond_the_wrap():
    """Searches and looks add up turns; the robot's rotation travel is a few turns, so an
    offset beyond ROLL_WRAP_DEG comes back by whole turns (same tip orientation)."""
    assert L.wrap_roll(90.0) == 90.0 and L.wrap_roll(-450.0) == -450.0
    for deg in (585.0, 1125.0, -700.0):
        w = L.wrap_roll(deg)
        assert -180.0 <= w <= 180.0 and (deg - w) % 360.0 == pytest.approx(0.0)


def test_a_new_plan_starts_where_the_tools_are_without_doubling_roll_or_catheter_offsets():
    """After a retry turned the tools (+15 deg) and corrections moved them, the replanned
    steps continue from the tools' pose: the roll is not added twice and the following
    catheter stays behind the wire."""
    clock, robot = Clock(), RollRobot()
    obs = TipFollowsInsertion(robot, clock, lateral_mm=4.0)
    replan = back_on_route(obs, catheter_gap_mm=10.0)
    plan = straight_plan(n=6)
    plan["execution"] = {"follow_gap_mm": 10.0}
    out = make_loop(robot, obs, clock, plan=plan, replan=replan, max_retries=1).run()
    assert out.replans == 1
    new = [m[1] for m in robot.moves if m[0].startswith("plan1-")]
    assert new and all(m.guidewire_rotation_deg == pytest.approx(15.0) for m in new)
    assert all(m.catheter_insertion_mm <= m.guidewire_insertion_mm + 1e-9 for _id, m in robot.moves)


def test_a_tip_lost_at_the_image_border_is_retracted_not_turned_in_place():
    """Past z = 10 mm the tip leaves the view unless the wire is rolled by +15 deg: the
    loop, which last saw it at the border, retracts and rotates (a retry) instead of
    turning it in place (a look), and reaches the goal."""
    clock, robot = Clock(), RollRobot()

    class LeavesTheView(TipFollowsInsertion):
        def observe(self, after):
            self.visible = lambda i: robot.insertion <= 10.0 or abs(robot.rotation - 15.0) < 1e-6
            return super().observe(after)

    plan = straight_plan(n=5)
    goal = np.asarray(plan["nodes"][-1]["point"], float)
    loop = L.NavigationLoop(
        robot, LeavesTheView(robot, clock), plan, project, MM_PER_PX,
        at_goal=lambda m, p: m is not None and np.linalg.norm(m - goal) < 0.5,
        limits=L.LoopLimits(tip_lost_s=0.3), clock=clock,
        near_edge=lambda px: px[1] >= 14.0)  # z >= 7 mm: the bottom of this little view
    out = loop.run()
    kinds = [d["kind"] for d in out.decisions]
    assert out.stop == L.GOAL
    assert "retry" in kinds and "look" not in kinds
    assert any("image border" in d["reason"] for d in out.decisions if d["kind"] == "retry")


def test_tools_seen_running_out_of_the_image_are_retracted_not_turned_in_place():
    """The tip vanishes well inside the view (no near_edge), but the segmenter sees the tools
    run out of the image (meta "at_border": a wire pushed out of the view in one step): the
    loop retracts and rotates instead of turning the wire in place, and reaches the goal."""
    clock, robot = Clock(), RollRobot()

    class PushedOutOfView(TipFollowsInsertion):
        def observe(self, after):
            self.visible = lambda i: robot.insertion <= 10.0 or abs(robot.rotation - 15.0) < 1e-6
            obs = super().observe(after)
            if not obs.found and obs.event == "":
                obs.meta["at_border"] = True
            return obs

    plan = straight_plan(n=5)
    goal = np.asarray(plan["nodes"][-1]["point"], float)
    loop = L.NavigationLoop(
        robot, PushedOutOfView(robot, clock), plan, project, MM_PER_PX,
        at_goal=lambda m, p: m is not None and np.linalg.norm(m - goal) < 0.5,
        limits=L.LoopLimits(tip_lost_s=0.3), clock=clock, near_edge=lambda px: False)
    out = loop.run()
    kinds = [d["kind"] for d in out.decisions]
    assert out.stop == L.GOAL
    assert "retry" in kinds and "look" not in kinds


class FoldsUnlessTurned(TipFollowsInsertion):
    """Past z = 10 mm the wire folds back on itself (perception reports no tip, "folded")
    unless it is rolled by `free` deg."""

    free = 15.0

    def observe(self, after):
        obs = super().observe(after)
        if self.robot.insertion > 10.0 and (self.free is None
                                            or abs(self.robot.rotation - self.free) > 1e-6):
            return L.Observation(obs.timestamp, False, frame_index=obs.frame_index,
                                 arrival=obs.arrival, meta={"folded": True})
        return obs


def test_a_folded_wire_is_retracted_and_rotated_at_once_not_coasted_on():
    clock, robot = Clock(), RollRobot()
    out = make_loop(robot, FoldsUnlessTurned(robot, clock), clock, tip_lost_s=0.3).run()
    kinds = [d["kind"] for d in out.decisions]
    assert out.stop == L.GOAL
    assert "look" not in kinds and kinds.count("retry") == 1
    assert "folded" in next(d["reason"] for d in out.decisions if d["kind"] == "retry")
    assert len({m[0] for m in robot.moves}) == len(robot.moves)


def test_a_wire_that_stays_folded_holds_once_the_retries_are_spent():
    clock, robot = Clock(), RollRobot()
    obs = FoldsUnlessTurned(robot, clock)
    obs.free = None
    out = make_loop(robot, obs, clock, tip_lost_s=0.3, max_retries=3).run()
    assert out.stop == L.DEVIATION and robot.held
    assert "folded" in out.reason and "after 3 retries" in out.reason
    assert [d["kind"] for d in out.decisions].count("retry") == 3


def test_a_tip_in_a_wrong_branch_is_off_the_route_though_its_image_is_in_the_corridor():
    """Branches sharing an ostium overlap in one view: the back-projected tip's 3D excess
    (`wrong_branch_mm`) makes it a retry, then a replan, then a hold, like a tip beside
    the route in the image; below the limit (or not in a wrong branch: nan) it goes on."""
    lim = L.LoopLimits(wrong_branch_mm=1.0)
    pts = np.array([[0, 0, 0], [0, 0, 4.0]])
    tip = np.array([0.0, 6.0, 4.0])  # 6 mm off along the beam: on the node in the image
    obs = L.Observation(0.0, True, project(tip)[0], tip, 0, 0.0)

    def kind(st, wrong):
        d = L.decide(obs, project(pts[1])[0], pts[1], pts, 1, MM_PER_PX, lim, st, 0.0, False,
                     False, project(pts), 1.0, wrong)
        return d.kind, d.reason, d.stop

    st = L.LoopState()
    assert kind(st, float("nan"))[0] == kind(st, 0.9)[0] == "continue"
    k, why, _ = kind(st, 1.5)
    assert k == "retry" and "wrong branch, 1.5 mm outside the route's 3D corridor" in why
    st.retries = lim.max_retries
    assert kind(st, 1.5)[0] == "replan"
    st.replans = lim.max_replans
    assert kind(st, 1.5)[0::2] == ("hold", L.DEVIATION)


def test_wrong_branch_excess_is_measured_from_the_routes_3d_corridor_only_in_a_wrong_branch():
    lim = L.LoopLimits(lumen_margin_mm=2.0, radius_fraction=1.0)
    centres = np.array([[0, 0, 0], [0, 0, 10.0], [0, 0, 20.0]])
    radii = np.array([3.0, 3.0, 5.0])

    def in_branch(p):
        return p[1] > 1.0

    assert L.wrong_branch_excess_mm([0, 8.0, 5.0], in_branch, centres, radii, lim) == \
        pytest.approx(8.0 - 5.0)
    assert L.wrong_branch_excess_mm([0, 8.0, 15.0], in_branch, centres, radii, lim) == \
        pytest.approx(8.0 - 6.0)  # radius 4 mm halfway between 3 and 5
    assert np.isnan(L.wrong_branch_excess_mm([8.0, 0, 5.0], in_branch, centres, radii, lim))
    assert np.isnan(L.wrong_branch_excess_mm(None, in_branch, centres, radii, lim))


def test_a_tip_gone_deep_into_a_branch_along_the_beam_is_pulled_out_of_it_and_rerolled():
    """Past z = 6 mm the tip turns into a branch along the beam (y) unless the wire is
    rolled by -45 deg: the image shows it on the route, the back-projection in the branch.
    A hooked tip stays in the branch until pulled back to z = 2 mm. Each retry pulls back
    until the tip has left the branch, then tries the next roll."""
    clock, robot = Clock(), RollRobot()

    class BranchAlongTheBeam(TipFollowsInsertion):
        inside = False

        def observe(self, after):
            o = super().observe(after)
            if robot.insertion > 6.0 and abs(robot.rotation + 45.0) > 1e-6:
                self.inside = True
            elif robot.insertion <= 2.0:
                self.inside = False
            if not o.found or not self.inside:
                return o
            tip = o.tip_mm + [0.0, 6.0, 0.0]
            return L.Observation(o.timestamp, True, project(tip)[0], tip, o.frame_index,
                                 o.arrival)

    def in_branch(p):
        return p[1] > 2.0

    out = make_loop(robot, BranchAlongTheBeam(robot, clock), clock, in_wrong_branch=in_branch,
                    plan=straight_plan(n=6), retract_mm=1.0, retract_step_mm=2.0).run()
    assert out.stop == L.GOAL
    turns = [m for m in robot.moves if "-turn-" in m[0] and "-part" not in m[0]]
    want = list(L.RETRY_ROLLS_DEG[:L.RETRY_ROLLS_DEG.index(-45.0) + 1])
    assert [t[1].guidewire_rotation_deg for t in turns] == pytest.approx(want)
    # pulled back 1 mm behind the last good node (still in the branch), then on out of it
    assert sum("-back2-" in m[0] for m in robot.moves) == len(turns)
    for t in turns:  # turned only out of the branch
        assert t[1].guidewire_insertion_mm <= 2.0
    # without the 3D check the loop takes the branch for the route and never gets there
    clock, robot = Clock(), RollRobot()
    out = make_loop(robot, BranchAlongTheBeam(robot, clock), clock,
                    plan=straight_plan(n=6), retract_mm=1.0, retract_step_mm=2.0).run()
    assert out.stop != L.GOAL


def test_splice_plan_keeps_the_old_routes_targets_then_bridges_to_the_new_start():
    old, new = straight_plan(n=6), straight_plan(n=3, step_mm=2.0)
    for n in new["nodes"]:
        n["point"][2] += 13.0
    new["execution"] = {"follow_gap_mm": 10.0}
    shift = dict.fromkeys(L.AXES, 0.0)
    shift["guidewire_insertion_mm"] = -13.0  # the new plan's base is 13 mm further in
    shift["guidewire_rotation_deg"] = 20.0
    out = L.splice_plan(old, 3, new, shift)
    assert [n["point"][2] for n in out["nodes"]] == [0.0, 4.0, 8.0, 12.0, 13.0, 15.0, 17.0]
    assert [s["index"] for s in out["steps"]] == list(range(6)) and len(out["nodes"]) == 7
    ins = [s["absolute"]["guidewire_insertion_mm"] for s in out["steps"]]
    assert ins == pytest.approx([-9.0, -5.0, -1.0, 0.0, 2.0, 4.0])  # in the new base
    assert out["steps"][0]["absolute"]["guidewire_rotation_deg"] == pytest.approx(20.0)
    bridge = out["steps"][3]
    assert bridge["primitive"] == "bridge" and not any(bridge["absolute"].values())
    assert bridge["relative"]["guidewire_insertion_mm"] == pytest.approx(1.0)
    assert bridge["relative"]["guidewire_rotation_deg"] == pytest.approx(-20.0)
    assert out["execution"] == new["execution"] and out["spliced_steps"] == 3
    assert len(old["steps"]) == 5 and len(new["nodes"]) == 3  # the inputs are untouched


def _retry_after_a_replan(splice: bool):
    clock, robot, plans, events = Clock(), RollRobot(), [], []
    loop = make_loop(robot, OffPastEachStart(robot, clock, plans), clock,
                     plan=straight_plan(n=8), replan=replan_straight_on(robot, plans),
                     max_retries=1, splice=splice)
    loop.at_goal = lambda m, p: False
    loop.sink = events.append
    out = loop.run()
    start = plans[0][0]
    after = [m.guidewire_insertion_mm for i, m in robot.moves if i.startswith("plan1-retry")]
    return out, start, after, events


def test_a_retry_after_a_replan_pulls_back_into_the_route_behind_the_new_plans_start():
    """The old route stays behind the new plan (splice): the first retry on the new plan
    pulls back retract_mm behind its start into the old route and re-advances along it;
    without the splice the tip there is outside the new plan's corridor, which does not
    reach behind its start, and the tools are pulled back all the way."""
    out, start, after, events = _retry_after_a_replan(splice=True)
    assert out.replans == 1 and after
    assert min(after) == pytest.approx(start - L.LoopLimits().retract_mm)
    plan1 = [e for e in events if e["type"] == "plan"]
    assert len(plan1) == 1 and plan1[0]["plan_id"] == 1 and plan1[0]["spliced_steps"] > 0
    zs = [n["point"][2] for n in plan1[0]["plan"]["nodes"]]
    assert zs[0] == 0.0 and zs == sorted(zs) and zs[-1] == pytest.approx(start + 12.0)
    _out, start0, after0, _ev = _retry_after_a_replan(splice=False)
    assert start0 == start and min(after0) == 0.0  # to the start configuration


def _spent_search(in_wrong_branch=None, lead_after=1):
    """A following plan whose tip goes off past z = 22 mm; one retry, then a replan, and the
    tip goes off the new plan too (`OffPastEachStart`)."""
    clock, robot, plans, events = Clock(), RollRobot(), [], []

    def replan(start_mm, direction):
        plans.append((robot.insertion, robot.rotation))
        plan = following_plan(10.0, n=4)
        for n in plan["nodes"]:
            n["point"][2] += start_mm[2]
        return plan

    loop = make_loop(robot, OffPastEachStart(robot, clock, plans), clock,
                     plan=following_plan(10.0, n=8), replan=replan, max_retries=1,
                     retract_mm=2.0, lead_back_mm=4.0, in_wrong_branch=in_wrong_branch,
                     lead_after_replans=lead_after)
    loop.at_goal = lambda m, p: False
    loop.sink = events.append
    out = loop.run()
    retries = [e for e in events if e["type"] == "retry"]
    return loop, robot, out, retries


def test_once_a_roll_search_is_spent_the_retries_are_wire_led():
    """Before the first replan a retry pulls both tools back and re-advances them together;
    from lead_after_replans replans on, with the tip off the route but in no wrong branch
    (it went on past the ostium), it pulls both lead_back_mm further and the wire alone
    re-advances, the catheter parked where the pull-back left it."""
    loop, robot, out, retries = _spent_search()
    assert out.replans == 1 and [r["wire_led"] for r in retries] == [False, True]

    def after(prefix):  # the moves from a retry's pull-back to the next decision's step
        names = [i for i, _m in robot.moves]
        first = next(n for n, i in enumerate(names) if i.startswith(prefix + "-back"))
        return [m for _i, m in robot.moves[first:first + 4]]

    together = after("plan0-retry1")
    assert together[-1].catheter_insertion_mm > together[0].catheter_insertion_mm
    led = after("plan1-retry1")
    good = loop.state.base["guidewire_insertion_mm"]  # the new plan's start: its good step
    assert led[0].guidewire_insertion_mm == pytest.approx(good - 2.0 - 4.0)
    assert led[0].catheter_insertion_mm > 0.0
    assert led[-1].guidewire_insertion_mm > led[1].guidewire_insertion_mm
    assert {m.catheter_insertion_mm for m in led[1:]} == {led[0].catheter_insertion_mm}


def test_a_retry_from_a_wrong_branch_is_never_wire_led():
    """The tip off the route in a wrong branch: the catheter's angled tip is what turns the
    wire out of it, so the retries after the replan push both tools together again."""
    _loop, robot, out, retries = _spent_search(in_wrong_branch=lambda tip: tip[0] > 2.0)
    assert out.replans == 1 and len(retries) == 2 and not any(r["wire_led"] for r in retries)
    after = [m for i, m in robot.moves if i.startswith("plan1-step")]
    assert after[-1].catheter_insertion_mm > after[0].catheter_insertion_mm


def test_retries_are_never_wire_led_by_default():
    _loop, robot, out, retries = _spent_search(lead_after=L.LoopLimits().lead_after_replans)
    assert out.replans == 1 and len(retries) == 2 and not any(r["wire_led"] for r in retries)
