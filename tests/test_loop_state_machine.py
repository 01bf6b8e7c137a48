"""The closed-loop state machine against a fake robot and a scripted observer."""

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


def make_loop(robot, observer, clock, plan=None, replan=None, **limits):
    plan = plan or straight_plan()
    goal = np.asarray(plan["nodes"][-1]["point"], float)
    return L.NavigationLoop(
        robot, observer, plan, project, MM_PER_PX,
        at_goal=lambda tip_mm, tip_px: tip_mm is not None and np.linalg.norm(tip_mm - goal) < 0.5,
        replan=replan, limits=L.LoopLimits(**limits), clock=clock)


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


def test_insertion_slip_is_corrected_by_extra_insertion_and_reaches_goal():
    clock, robot = Clock(), FakeRobot()
    out = make_loop(robot, TipFollowsInsertion(robot, clock, gain=0.8), clock,
                    correct_mm=0.5, replan_mm=3.0).run()
    assert out.stop == L.GOAL
    assert out.corrections >= 1
    assert robot.moves[-1][1].guidewire_insertion_mm > 16.0  # inserted more than planned
    assert len({m[0] for m in robot.moves}) == len(robot.moves)


def test_tip_lost_longer_than_limit_holds_with_reason():
    clock, robot = Clock(), FakeRobot()
    obs = TipFollowsInsertion(robot, clock, visible=lambda i: i < 2)
    out = make_loop(robot, obs, clock, tip_lost_s=0.5).run()
    assert out.stop == L.TIP_LOST and robot.held
    assert "not seen" in out.reason


def test_no_frames_longer_than_limit_holds():
    clock, robot = Clock(), FakeRobot()
    obs = TipFollowsInsertion(robot, clock, frames=lambda i: i < 3)
    out = make_loop(robot, obs, clock, no_frame_s=0.3, tip_lost_s=5.0).run()
    assert out.stop == L.NO_FRAME and robot.held


def test_deviation_beyond_limit_holds_without_further_motion():
    clock, robot = Clock(), FakeRobot()
    obs = TipFollowsInsertion(robot, clock, lateral_mm=10.0)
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
    out = make_loop(robot, obs, clock, replan=lambda s, d: None, max_retries=1).run()
    assert out.stop == L.PLAN_FAILED and robot.held


def test_plan_exhausted_without_goal_holds():
    clock, robot = Clock(), FakeRobot()
    plan = straight_plan()
    out = L.NavigationLoop(robot, TipFollowsInsertion(robot, clock), plan, project, MM_PER_PX,
                           at_goal=lambda a, b: False, clock=clock).run()
    assert out.stop == L.STEPS_EXHAUSTED and robot.held


def test_decide_is_pure_and_classifies_by_thresholds():
    lim = L.LoopLimits(correct_mm=1.0, replan_mm=3.0, max_deviation_mm=8.0)
    pts = np.array([[0, 0, 0], [0, 0, 4.0]])
    st = L.LoopState()
    exp_px = project(pts[1])[0]

    def at(dz, dx=0.0):
        tip = np.array([dx, 0, 4.0 + dz])
        return L.Observation(0.0, True, project(tip)[0], tip, 0, 0.0)

    kinds = [L.decide(at(dz, dx), exp_px, pts[1], pts, 1, MM_PER_PX, lim, st, 0.0, False,
                      False).kind for dz, dx in [(0.2, 0), (-2.0, 0), (0, 5.0), (0, 9.0)]]
    assert kinds == ["continue", "correct", "retry", "hold"]
    st.retries = lim.max_retries
    assert L.decide(at(0, 5.0), exp_px, pts[1], pts, 1, MM_PER_PX, lim, st, 0.0, False,
                    False).kind == "replan"
    short = L.decide(at(-2.0), exp_px, pts[1], pts, 1, MM_PER_PX, lim, st, 0.0, False, False)
    assert short.shortfall_mm == pytest.approx(lim.correction_gain * 2.0)


class RollSensitiveTip(TipFollowsInsertion):
    """Past z = 6 mm the tip only stays on the plan when the wire is rolled by -45 deg
    from the plan's roll (it takes the wrong branch otherwise)."""

    def observe(self, after):
        roll = self.robot.rotation
        self.lateral = 0.0 if self.robot.insertion <= 6.0 or abs(roll + 45.0) < 1e-6 else 5.0
        return super().observe(after)


class RollRobot(FakeRobot):
    rotation = 0.0

    def move(self, target, move_id):
        super().move(target, move_id)
        self.rotation = target.guidewire_rotation_deg


def test_tip_leaving_the_plan_retracts_rotates_and_retries_until_on_track():
    clock, robot = Clock(), RollRobot()
    out = make_loop(robot, RollSensitiveTip(robot, clock), clock).run()
    assert out.stop == L.GOAL
    retracts = [m for m in robot.moves if "retry" in m[0]]
    assert len(retracts) == 2  # +45 failed, -45 worked
    assert retracts[0][1].guidewire_insertion_mm < 4.0  # pulled back behind the good node
    assert robot.moves[-1][1].guidewire_rotation_deg == pytest.approx(-45.0)
    assert len({m[0] for m in robot.moves}) == len(robot.moves)
    assert len({m[1] for m in robot.moves}) == len(robot.moves)
