"""Park: a tip that stalls near the route's end goes on with the wire alone, the following
catheter staying where it is."""

import numpy as np
import pytest

from navigator import loop as L
from test_loop_state_machine import (MM_PER_PX, Clock, FakeRobot, TipFollowsInsertion,
                                     project, straight_plan)


def following_plan(n=11, gap_mm=10.0):
    """straight_plan with the catheter following gap_mm behind the wire."""
    plan = straight_plan(n=n)
    plan["execution"] = {"follow_gap_mm": gap_mm}
    for s in plan["steps"]:
        ab = s["absolute"]
        ab["catheter_insertion_mm"] = max(0.0, ab["guidewire_insertion_mm"] - gap_mm)
    return plan


class BucklingRobot(FakeRobot):
    """Past `stuck_mm` the tip does not move while both tools are pushed together (they
    buckle behind it); the wire pushed alone, or pulled back, moves it."""

    def __init__(self, stuck_mm):
        super().__init__()
        self.stuck, self.tip, self.wire, self.cath = stuck_mm, 0.0, 0.0, 0.0
        self.catheter_moves = []

    def move(self, target, move_id):
        d = target.guidewire_insertion_mm - self.wire
        together = target.catheter_insertion_mm > self.cath + 1e-9
        super().move(target, move_id)
        if d < 0 or not (together and self.tip >= self.stuck):
            self.tip = max(0.0, self.tip + d)
        self.wire, self.cath = target.guidewire_insertion_mm, target.catheter_insertion_mm
        self.catheter_moves.append(self.cath)
        self.insertion = self.tip  # what TipFollowsInsertion shows


def buckling_loop(park_within_mm):
    clock, robot = Clock(), BucklingRobot(stuck_mm=30.0)
    loop = L.NavigationLoop(
        robot, TipFollowsInsertion(robot, clock), following_plan(), project, MM_PER_PX,
        at_goal=lambda tip_mm, tip_px: tip_mm is not None and tip_mm[2] >= 37.5,
        limits=L.LoopLimits(stall_mm=6.0, park_within_mm=park_within_mm, max_steps=120),
        clock=clock)
    return loop, robot


def test_a_tip_stalling_near_the_route_end_goes_on_with_the_wire_alone():
    loop, robot = buckling_loop(park_within_mm=40.0)
    out = loop.run()
    kinds = [d["kind"] for d in out.decisions]
    assert out.stop == L.GOAL and kinds.count("park") == 1 and "retry" not in kinds
    parked = loop.state.catheter_parked_mm
    assert 15.0 < parked < 30.0
    assert robot.catheter_moves[-1] == pytest.approx(parked)
    assert max(robot.catheter_moves) == pytest.approx(parked)  # it never moved on


def test_without_parking_the_buckling_tools_are_retried_and_never_get_there():
    loop, robot = buckling_loop(park_within_mm=0.0)
    out = loop.run()
    kinds = [d["kind"] for d in out.decisions]
    assert out.stop != L.GOAL and "park" not in kinds and "retry" in kinds


def test_park_is_decided_only_near_the_end_for_a_following_catheter_parked_or_not():
    """Parked already, a further stall goes on with the wire alone too: a retry's pull-back
    let the wire buckled in the arch spring the tip back out of the target vessel (classic
    LCCA 42 on the twin: 24 mm back for 36 mm of wire taken back, then held at the overfeed
    limit; from that stall, 30 mm more wire alone reached the goal)."""
    pts = np.array([[0.0, 0, z] for z in range(0, 101, 10)])
    px = project(pts)
    lim = L.LoopLimits(stall_mm=6.0, park_within_mm=40.0)

    def decision(tip_z, **state):
        st = L.LoopState(feed_mm=20.0, window_arc_mm=tip_z - 1.0, catheter_follows=True)
        for key, val in state.items():
            setattr(st, key, val)
        obs = L.Observation(1.0, True, project([0, 0, tip_z])[0], np.array([0, 0, tip_z]), 1)
        k = int(tip_z // 10) + 2  # the node two ahead: the tip lags
        return L.decide(obs, px[k], pts[k], pts, k, MM_PER_PX, lim, st, 1.0, False, False,
                        px, 2.0).kind

    assert decision(75.0) == "park"
    assert decision(45.0) == "retry"                       # 55 mm before the end
    assert decision(75.0, catheter_parked_mm=50.0) == "park"   # parked already: on again
    assert decision(45.0, catheter_parked_mm=50.0) == "retry"
    assert decision(75.0, catheter_follows=False) == "retry"


def test_a_tip_caught_for_good_after_a_park_is_held_at_the_overfeed_limit():
    """Parked, the wire alone goes on at every further stall, never beyond max_overfeed_mm
    past the route's full insertion (40 mm): there the loop holds."""
    class CaughtRobot(BucklingRobot):  # the wire alone does not move the tip past 30 mm
        def move(self, target, move_id):
            super().move(target, move_id)
            self.insertion = min(self.tip, 30.0)

    clock, robot = Clock(), CaughtRobot(stuck_mm=30.0)
    loop = L.NavigationLoop(
        robot, TipFollowsInsertion(robot, clock), following_plan(), project, MM_PER_PX,
        at_goal=lambda tip_mm, tip_px: tip_mm is not None and tip_mm[2] >= 37.5,
        limits=L.LoopLimits(stall_mm=6.0, park_within_mm=40.0, max_overfeed_mm=30.0,
                            max_steps=200), clock=clock)
    out = loop.run()
    kinds = [d["kind"] for d in out.decisions]
    assert out.stop == L.OVERFEED and robot.held
    assert kinds.count("park") >= 2 and "retry" not in kinds
    assert max(m[1].guidewire_insertion_mm for m in robot.moves) <= 40.0 + 30.0 + 1e-9


def test_a_retry_or_a_new_plan_lets_the_catheter_follow_again():
    loop, robot = buckling_loop(park_within_mm=40.0)
    loop.state.catheter_parked_mm = 12.0
    assert L.target_axes(loop.steps[5], loop.state)["catheter_insertion_mm"] == 12.0
    loop._retry(L.target_axes(loop.steps[5], loop.state))
    assert np.isnan(loop.state.catheter_parked_mm)
    assert L.target_axes(loop.steps[5], loop.state)["catheter_insertion_mm"] == pytest.approx(14.0)
    loop.state.catheter_parked_mm = 12.0
    loop._set_plan(following_plan())
    assert np.isnan(loop.state.catheter_parked_mm)
