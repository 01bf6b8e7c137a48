"""Ostium probes: a wire that slides on past a branch's ostium is tried at every turn, the
catheter parked before the ostium and the wire alone advanced, until one turn takes it in."""

import numpy as np
import pytest

from navigator import loop as L
from test_loop_park import following_plan
from test_loop_state_machine import MM_PER_PX, Clock, FakeRobot, project

OSTIUM_Z = 20.0  # mm: the route leaves a wide vessel for a narrow one here


class SlidingRobot(FakeRobot):
    """The wire's tip follows its insertion along +z; past the ostium it slides sideways
    (off the route) unless both tools are turned to `good_deg` (+-10 deg) and the catheter
    stays parked (not pushed with the wire) from there on."""

    def __init__(self, good_deg):
        super().__init__()
        self.good, self.tip = good_deg, np.zeros(3)
        self.cath = 0.0

    def move(self, target, move_id):
        super().move(target, move_id)
        z = target.guidewire_insertion_mm
        pushed = target.catheter_insertion_mm > self.cath + 1e-9
        self.cath = target.catheter_insertion_mm
        aimed = self.good is not None and not pushed and abs(
            (target.guidewire_rotation_deg - self.good + 180.0) % 360.0 - 180.0) <= 10.0
        if z > OSTIUM_Z and not (aimed or abs(self.tip[0]) < 1e-9 and self.tip[2] > OSTIUM_Z):
            self.tip = np.array([1.5 * (z - OSTIUM_Z), 0.0, OSTIUM_Z])  # on past the ostium
        else:
            self.tip = np.array([0.0, 0.0, z])


class SeesTip:
    def __init__(self, robot, clock):
        self.robot, self.clock, self.i = robot, clock, 0

    def observe(self, after):
        self.clock.t += 0.05
        self.i += 1
        tip = self.robot.tip.copy()
        return L.Observation(self.clock.t, True, project(tip)[0], tip, self.i, self.clock.t)


def wide_then_narrow(pts):
    """mm: a 12 mm vessel, then past the ostium at z = OSTIUM_Z a 4 mm branch."""
    return np.where(np.asarray(pts)[:, 2] < OSTIUM_Z, 12.0, 4.0)


def probing_loop(good_deg, shared_ostium=None, radius=wide_then_narrow, **limits):
    clock, robot = Clock(), SlidingRobot(good_deg)
    events = []
    loop = L.NavigationLoop(
        robot, SeesTip(robot, clock), following_plan(n=16, gap_mm=10.0), project, MM_PER_PX,
        at_goal=lambda tip_mm, tip_px: tip_mm is not None and tip_mm[2] >= 56.0,
        limits=L.LoopLimits(**{"max_steps": 400, "max_retries": 3, "align_mm": np.inf,
                               **limits}), clock=clock,
        sink=events.append,
        node_radius=radius, shared_ostium=shared_ostium)
    return loop, robot, events


# the branch at z = 20 mm shares its ostium with one parting sideways (a bovine-type arch)
SHARED = (np.array([0.0, 0.0, OSTIUM_Z]), np.array([0.0, 0.0, 1.0]), np.array([[1.0, 0.0, 0.0]]))


def test_a_wire_sliding_past_an_ostium_is_probed_at_every_turn_until_one_takes_it_in():
    """At the first retry the tools are pulled back probe_back_mm and turned 0, 30, ...
    deg, the wire alone advanced each time: the first turn with the tip seen in the branch
    (here 150 deg) is kept, the catheter parked, and the wire goes on to the goal."""
    loop, robot, events = probing_loop(150.0, probe_after_replans=0)
    out = loop.run()
    assert out.stop == L.GOAL
    found = [e for e in events if e["type"] == "probe_found"]
    assert len(found) == 1 and found[0]["roll_offset_deg"] == pytest.approx(150.0)
    checks = [e for e in events if e["type"] == "probe_check"]
    assert {c["roll_offset_deg"] for c in checks} == {float(r) for r in range(0, 180, 30)}
    last = {c["roll_offset_deg"]: c["node"] for c in checks}  # each turn's last look
    assert all(last[r] == -2 for r in last if r < 150.0) and last[150.0] > 5
    probe = [(mid, m) for mid, m in robot.moves if "probe1" in mid]
    back = probe[0][1]
    before = robot.moves[robot.moves.index(probe[0]) - 1][1]
    assert back.guidewire_insertion_mm == pytest.approx(before.guidewire_insertion_mm - 20.0)
    parked = back.catheter_insertion_mm
    after = robot.moves[robot.moves.index(probe[-1]):]
    assert all(m.catheter_insertion_mm == pytest.approx(parked) for _mid, m in after)
    assert not any(e["type"] == "retry" for e in events)


def test_probes_wait_for_their_replans_and_a_probe_that_finds_no_turn_gives_way_to_the_retry():
    """With no turn that takes the wire in, the probe ends with the tools back where it
    began and the ordinary retry follows; without probes (the default) or before the
    replans asked for, the retry comes at once."""
    loop, robot, events = probing_loop(None, probe_after_replans=0, max_probes=1)
    loop.run()
    kinds = [e["type"] for e in events if e["type"] in ("probe", "retry", "probe_found")]
    assert kinds[:2] == ["probe", "retry"] and "probe_found" not in kinds
    ids = [mid for mid, _m in robot.moves]
    end = max(i for i, mid in enumerate(ids) if "probe1-end" in mid)  # its last part
    assert robot.moves[end][1] == next(m for mid, m in robot.moves if "probe1-back" in mid)
    assert "retry1-back" in ids[end + 1]
    for limits in ({}, {"probe_after_replans": 1}):
        loop, robot, events = probing_loop(150.0, **limits)
        loop.run()
        assert not any(e["type"] == "probe" for e in events)
        assert any(e["type"] == "retry" for e in events)


def test_a_probe_waits_for_an_ostium_within_its_reach_of_the_tip():
    """probe_reach_mm: the ostium (the route's radius drop at z = 20 mm) must lie at most
    that far along the route beyond the node nearest the tip; a tip 4 mm past it is in
    reach of any probe. max_probes counts the probes at this ostium (their ostium nodes'
    lumens meet its), not those at another."""
    loop, _robot, _events = probing_loop(150.0, probe_after_replans=0, probe_reach_mm=15.0)

    def seen_at(z_mm, x_mm=3.0):
        tip = np.array([x_mm, 0.0, z_mm])
        return L.Observation(0.0, True, project(tip)[0], tip, 1, 0.0)

    j = loop._ostium_ahead()
    assert loop.points[j][2] == pytest.approx(OSTIUM_Z)
    assert loop._arc_to_node_mm(np.array([3.0, 0.0, 0.0]), j) == pytest.approx(OSTIUM_Z)
    assert not loop._probe_due(seen_at(0.0))    # 20 mm short of it
    assert loop._probe_due(seen_at(8.0))        # 12 mm short
    assert loop._probe_due(seen_at(24.0))       # past it
    elsewhere = (loop.points[j] + [0.0, 0.0, 30.0], 4.0)  # another ostium's probes
    loop.state.probed = [elsewhere] * loop.limits.max_probes
    assert loop._probe_due(seen_at(8.0))
    here = (loop.points[j] + [0.0, 0.0, 6.0], 4.0)  # this ostium's, the nodes moved 6 mm
    loop.state.probed = [elsewhere] + [here] * loop.limits.max_probes
    assert not loop._probe_due(seen_at(8.0))    # none left here


def test_the_ostium_ahead_is_the_first_node_narrower_than_the_widest_behind_it():
    """A node at the ostium's mouth, its radius between the two vessels' (stEVE RCCA: aorta
    12.8, 9.6, BCA 6.8 mm), does not hide the ostium (each node at least 0.6 times its
    predecessor: only the BCA's end would count, 49 mm on); past it, the next ostium is
    the branch's own narrowing, not one node measured narrow (a crease of the wall)."""
    def tapered(pts):
        z = np.asarray(pts)[:, 2]
        r = np.select([z < OSTIUM_Z - 4.0, z < OSTIUM_Z, z < 40.0], [12.0, 9.0, 6.5], 2.5)
        return np.where(np.isclose(z, 32.0), 0.1, r)

    loop, _robot, _events = probing_loop(150.0, radius=tapered)
    z = loop.points[:, 2]
    j = loop._ostium_ahead()
    assert j == int(np.argmax(z >= OSTIUM_Z)) and z[j - 1] >= OSTIUM_Z - 4.0
    loop.state.good_step = j + 1
    assert loop._ostium_ahead() == int(np.argmax(z >= 40.0))


def test_on_a_route_through_a_shared_ostium_the_probe_comes_at_the_first_retry():
    """probe_at_shared_ostium (the default): with the route's branch sharing its ostium
    (`shared_ostium`), probes need no replan first, as probe_after_replans 0 (the 288's
    bovine runs, README); off, or with no shared ostium, the retry comes at once."""
    loop, robot, events = probing_loop(150.0, shared_ostium=SHARED)
    out = loop.run()
    kinds = [e["type"] for e in events if e["type"] in ("probe", "retry", "probe_found")]
    assert kinds[:2] == ["probe", "probe_found"] and "retry" not in kinds
    assert out.stop == L.GOAL and robot.tip[2] >= 56.0
    for ostium, limits in ((SHARED, {"probe_at_shared_ostium": False}), (None, {})):
        loop, _robot, events = probing_loop(150.0, shared_ostium=ostium, **limits)
        loop.run()
        assert not any(e["type"] == "probe" for e in events)
        assert any(e["type"] == "retry" for e in events)
