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


def buckling_loop(park_within_mm, **limits):
    clock, robot = Clock(), BucklingRobot(stuck_mm=30.0)
    loop = L.NavigationLoop(
        robot, TipFollowsInsertion(robot, clock), following_plan(), project, MM_PER_PX,
        at_goal=lambda tip_mm, tip_px: tip_mm is not None and tip_mm[2] >= 37.5,
        limits=L.LoopLimits(stall_mm=6.0, park_within_mm=park_within_mm, max_steps=120,
                            **limits), clock=clock)
    return loop, robot


def test_a_tip_stalling_near_the_route_end_goes_on_with_the_wire_alone():
    """Parking, the catheter is first taken back, the wire held, to where it was sent when
    the tip was last on schedule: what it was fed since only bowed it into the arch (on the
    twin, classic LCCA 6, 138, 139 and 159 reach the goal so instead of stalling parked)."""
    loop, robot = buckling_loop(park_within_mm=40.0)
    events = []
    loop.sink = lambda e: events.append(e)
    out = loop.run()
    kinds = [d["kind"] for d in out.decisions]
    assert out.stop == L.GOAL and kinds.count("park") == 1 and "retry" not in kinds
    parked = loop.state.catheter_parked_mm
    assert 15.0 < parked < 30.0
    moves = [m[1] for m in robot.moves]
    back = [i for i, (mid, _m) in enumerate(robot.moves) if "take-back" in mid]
    assert len(back) == 1 and sum(e["type"] == "take_back" for e in events) == 1
    i = back[0]
    assert moves[i].guidewire_insertion_mm == pytest.approx(moves[i - 1].guidewire_insertion_mm)
    assert moves[i].catheter_insertion_mm == pytest.approx(parked)
    assert moves[i - 1].catheter_insertion_mm > parked + 5.0  # fed while the tip stalled
    assert parked in [m.catheter_insertion_mm for m in moves[:i - 1]]  # where it was then
    assert all(m.catheter_insertion_mm == pytest.approx(parked) for m in moves[i:])


def test_without_take_back_the_catheter_parks_where_the_stall_left_it():
    loop, robot = buckling_loop(park_within_mm=40.0, park_take_back=False)
    out = loop.run()
    assert out.stop == L.GOAL
    assert not any("take-back" in mid for mid, _m in robot.moves)
    parked = loop.state.catheter_parked_mm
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


def test_the_route_last_vessel_starts_at_its_last_ostium():
    assert L.target_vessel_node([13.0, 13.2, 3.7, 3.5, 3.2], 0.6) == 2
    assert L.target_vessel_node([13.0, 6.0, 5.0, 2.9, 2.8], 0.6) == 3  # aorta, BCA, RCCA
    assert L.target_vessel_node([12.0, 11.0, 10.0], 0.6) == 0          # no ostium
    assert L.target_vessel_node(2.0, 0.6) == 0                         # one radius for all


class SeesCatheter(TipFollowsInsertion):
    """... and shows the catheter's tip at its insertion, `seen` None (not seen) or z < 0
    (seen that far behind it)."""

    def __init__(self, robot, clock, behind_mm):
        super().__init__(robot, clock)
        self.behind = behind_mm

    def observe(self, after):
        obs = super().observe(after)
        tip = [0.0, 0.0, self.robot.cath - (self.behind or 0.0)]
        obs.meta["catheter_tip_px"] = None if self.behind is None else project(tip)[0]
        return obs


def ostium_plan(n=11, gap_mm=10.0):
    """following_plan through an ostium at node 3 (12 mm): radius 12 mm before, 3 mm on."""
    plan = following_plan(n=n, gap_mm=gap_mm)
    for i, node in enumerate(plan["nodes"]):
        node["centre"], node["radius_mm"] = list(node["point"]), 12.0 if i < 3 else 3.0
    return plan


@pytest.mark.parametrize("behind_mm,max_ups", [(0.0, 1), (0.0, 3), (None, 3), (12.0, 3)])
def test_parked_a_further_stall_first_brings_the_catheter_up_over_the_held_wire(behind_mm,
                                                                                max_ups):
    """Classic LCCA 99 on the twin: the wire pushed alone dragged the parked catheter from
    53 mm into the LCCA back to the aorta, and the tip was caught 89 mm in. From the state
    at its second park, the catheter 31 mm in, 20 mm of catheter over the wire, then the
    wire, reached the goal. A catheter seen in the aorta (classic LCCA 2 and 4), or not
    seen, is not pushed: from there it loops in the aorta and pulls the wire back. At most
    max_catch_ups per run (classic LCCA 42: a second one pulled the tip back from 2.5 to
    9 mm before the goal)."""
    class CaughtRobot(BucklingRobot):
        def move(self, target, move_id):
            super().move(target, move_id)
            self.insertion = min(self.tip, 30.0)

    clock, robot = Clock(), CaughtRobot(stuck_mm=30.0)
    lim = L.LoopLimits(stall_mm=6.0, park_within_mm=40.0, max_overfeed_mm=60.0,
                       park_catch_up_mm=10.0, catch_up_depth_mm=10.0, max_catch_ups=max_ups,
                       max_steps=200)
    events = []
    loop = L.NavigationLoop(
        robot, SeesCatheter(robot, clock, behind_mm), ostium_plan(), project, MM_PER_PX,
        at_goal=lambda tip_mm, tip_px: False, limits=lim, clock=clock,
        sink=lambda e: events.append((e["type"], e)))
    out = loop.run()
    parks = [d["catheter_insertion_mm"] for k, d in events if k == "park"]
    assert out.stop == L.OVERFEED and len(parks) >= 3
    ups = [b - a for a, b in zip(parks, parks[1:])]
    catch = [i for i, (mid, _m) in enumerate(robot.moves) if "catch-up" in mid]
    if behind_mm != 0.0:  # not seen, or seen at 29.6 - 12 mm: 5.6 mm past the ostium
        assert catch == [] and all(u == 0.0 for u in ups) and out.catch_ups == 0
        return
    assert all(-1e-9 <= u <= 10.0 + 1e-9 for u in ups)
    moves = [m[1] for m in robot.moves]
    n_up = sum(u > 1e-9 for u in ups)  # a park with the wire too near the catheter: none
    assert len(catch) == n_up == out.catch_ups == sum(k == "catch_up" for k, _d in events)
    assert n_up == min(max_ups, 3)  # 3 further parks here with room for the catheter
    # (taken back at the first park: a catheter parked where the stall left it has 2)
    for i in catch:  # the wire held, the catheter up, twice the follow gap behind the wire
        wire = moves[i].guidewire_insertion_mm
        assert wire == pytest.approx(moves[i - 1].guidewire_insertion_mm)
        assert moves[i].catheter_insertion_mm > moves[i - 1].catheter_insertion_mm
        assert moves[i].catheter_insertion_mm <= wire - 20.0 + 1e-9


@pytest.mark.parametrize("only", [False, True])
def test_with_pull_back_only_a_retry_after_a_park_never_advances_a_tool(only):
    """A retry aims both tools at the last good step's axes less retract_mm; after a park
    (the catheter left 30 mm behind the wire) those lie ahead of the catheter, and the
    pull-back would push it 13 mm on. With pull_back_only neither tool advances."""
    clock, robot = Clock(), FakeRobot()
    loop = L.NavigationLoop(robot, TipFollowsInsertion(robot, clock), following_plan(), project,
                            MM_PER_PX, at_goal=lambda m, p: False,
                            limits=L.LoopLimits(pull_back_only=only), clock=clock)
    st = loop.state
    st.last_axes = dict(dict.fromkeys(L.AXES, 0.0), guidewire_insertion_mm=35.0,
                        catheter_insertion_mm=5.0)
    st.good_step, st.step, st.catheter_parked_mm = 8, 9, 5.0
    loop._retry(L.target_axes(loop.steps[9], st))
    back = next(m for mid, m in robot.moves if "-back-" in mid)
    assert back.guidewire_insertion_mm == pytest.approx(36.0 - 8.0)
    if only:
        assert back.catheter_insertion_mm <= 5.0
    else:
        assert back.catheter_insertion_mm == pytest.approx(26.0 - 8.0)


class CaughtUntilPulledRobot(BucklingRobot):
    """Past 30 mm the wire alone does not move the tip (its buckle takes the feed) until the
    wire is pulled back on its own, the catheter held; then the tip moves with it again."""

    def __init__(self):
        super().__init__(stuck_mm=30.0)
        self.caught = True

    def move(self, target, move_id):
        alone_back = (target.guidewire_insertion_mm < self.wire - 1e-9
                      and abs(target.catheter_insertion_mm - self.cath) < 1e-9)
        super().move(target, move_id)
        self.caught = self.caught and not alone_back
        if self.caught:
            self.tip = min(self.tip, 30.0)
        self.insertion = self.tip


@pytest.mark.parametrize("slack_mm", [0.0, 20.0])
def test_parked_a_further_stall_pulls_the_wire_out_of_its_buckle_first(slack_mm):
    """Classic LCCA 116 on the twin: parked, the wire alone pushed 100 mm on against a tip
    held 38 mm short of the goal, until the overfeed limit. From its second park, the wire
    pulled back 20 mm, then pushed, reached the goal (`navigator whatif`). With
    park_slack_mm the wire is pulled back its stall (at most that far), the catheter held,
    at most max_slack_pulls times; without, the loop holds at the overfeed limit."""
    clock, robot = Clock(), CaughtUntilPulledRobot()
    events = []
    loop = L.NavigationLoop(
        robot, TipFollowsInsertion(robot, clock), following_plan(), project, MM_PER_PX,
        at_goal=lambda tip_mm, tip_px: tip_mm is not None and tip_mm[2] >= 37.5,
        limits=L.LoopLimits(stall_mm=6.0, park_within_mm=40.0, max_overfeed_mm=30.0,
                            park_slack_mm=slack_mm, max_steps=200), clock=clock,
        sink=lambda e: events.append(e))
    out = loop.run()
    pulls = [i for i, (mid, _m) in enumerate(robot.moves) if "slack" in mid]
    assert len(pulls) == out.slack_pulls == sum(e["type"] == "slack" for e in events)
    if slack_mm == 0.0:
        assert out.stop == L.OVERFEED and pulls == []
        return
    assert out.stop == L.GOAL and 1 <= len(pulls) <= loop.limits.max_slack_pulls
    moves = [m[1] for m in robot.moves]
    for i in pulls:  # the wire alone back, at most park_slack_mm, the catheter held
        back = moves[i - 1].guidewire_insertion_mm - moves[i].guidewire_insertion_mm
        assert 0.5 <= back <= slack_mm + 1e-9
        assert moves[i].catheter_insertion_mm == moves[i - 1].catheter_insertion_mm
        assert moves[i].guidewire_insertion_mm - moves[i].catheter_insertion_mm >= 20.0 - 1e-9
