"""Aiming the roll with the second plane before an ostium the route's branch shares with
another (`NavigationLoop._aim`, `phantoms.shared_ostium`, `triangulate_direction`)."""

import itertools

import numpy as np
import pytest

from navigator import loop as L
from navigator.anatomy.phantoms import phantom_centerlines, shared_ostium
from navigator.imaging.carm import load_carm
from navigator.registration import triangulate_direction

from test_loop_align import decide_at
from test_loop_second_view import pose
from test_loop_state_machine import (MM_PER_PX, Clock, FakeRobot, TipFollowsInsertion,
                                     project, straight_plan)

OSTIUM = np.array([0.0, 0.0, 26.0])  # the route runs up +z; the branches part across +-y
INTO, OTHER = np.array([0.0, 1.0, 0.0]), np.array([0.0, -1.0, 0.0])


def test_two_planes_give_the_wire_tips_direction_in_3d():
    a = load_carm().with_view(45.0, 0.0)
    b = a.with_view(-45.0, 0.0)
    reg = pose()
    p = np.array([5.0, -10.0, 40.0])
    for u in ([0.0, 1.0, 0.0], [0.6, -0.0, 0.8], [-0.3, 0.5, -0.81]):
        u = np.asarray(u) / np.linalg.norm(u)
        pa, qa = reg.project(a, np.stack([p, p + 3.0 * u]))
        pb, qb = reg.project(b, np.stack([p, p + 3.0 * u]))
        got = triangulate_direction(pa, (qa - pa) / np.linalg.norm(qa - pa), a,
                                    pb, (qb - pb) / np.linalg.norm(qb - pb), b, reg)
        assert got == pytest.approx(u, abs=1e-3)  # signed: it points where the tip points
    one_view = triangulate_direction(pa, [1.0, 0.0], a, pa, [1.0, 0.0], a, reg)
    assert np.isnan(one_view).all()


def test_the_bovine_arch_has_the_bca_and_lcca_share_one_ostium_and_the_others_not():
    cl = phantom_centerlines("bovine")
    point, into, others = shared_ostium("bovine", "LCCA")
    assert point == pytest.approx(cl["LCCA"][0][0]) and point == pytest.approx(cl["BCA"][0][0])
    assert len(others) == 1 and float(into @ others[0]) < 0.9  # they part
    assert np.linalg.norm(into) == pytest.approx(1.0)
    _bca, into_bca, [lcca] = shared_ostium("bovine", "RCCA")  # the RCCA's way: the BCA
    assert into_bca == pytest.approx(others[0]) and lcca == pytest.approx(into)
    for kind in ("classic", "vertebral"):
        assert shared_ostium(kind, "LCCA") is None and shared_ostium(kind, "RCCA") is None


def branch_plan(n=10, step_mm=4.0):
    """The straight plan, its first nodes in a wide parent vessel (radius 12 mm) up to the
    shared ostium at z = 26 mm, the rest in a narrow branch (3 mm)."""
    plan = straight_plan(n=n, step_mm=step_mm)
    for node in plan["nodes"]:
        node["centre"] = list(node["point"])
        node["radius_mm"] = 12.0 if node["point"][2] < OSTIUM[2] else 3.0
    return plan


class TipPointsWithTheRoll:
    """A second plane that triangulates the tip where the main plane saw it and its direction
    turning with the wire's roll across the two branches: into the route's at `good_deg`."""

    def __init__(self, robot, good_deg, tip_mm=None):
        self.robot, self.good, self.tip_mm, self.looks = robot, good_deg, tip_mm, 0

    def __call__(self, obs):
        self.looks += 1
        roll = self.robot.moves[-1][1].guidewire_rotation_deg if self.robot.moves else 0.0
        a = np.radians(roll - self.good)
        return {"found": True, "verdict": "unsure",
                "tip_mm": list(self.tip_mm if self.tip_mm is not None else obs.tip_mm),
                "tip_direction": [0.0, float(np.cos(a)), float(np.sin(a))]}


def run_aimed(second_view=None, ostium=(OSTIUM, INTO, OTHER[None]), **limits):
    clock, robot = Clock(), FakeRobot()
    plan, events = branch_plan(), []
    goal = np.asarray(plan["nodes"][-1]["point"], float)
    view = second_view(robot) if second_view else None
    out = L.NavigationLoop(
        robot, TipFollowsInsertion(robot, clock), plan, project, MM_PER_PX,
        at_goal=lambda tip_mm, px: tip_mm is not None and np.linalg.norm(tip_mm - goal) < 0.5,
        clock=clock, sink=events.append, limits=L.LoopLimits(**limits), second_view=view,
        shared_ostium=ostium).run()
    return out, robot, events, view


def test_before_a_shared_ostium_the_roll_is_aimed_into_the_routes_branch_once():
    """The tip seen 22 mm before the ostium: both tools turned through the 11 other rolls,
    each looked at with the second plane; the roll whose tip points into the route's branch
    (210 deg) is kept for the rest of the run, and the tip goes on to the goal. Each move is
    new, none pulls the wire back, and one aim is made on the one approach."""
    out, robot, events, view = run_aimed(lambda r: TipPointsWithTheRoll(r, 210.0))
    assert out.stop == L.GOAL and out.aims == 1
    [aim] = [e for e in events if e["type"] == "aim"]
    assert aim["turned_deg"] == 210.0 and aim["ostium_mm"] == pytest.approx(22.0)
    assert aim["scores"]["210"] == pytest.approx(2.0) and aim["scores"]["30"] < 0
    checks = [e for e in events if e["type"] == "aim_check"]
    assert [c["roll_offset_deg"] for c in checks] == list(L.AIM_ROLLS_DEG)
    assert view.looks == 1 + len(L.AIM_ROLLS_DEG) + 1  # and the goal's confirmation
    after = [m[1] for m in robot.moves if "-aim" not in m[0]][1:]
    assert after and all(t.guidewire_rotation_deg == 210.0 for t in after)
    targets = [m[1] for m in robot.moves]
    assert all(a != b for a, b in itertools.pairwise(targets)), "a motion was sent twice"
    ins = [t.guidewire_insertion_mm for t in targets]
    assert all(b >= a for a, b in itertools.pairwise(ins)), "the aim pulled the wire back"
    # from the aim on, the tip (within aim_keep_mm of the ostium) is not aligned: logged
    near = [e["state"]["near_aim"] for e in events if e["type"] == "decision"]
    assert near[0] is False and len(near) > 2 and all(near[1:])


def test_no_aim_without_a_second_plane_a_shared_ostium_or_aims_left():
    for kw in ({"second_view": None},
               {"ostium": None},
               {"max_aims": 0}):
        kw.setdefault("second_view", lambda r: TipPointsWithTheRoll(r, 210.0))
        out, robot, events, _ = run_aimed(**kw)
        assert out.stop == L.GOAL and out.aims == 0
        assert not [e for e in events if e["type"].startswith("aim")]
        assert all(m[1].guidewire_rotation_deg == 0.0 for m in robot.moves)


def test_a_tip_the_second_plane_puts_outside_the_window_is_not_aimed_from():
    """The main plane's back-projection puts the tip 22 mm before the ostium, the second
    plane 40 mm (the ray's depth was wrong): nothing turns, and the aim stays armed for
    the next look, which the second plane again puts outside."""
    far = np.array([0.0, 0.0, -14.0])
    out, robot, events, _ = run_aimed(lambda r: TipPointsWithTheRoll(r, 210.0, far))
    assert out.stop == L.GOAL and out.aims == 0
    skipped = [e for e in events if e["type"] == "aim_skipped"]
    assert len(skipped) >= 2 and all(e["ostium_mm"] == pytest.approx(40.0) for e in skipped)
    assert all(m[1].guidewire_rotation_deg == 0.0 for m in robot.moves)


def test_after_an_aim_a_tip_near_the_ostium_is_not_aligned():
    assert decide_at(-2.0).kind == "align"
    assert decide_at(-2.0, state=L.LoopState(near_aim=True)).kind == "continue"


@pytest.fixture(scope="module")
def bovine_run(tmp_path_factory):
    """The first 40 commands of a twin run to the bovine LCCA (realistic losses, the
    biplane's second plane): the tip comes up to the shared BCA/LCCA ostium."""
    from dataclasses import replace

    from navigator.app import RunConfig, run_navigation
    from navigator.twin.rig import TwinSettings

    rec = tmp_path_factory.mktemp("runs") / "bovine-lcca"
    cfg = RunConfig(anatomy="bovine", target="lcca", record=rec, seed=193,
                    twin=TwinSettings(losses="realistic", speedup=200.0),
                    limits=replace(L.LoopLimits(), max_steps=40))
    return run_navigation(cfg), rec


def test_on_the_twin_the_aim_triangulates_the_tips_true_direction(bovine_run):
    """Each aim's looks carry the tip's direction from both planes' frames; it agrees with
    the twin's true tip direction (its last 4 mm, logged, never read by the loop) within
    20 deg in the median, and the roll kept is the best scored."""
    from navigator.recording import Recording

    res, rec = bovine_run
    events = Recording.open(rec).events()
    aims = [e for e in events if e.get("type") == "aim"]
    assert aims and res.outcome.aims == len(aims)
    for aim in aims:
        assert L.LoopLimits().aim_near_mm <= aim["ostium_mm"] <= L.LoopLimits().aim_far_mm
        best = max(aim["scores"], key=aim["scores"].get)
        assert aim["turned_deg"] == float(best)
    truth = {e["index"]: e["truth"] for e in events if e.get("kind") == "frame"}
    angles = []
    for e in events:
        if e.get("type") == "aim_check" and e.get("tip_direction") is not None:
            g = np.asarray(truth[e["frame_index"]]["guidewire"], float)
            d = (g[-1] - g[-3]) / np.linalg.norm(g[-1] - g[-3])
            angles.append(np.degrees(np.arccos(np.clip(d @ e["tip_direction"], -1, 1))))
    assert len(angles) >= 8 and np.median(angles) < 20.0
