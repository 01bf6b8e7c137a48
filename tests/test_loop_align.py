"""Aligning the tip onto the planned wall contact by turning both tools (LoopLimits.align_mm)."""

import itertools

import numpy as np
import pytest

from navigator import loop as L
from test_loop_state_machine import (MM_PER_PX, CaughtTip, Clock, FakeRobot, RollRobot,
                                     TipFollowsInsertion, project, straight_plan)

WALL_MM = 3.0  # the planned contacts lie on the wall at x = +3 mm, the lumen centre at x = 0


def wall_plan(n=6, radius_mm=WALL_MM):
    plan = straight_plan(n=n)
    for node in plan["nodes"]:
        node["centre"] = list(node["point"])
        node["point"] = [WALL_MM, 0.0, node["point"][2]]
        node["radius_mm"] = radius_mm
    return plan


def obs_at(x, z):
    tip = np.array([x, 0.0, z])
    return L.Observation(0.0, True, project(tip)[0], tip, 0, 0.0)


def decide_at(x, z=4.0, radius_mm=WALL_MM, state=None, **limits):
    plan = wall_plan(radius_mm=radius_mm)
    pts, contacts = L.node_centres(plan), L.node_points(plan)
    return L.decide(obs_at(x, z), project(pts[1])[0], pts[1], pts, 1, MM_PER_PX,
                    L.LoopLimits(**limits), state or L.LoopState(), 0.0, False, False,
                    project(pts), radius_mm, float("nan"), project(contacts[1])[0])


def test_a_tip_on_the_far_wall_of_a_narrow_vessel_is_aligned_once_per_step():
    assert decide_at(-2.0).kind == "align"               # 5 mm across from the contact
    assert "5.00 mm beside the planned wall contact" in decide_at(-2.0).reason
    assert decide_at(WALL_MM - 1.0).kind == "continue"   # 1 mm: within align_mm
    assert decide_at(-2.0, radius_mm=10.0).kind == "continue"  # a wide vessel (the aorta)
    assert decide_at(-2.0, state=L.LoopState(step_aligns=1)).kind == "continue"
    assert decide_at(-2.0, state=L.LoopState(aligns=12)).kind == "continue"  # max_aligns
    assert decide_at(-2.0, align_mm=float("inf")).kind == "continue"        # switched off


def test_the_lag_along_the_route_does_not_count_as_beside_the_contact():
    # on the contact's side of the lumen but 1.9 mm behind node 1: a correction's business
    assert decide_at(WALL_MM, z=4.0 - 1.9).kind == "continue"
    assert decide_at(WALL_MM, z=4.0 - 2.5).kind == "correct"


class TipTurnsWithTheRoll(TipFollowsInsertion):
    """The pre-bent tip rides the wall it points to: x = 3 mm cos(roll - good_deg), so the
    wire's roll `good_deg` puts it on the planned wall (x = +3 mm)."""

    def __init__(self, robot, clock, good_deg):
        super().__init__(robot, clock)
        self.good = good_deg

    def observe(self, after):
        last = self.robot.moves[-1][1] if self.robot.moves else None
        roll = last.guidewire_rotation_deg if last is not None else 0.0
        self.lateral = WALL_MM * np.cos(np.radians(roll - self.good))
        return super().observe(after)


def test_the_loop_turns_the_tools_to_the_roll_that_puts_the_tip_on_the_planned_wall():
    clock, robot = Clock(), FakeRobot()
    events = []
    obs = TipTurnsWithTheRoll(robot, clock, good_deg=240.0)
    plan = wall_plan()
    goal = np.asarray(plan["nodes"][-1]["point"], float)
    out = L.NavigationLoop(
        robot, obs, plan, project, MM_PER_PX,
        at_goal=lambda tip_mm, px: tip_mm is not None and np.linalg.norm(tip_mm - goal) < 0.5,
        clock=clock, sink=events.append).run()
    assert out.stop == L.GOAL
    aligns = [e for e in events if e["type"] == "align"]
    assert len(aligns) == 1 and aligns[0]["turned_deg"] == 240.0  # then it stays on the wall
    assert abs(aligns[0]["errors_mm"]["0"] - 4.5) < 1e-6 and aligns[0]["errors_mm"]["240"] < 0.1
    checks = [e for e in events if e["type"] == "align_check"]
    assert [c["roll_offset_deg"] for c in checks] == list(L.ALIGN_ROLLS_DEG)
    rolls = [m[1].guidewire_rotation_deg for m in robot.moves]
    assert rolls[-1] == 240.0  # the later steps keep the roll found, reached from 300 deg
    assert robot.moves[-2][1].guidewire_rotation_deg == 240.0  # ... the short way
    targets = [m[1] for m in robot.moves]
    assert all(a != b for a, b in itertools.pairwise(targets)), "a motion was sent twice"
    ins = [t.guidewire_insertion_mm for t in targets]
    assert all(b >= a for a, b in itertools.pairwise(ins)), "aligning pulled the wire back"


class HiddenAtTheBestRoll(TipTurnsWithTheRoll):
    """As TipTurnsWithTheRoll, but the tip is not seen at the sweep's look at good_deg."""

    def observe(self, after):
        o = super().observe(after)
        if f"-r{self.good:g}-" in self.robot.moves[-1][0]:
            return L.Observation(o.timestamp, False, frame_index=o.frame_index)
        return o


def test_an_unseen_tip_during_the_sweep_is_never_chosen():
    clock, robot = Clock(), FakeRobot()
    events = []
    loop = L.NavigationLoop(robot, HiddenAtTheBestRoll(robot, clock, good_deg=240.0),
                            wall_plan(), project, MM_PER_PX, at_goal=lambda tip_mm, px: False,
                            clock=clock, sink=events.append, limits=L.LoopLimits(max_steps=40))
    loop.run()
    first = next(e for e in events if e["type"] == "align")
    assert first["errors_mm"]["240"] == float("inf")
    assert first["turned_deg"] in (180.0, 300.0)  # the nearest seen ones (1.5 mm across)


def test_a_contact_farther_than_the_vessel_is_wide_is_not_aligned_to():
    plan = wall_plan()
    plan["nodes"][1]["point"] = [9.0, 0.0, 4.0]  # 9 mm from the tip: not its far wall
    pts, contacts = L.node_centres(plan), L.node_points(plan)
    d = L.decide(obs_at(0.0, 4.0), project(pts[1])[0], pts[1], pts, 1, MM_PER_PX,
                 L.LoopLimits(), L.LoopState(), 0.0, False, False, project(pts), WALL_MM,
                 float("nan"), project(contacts[1])[0])
    assert d.kind == "continue"
    assert L.beside_contact_mm(project([0.0, 0.0, 3.0])[0], project([3.0, 0.0, 4.0])[0],
                               project(pts), 1, MM_PER_PX) == pytest.approx(3.0)


class TipBarelyTurns(TipTurnsWithTheRoll):
    """The tip stays on the far wall whatever the roll: x = -2 mm + 0.3 mm cos(roll - good)."""

    def observe(self, after):
        o = super().observe(after)
        if not o.found:
            return o
        tip = np.array([-2.0 + 0.1 * o.tip_mm[0], 0.0, o.tip_mm[2]])
        return L.Observation(o.timestamp, True, project(tip)[0], tip, o.frame_index, o.arrival)


def test_a_roll_that_does_not_halve_the_distance_is_not_kept():
    clock, robot = Clock(), FakeRobot()
    events = []
    L.NavigationLoop(robot, TipBarelyTurns(robot, clock, good_deg=120.0), wall_plan(), project,
                     MM_PER_PX, at_goal=lambda tip_mm, px: False, clock=clock,
                     sink=events.append, limits=L.LoopLimits(max_steps=60)).run()
    aligns = [e for e in events if e["type"] == "align"]
    assert aligns and all(a["turned_deg"] == 0.0 for a in aligns)
    assert min(aligns[0]["errors_mm"].values()) < aligns[0]["errors_mm"]["0"]  # a bit nearer
    steps = [m[1].guidewire_rotation_deg for m in robot.moves if "step" in m[0]]
    assert set(steps) == {0.0, 360.0}  # the roll they had (one turn on: the short way back)


class AlignedThenOffTheRoute(TipTurnsWithTheRoll):
    """Up to z = 8 mm the tip rides the wall its roll points to (as TipTurnsWithTheRoll);
    beyond, it leaves the route (a wrong branch) whatever the roll."""

    def observe(self, after):
        o = super().observe(after)
        if o.found and self.robot.insertion > 8.0:
            tip = np.array([20.0, 0.0, o.tip_mm[2]])
            return L.Observation(o.timestamp, True, project(tip)[0], tip, o.frame_index,
                                 o.arrival)
        return o


def test_a_retry_searches_the_rolls_from_the_roll_before_the_alignments():
    clock, robot = Clock(), FakeRobot()
    events = []
    L.NavigationLoop(robot, AlignedThenOffTheRoute(robot, clock, good_deg=240.0), wall_plan(),
                     project, MM_PER_PX, at_goal=lambda tip_mm, px: False, clock=clock,
                     sink=events.append, limits=L.LoopLimits(max_steps=40)).run()
    kinds = [e["type"] for e in events if e["type"] in ("align", "retry")]
    assert kinds[:2] == ["align", "retry"]
    assert next(e for e in events if e["type"] == "align")["roll_offset_deg"] == 240.0
    retry = next(e for e in events if e["type"] == "retry")
    assert retry["roll_offset_deg"] == L.RETRY_ROLLS_DEG[0]  # not 240 + 15


def test_a_wire_buckling_behind_a_caught_tip_is_caught_though_the_loop_aligns_at_each_step():
    """The tip caught at z = 6 mm on the far wall (every roll keeps it there): each step is
    corrected and aligned, and the wire fed behind the tip still adds up to a stall (an
    alignment used to forget the length fed: the wire was pushed on to the route's end)."""
    clock, robot = Clock(), RollRobot()
    obs = CaughtTip(robot, clock, lateral_mm=-WALL_MM)
    obs.stop_mm = 6.0
    lim = L.LoopLimits(correct_mm=0.5, stall_mm=15.0, max_retries=0, max_steps=300)
    out = L.NavigationLoop(robot, obs, wall_plan(n=14), project, MM_PER_PX,
                           at_goal=lambda tip_mm, px: False, clock=clock, limits=lim).run()
    kinds = [d["kind"] for d in out.decisions]
    assert kinds.count("align") >= 2, "the scenario must align at more than one step"
    assert out.stop == L.DEVIATION and "tip stalls" in out.reason, out.reason
    # stopped within a stall's length, one step and one correction of where it caught
    fed = max(m[1].guidewire_insertion_mm for m in robot.moves) - obs.stop_mm
    assert fed < lim.stall_mm + 4.0 + lim.max_correction_mm
