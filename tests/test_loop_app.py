"""The run's wiring around the loop: feasible plans, the lumen corridor, the goal, the bench."""

import numpy as np
import pytest

from navigator import app as A
from navigator.anatomy import load
from navigator.anatomy.shapes import straight_tube
from navigator.imaging.carm import load_carm
from navigator.registration import Registration


@pytest.fixture(scope="module")
def classic():
    return load("classic")


def test_path_excursion_is_zero_inside_the_lumen_and_the_depth_outside():
    tube = straight_tube(60.0, 5.0, 400)
    lo, hi = tube.vertices[:, 2].min(), tube.vertices[:, 2].max()
    mid = 0.5 * (lo + hi)
    inside = np.array([[0, 0, mid - 10], [0, 0, mid + 10]], float)
    through = np.array([[0, 0, mid - 10], [12.0, 0, mid], [0, 0, mid + 10]], float)
    assert A.path_excursion_mm(tube, inside).max() == pytest.approx(0.0)
    ex = A.path_excursion_mm(tube, through)
    assert ex.max() > 5.0  # the bend point lies 12 mm off the axis, 7 mm through the wall


def test_node_radii_match_local_radius_on_a_tube_and_the_phantom(classic):
    """The batched radii are regions.local_radius (same chord), on the wall and in the lumen."""
    from navigator.anatomy.regions import local_radius

    tube = straight_tube(60.0, 5.0, 2000)
    lo, hi = tube.vertices[:, 2].min(), tube.vertices[:, 2].max()
    z = np.linspace(lo + 10, hi - 10, 7)
    P = np.c_[np.linspace(-4, 4, 7), np.zeros(7), z]
    assert np.allclose(A.node_radii(tube, P), 5.0, atol=0.1)
    p = A.make_plan(classic, "LCCA", 0)
    pts = np.array([n.point for n in p.nodes])
    got = A.node_radii(classic, pts)
    ref = np.array([local_radius(classic, q) for q in pts])
    # the nearest face of a point on an edge may differ (a tie): nearly all agree exactly
    assert np.mean(np.isclose(got, ref, atol=1e-6)) > 0.9
    assert np.nanmax(np.abs(got - ref)) < 1.5


def _creased_tube(length_mm: float = 60.0, radius_mm: float = 5.0, spike_mm: float = 9.0):
    """A straight tube along z whose cross-section (a 32-gon of `radius_mm`) has one corner
    pulled out to x = `spike_mm`: a wall crease with a 27 deg lumen wedge along the tube."""
    from navigator.anatomy.model import Anatomy

    a = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    ring = np.c_[radius_mm * np.cos(a), radius_mm * np.sin(a)]
    ring[0] = (spike_mm, 0.0)
    z = np.arange(0.0, length_mm + 1e-9, 2.0)
    k, m = len(ring), len(z)
    V = np.r_[np.c_[np.tile(ring, (m, 1)), np.repeat(z, k)], [[0, 0, z[0]], [0, 0, z[-1]]]]
    at = lambda j, i: j * k + i % k
    F = [f for j in range(m - 1) for i in range(k) for f in (
        (at(j, i), at(j, i + 1), at(j + 1, i + 1)), (at(j, i), at(j + 1, i + 1), at(j + 1, i)))]
    sides = len(F)
    F += [(m * k, at(0, i + 1), at(0, i)) for i in range(k)]
    F += [(m * k + 1, at(m - 1, i), at(m - 1, i + 1)) for i in range(k)]
    caps = np.arange(len(F)) >= sides
    return Anatomy(V, np.array(F), cap_faces=caps, name="creased tube")


def test_a_chord_on_a_wall_crease_is_measured_along_the_smoothed_normal():
    """On the crease the face's own inward normal leaves the lumen through the next face
    (stEVE's coarse mesh: radii of 0.07 mm among 3.4): the chord runs along the corner
    normals' mean instead, across the lumen, and the route's lumen centre there lies in the
    lumen."""
    from navigator.geometry import closest_points, contains_points, ray_hits
    from navigator.planning.planner import context

    tube = _creased_tube()
    on_crease, on_wall = np.array([[9.0, 0.0, 31.0]]), np.array([[0.0, 5.0, 31.0]])
    S = context(tube).S
    face = np.asarray(closest_points(S, on_crease)[1], int)
    t_face = ray_hits(S, on_crease, -tube.face_normals[face], skip_faces=face)[0]
    assert not (np.isfinite(t_face[0]) and 0.5 * t_face[0] >= A.MIN_LUMEN_RADIUS_MM)
    r, u, crease, _face = A.lumen_chords(tube, np.r_[on_crease, on_wall])
    assert crease.tolist() == [True, False]
    assert r[0] == pytest.approx(7.0, abs=0.05)  # from x = 9 across the axis to x = -5
    assert np.allclose(u[0], [-1, 0, 0], atol=1e-6)
    assert r[1] == pytest.approx(5.0 * np.cos(np.pi / 32), abs=0.05)  # a 32-gon's apothem
    route = np.array([[0.0, 5.0, 25.0], [0.0, 5.0, 28.0], [9.0, 0.0, 31.0], [0.0, 5.0, 34.0]])
    centres, radii = A.lumen_centres(tube, route)
    assert radii[2] == pytest.approx(np.median(A.node_radii(tube, route)), abs=1e-9)
    assert np.all(contains_points(S, centres))
    assert abs(centres[2, 1]) < 1e-6 and 0.0 < centres[2, 0] < 9.0  # on the crease's side


def test_a_node_with_no_chord_takes_its_neighbours_radius(monkeypatch):
    """No chord even along the smoothed normal (NaN): the node's radius is the median of
    its neighbours' (+-3 nodes), not 0 (a corridor pinched onto the wall)."""
    tube = straight_tube(60.0, 5.0, 2000)
    route = np.c_[np.zeros(5), np.full(5, 5.0), np.linspace(20, 40, 5)]
    r, u, crease, face = A.lumen_chords(tube, route)
    r = r.copy()
    r[2] = np.nan
    monkeypatch.setattr(A, "lumen_chords", lambda anatomy, points: (r.copy(), u, crease, face))
    _centres, radii = A.lumen_centres(tube, route)
    assert radii[2] == pytest.approx(np.median(np.delete(r, 2)), abs=1e-9)


def _leaving_first(monkeypatch, n: int, by_mm: float = 13.6) -> None:
    """The first `n` plans that make_plan measures leave the lumen by `by_mm` (which seeds
    leave it on a phantom depends on the machine: its mesh and the RRT's floats differ)."""
    real, calls = A.path_excursion_mm, []

    def excursion(anatomy, points):
        calls.append(1)
        ex = real(anatomy, points)
        return np.maximum(ex, by_mm) if len(calls) <= n else ex

    monkeypatch.setattr(A, "path_excursion_mm", excursion)


def test_plan_leaving_the_lumen_is_replaced_by_a_feasible_one(classic, monkeypatch):
    """A first seed whose plan launches 13.6 mm through tissue (as classic RCCA seed 0's did
    on the machine of 2026-12-12) is not kept: another seed's, inside the lumen, is."""
    _leaving_first(monkeypatch, 1)
    p = A.make_plan(classic, "RCCA", 0)
    tried = p.stats["feasibility"]
    assert tried[0]["seed"] == 0 and tried[0]["excursion_mm"] > A.MAX_EXCURSION_MM
    assert p.success and p.seed != 0
    assert A.path_excursion_mm(classic, [n.point for n in p.nodes]).max() <= A.MAX_EXCURSION_MM


def test_only_the_kept_plan_gets_robot_steps(classic, monkeypatch):
    """The seeds tried are planned without steps; the kept plan's are eq. d_g/d_c/phi of
    its nodes, computed once."""
    from navigator import kinematics

    calls = []
    real = kinematics.plan_steps
    monkeypatch.setattr(kinematics, "plan_steps", lambda nodes: calls.append(1) or real(nodes))
    p = A.make_plan(classic, "RCCA", 0)  # all PLAN_ATTEMPTS seeds are tried
    assert len(p.stats["feasibility"]) >= 2 and calls == [1]
    assert list(p.steps) == real(p.nodes) and len(p.steps) == len(p.nodes) - 1


def test_execution_plan_carries_lumen_centres_and_reaches_on_to_the_target(classic):
    p = A.make_plan(classic, "LCCA", 0)
    d = A.execution_plan(p, "steered", [0, -1.0, 0], classic)
    for n in d["nodes"]:
        assert len(n["centre"]) == 3 and n["radius_mm"] > 0
    goal = classic.landmarks["LCCA"][-1]
    last = np.asarray(d["nodes"][-1]["centre"])
    assert np.linalg.norm(last - goal) < 1e-6 or d["nodes"][-1]["primitive"] != "approach"
    assert len(d["steps"]) == len(d["nodes"]) - 1
    ins = [s["absolute"]["guidewire_insertion_mm"] for s in d["steps"]]
    assert all(b >= a - 1e-9 for a, b in zip(ins[-5:], ins[-4:]))
    # the wire always sticks out of the catheter far enough to be seen
    assert all(s["absolute"]["guidewire_insertion_mm"] - s["absolute"]["catheter_insertion_mm"]
               >= 10.0 - 1e-9 for s in d["steps"] if s["absolute"]["catheter_insertion_mm"] > 0)
    # steered "hold" policy: the rolls are not turned by the plan
    assert {s["absolute"]["guidewire_rotation_deg"] for s in d["steps"]} == {0.0}
    # made from one copy of the plan, leaving the plan (and a dict given) as they were
    assert [s["absolute"] for s in p.steps] == [s["absolute"] for s in p.to_dict()["steps"]]
    assert any(s["absolute"]["guidewire_rotation_deg"] != 0.0 for s in p.steps)
    given = p.to_dict()
    A.execution_plan(given, "steered", [0, -1.0, 0], classic)
    assert given == p.to_dict()


def test_goal_checker_accepts_the_goal_ball_and_rejects_the_arch(classic):
    carm = load_carm().centred_on(classic.vertices)
    reg = Registration(np.eye(3), np.zeros(3))
    at_goal = A.goal_checker(classic, "RCCA", reg, carm)
    c, radius = A.goal_sphere(classic, "RCCA")
    assert 3.0 < radius < 15.0
    assert at_goal(None, reg.project(carm, c[None])[0])
    assert A.true_in_goal(classic, "RCCA", c)
    arch = classic.landmarks["BCA"][0]
    assert not at_goal(None, reg.project(carm, arch[None])[0])
    assert not A.true_in_goal(classic, "RCCA", arch)
    assert not at_goal(None, None)


def test_bench_loop_smoke_runs_one_closed_run_and_reports_stage_latency(tmp_path):
    from navigator.loop_bench import _agg, one_run

    import json

    from navigator.loop_bench import REPEATABLE_REPLAN_ITERATIONS

    row = one_run("classic", "rcca", 0, "closed", str(tmp_path), max_steps=6)
    assert row.get("stop") and "error" not in row
    cfg = json.loads((tmp_path / "classic-rcca-s0-closed" / "session.json").read_text())[
        "configuration"]      # replans bounded by iterations only: the runs repeat exactly
    assert cfg["replan_budget_s"] is None
    assert cfg["replan_iterations"] == REPEATABLE_REPLAN_ITERATIONS
    assert row["stage_ms"]["segment_ms"] > 0 and row["commands"] >= 1
    assert 0 <= row["latency_over_budget"] <= row["commands"]
    agg = _agg([row])
    assert agg["runs"] == 1 and agg["segment_ms_median"] is not None
    assert agg["commands_over_latency_budget"] == row["latency_over_budget"]
    # each node's nearest frame is at most as far as the frame the loop left it at
    assert 0 <= row["tracking_error_nearest_mm_max"] <= row["tracking_error_mm_max"]
    assert agg["tracking_error_nearest_mm_max"] == round(row["tracking_error_nearest_mm_max"], 3)
    # 6 commands in, the true tip is still in the aorta, short of the arch's branches (the
    # LSA leaves it 100 mm from the root): so the failure reads
    vessel, depth = row["ended_in"].split()[:2]
    assert vessel == "aorta" and 100.0 < float(depth) < 340.0  # mm from the aortic root
    assert agg["failures_ended_in"] == {"aorta": 1}
    assert _agg([dict(row, true_success=True)])["failures_ended_in"] == {}
    assert row["wrong_branch_depth_mm_max"] == 0.0 and row["wrong_branch_frames_over_10mm"] == 0


def test_the_bench_counts_how_deep_and_how_long_the_wire_went_into_wrong_branches():
    """The BCA is on the way to the RCCA, not to the LCCA; the LSA is on neither's way."""
    from navigator.anatomy.phantoms import phantom_centerlines, vessel_at
    from navigator.loop_bench import _agg, wrong_branch_depths_mm

    cl = phantom_centerlines("classic")
    bca, lsa = cl["BCA"][0][-1], cl["LSA"][0][-1]
    aorta = cl["aorta"][0][len(cl["aorta"][0]) // 2]
    tips = np.array([aorta, bca, lsa])
    to_rcca = wrong_branch_depths_mm("classic", "rcca", tips)
    to_lcca = wrong_branch_depths_mm("classic", "LCCA", tips)
    assert to_rcca[0] == to_rcca[1] == 0.0 and to_rcca[2] == vessel_at("classic", lsa)[1] > 20
    assert to_lcca[1] == vessel_at("classic", bca)[1] > 20 and to_lcca[2] == to_rcca[2]
    assert wrong_branch_depths_mm("mesh.stl", "LCCA", tips).size == 0
    rows = [{"wrong_branch_depth_mm_max": 25.0, "wrong_branch_frames_over_10mm": 3},
            {"wrong_branch_depth_mm_max": 5.0, "wrong_branch_frames_over_10mm": 0}]
    agg = _agg(rows)
    assert agg["wrong_branch_depth_mm_max"] == 25.0
    assert agg["wrong_branch_frames_over_10mm"] == 3
    assert agg["runs_over_20mm_into_a_wrong_branch"] == 1


def test_bench_loop_keeps_a_mesh_runs_recording_under_its_out_directory(tmp_path):
    from navigator.anatomy.io import save
    from navigator.anatomy.phantoms import build_phantom
    from navigator.loop_bench import one_run

    mesh = save(build_phantom("classic"), tmp_path / "meshes" / "arch.stl")[0]
    out = tmp_path / "out"
    row = one_run(str(mesh), "rcca", 0, "closed", str(out), max_steps=2)
    assert "error" not in row and row["commands"] >= 1
    assert (out / "arch-rcca-s0-closed" / "session.json").is_file()
    assert sorted(p.name for p in mesh.parent.iterdir()) == ["arch.mrk.json", "arch.stl"]


def test_the_closed_loop_starts_on_the_real_stEVE_mesh_from_its_centerlines(tmp_path):
    """The external mesh (inward normals, no flat caps, landmarks from its Slicer
    centerlines, put in LPS) plans, registers and moves the robot like a phantom (README:
    on an anatomy we did not make)."""
    import shutil
    from pathlib import Path

    from navigator.anatomy import load, save
    from navigator.anatomy.orient import lps_rotation, oriented
    from navigator.anatomy.slicer import landmarks_from_centerlines, write_markups
    from navigator.loop_bench import one_run

    data = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "stEVE_bench-dualdevicenav"
    raw = tmp_path / "raw" / "steve.obj"
    raw.parent.mkdir()
    shutil.copy(data / "vessel_architecture_collision.obj", raw)
    write_markups(landmarks_from_centerlines(data / "Centrelines_comb"), raw.with_suffix(".mrk.json"))
    anatomy = load(str(raw))
    mesh = tmp_path / "steve.obj"
    save(oriented(anatomy, lps_rotation(anatomy)), mesh)
    # its common origin (BCA and LCCA, one ostium) gives the loop its aim and probes, and
    # is no landmark to register by (inside the lumen): the twin picks the others
    from navigator.app import picked_landmarks, shared_ostium_of
    from navigator.imaging.carm import load_carm

    lps = load(str(mesh))
    assert "common_origin" in lps.landmarks and shared_ostium_of(lps, "rcca") is not None
    carm = load_carm().centred_on(np.vstack([lps.landmarks[b] for b in ("BCA", "LCCA", "RCCA")]))
    picked = picked_landmarks(lps, carm, 1.5, 0)
    assert "common_origin" not in picked and {"BCA", "LCCA", "RCCA"} <= set(picked)
    row = one_run(str(mesh), "lcca", 0, "closed", str(tmp_path / "out"), max_steps=8)
    assert "error" not in row, row.get("error")
    # moved and stopped for a reason of the loop's own (this machine: the 8 commands used)
    assert row["stop"] in ("steps_exhausted", "goal", "deviation", "tip_lost", "overfeed")
    assert row["commands"] >= 1
    assert row["ended_in"] is None and row["frames"] >= 1  # no phantom vessels to name
    assert (tmp_path / "out" / "steve-lcca-s0-closed" / "events.jsonl").is_file()


def test_bench_loop_command_runs_the_seeds_asked_for_in_both_modes():
    import json

    from typer.testing import CliRunner

    from navigator.cli import build_app

    res = CliRunner().invoke(build_app(), ["bench", "loop", "--seeds", "1", "--first-seed", "7",
                                   "--anatomies", "classic", "--targets", "lcca",
                                   "--jobs", "1", "--max-steps", "2", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert [(r["seed"], r["mode"]) for r in out["rows"]] == [(7, "closed"), (7, "open-paper")]
    assert all(r["commands"] <= 2 and r["stop"] for r in out["rows"])
    assert out["modes"]["closed"]["runs"] == 1 and out["machine"]["probe_s"] > 0
    cmp = out["comparisons"]["closed vs open-paper"]
    assert cmp["pairs"] == 1 and cmp["success_a"] == cmp["success_b"] == 0


def test_bench_loop_modes_compare_the_closed_loop_with_and_without_aligning(tmp_path):
    import json

    from typer.testing import CliRunner

    from navigator.cli import build_app

    args = ["bench", "loop", "--seeds", "1", "--anatomies", "classic", "--targets", "rcca",
            "--jobs", "1", "--max-steps", "2", "--json", "--out", str(tmp_path)]
    res = CliRunner().invoke(build_app(), args + ["--modes", "closed-no-align"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert [r["mode"] for r in out["rows"]] == ["closed-no-align"]
    session = json.loads((tmp_path / "classic-rcca-s0-closed-no-align" / "session.json")
                         .read_text())
    assert session["configuration"]["limits"]["align_mm"] is None  # inf: switched off
    led = CliRunner().invoke(build_app(), args + ["--modes", "closed-wire-led"])
    assert led.exit_code == 0, led.output
    session = json.loads((tmp_path / "classic-rcca-s0-closed-wire-led" / "session.json")
                         .read_text())
    assert session["configuration"]["limits"]["lead_after_replans"] == 1
    assert session["configuration"]["limits"]["align_mm"] == A.LoopLimits().align_mm
    bad = CliRunner().invoke(build_app(), args + ["--modes", "closed,sideways"])
    assert bad.exit_code != 0 and "sideways" in bad.output


def test_perception_marks_the_first_frame_after_each_motion_and_replay_reads_the_mark():
    from navigator.imaging.sources import Frame
    from navigator.perception import Perception
    from navigator.replay import recorded_motion

    class Blank:
        t = 0.0

        def read(self, timeout_s=1.0):
            self.t += 0.1
            return Frame(self.t, np.full((64, 64), 200, np.uint8), {"index": int(self.t * 10)})

    seen = []
    tube = straight_tube(60.0, 5.0, 400)
    p = Perception(Blank(), load_carm(), Registration(np.eye(3), np.zeros(3)), tube,
                   on_frame=lambda f, *a: seen.append(f.meta["after_motion"]))
    for after in (0.05, 0.05, 0.25, 0.25):
        p.observe(after)
    assert seen == [True, False, True, False]
    replayed = Perception(Blank(), load_carm(), Registration(np.eye(3), np.zeros(3)), tube,
                          motion_of=lambda f: f.meta["index"] == 2, on_frame=lambda f, *a:
                          seen.append(f.meta["after_motion"]))
    for _ in range(3):
        replayed.observe(-np.inf)
    assert seen[-3:] == [False, True, False]
    assert recorded_motion(Frame(0.0, None, {"event": {"after_motion": True}}))
    assert not recorded_motion(Frame(0.0, None, {"event": None}))


def test_a_replan_starts_at_the_tips_wall_point_when_its_axis_meets_the_wall_far_ahead():
    """From a tip on the wall of a tube (radius 5 mm), the start node is the first wall
    contact along the route's direction from 1 mm inside: 12.7 mm ahead at 45 deg to the
    axis, kept; at 5.7 deg it lies 90 mm ahead (beyond REPLAN_MAX_FLIGHT_MM), and along the
    axis the ray leaves through the cap: then the start is the tip's own wall point."""
    tube = straight_tube(200.0, 5.0, 4000)
    tip = np.array([5.0, 0.0, 60.0])
    steep, shallow, axial = ([-1.0, 0.0, 1.0], [-0.1, 0.0, 1.0], [0.0, 0.0, 1.0])
    kept = A.replan_start(tube, tip, np.asarray(steep) / np.sqrt(2))
    assert kept == pytest.approx(A.inside_point(tube, tip))
    assert np.hypot(*kept[:2]) == pytest.approx(4.0, abs=0.2)  # 1 mm inside the wall
    for d in (shallow, axial):
        wall = A.replan_start(tube, tip, np.asarray(d) / np.linalg.norm(d))
        assert np.hypot(*wall[:2]) == pytest.approx(5.0, abs=0.2)
        assert np.linalg.norm(wall - tip) < 0.5
    assert A.replan_start(tube, tip, np.asarray(shallow) / np.linalg.norm(shallow),
                          max_flight_mm=100.0) == pytest.approx(A.inside_point(tube, tip))


def test_each_replan_grows_its_own_route_and_a_run_repeats_its_replans(classic):
    """Two replans from the same tip plan with different seeds (`replanner`): the routes
    differ; a new run's replanner repeats the first one exactly."""
    from navigator.loop import node_points
    from navigator.twin.params import load_twin_params

    cfg = A.RunConfig(anatomy="classic", target="LCCA", seed=3, replan_budget_s=None)
    plan = A.make_plan(classic, "LCCA", 3, attempts=1, more_attempts=0)
    pts = node_points(plan)
    k = len(pts) // 3
    tip, direction = pts[k], pts[k + 1] - pts[k]
    bend = load_twin_params("perfect").zero_bend_direction
    replan = A.replanner(classic, cfg, bend)
    first, second = replan(tip, direction), replan(tip, direction)
    again = A.replanner(classic, cfg, bend)(tip, direction)
    assert first is not None and second is not None and again is not None
    a, b = node_points(first), node_points(second)
    assert a.shape != b.shape or not np.allclose(a, b)
    assert node_points(again) == pytest.approx(a)


def test_a_replan_must_keep_its_route_in_the_view(classic):
    carm = load_carm().centred_on(classic.vertices)
    reg = Registration(np.eye(3), np.zeros(3))
    centre = classic.vertices.mean(axis=0)
    assert A.route_in_view(carm, reg, [centre, centre + [0, 0, 10.0]])
    assert not A.route_in_view(carm, reg, [centre, centre + [0, 0, 1000.0]])
    refused = A.make_plan(classic, "LCCA", 0, attempts=2, more_attempts=0,
                          accept=lambda p: False)
    assert not refused.success and "acceptance" in refused.reason
    assert all(t.get("accepted") is False for t in refused.stats["feasibility"] if "accepted" in t)


def test_idle_gc_turns_automatic_collection_off_during_the_loop_and_restores_it():
    import gc

    assert gc.isenabled()
    with A.IdleGC(full_every=2) as c:
        assert not gc.isenabled()
        before = gc.get_count()[0]
        junk = [[i] for i in range(1000)]
        assert gc.get_count()[0] > before
        c.step()
        assert gc.get_count()[0] < 50
        del junk
    assert gc.isenabled()


def test_frames_wait_for_the_next_command_but_never_more_than_max_pending():
    """Recording work is deferred off the command path, yet a crash can lose at most
    MAX_PENDING frames: the queue drains itself when it is full."""
    from types import SimpleNamespace

    written = []

    class Writer:
        def write_frame(self, index, t, image):
            written.append(index)
            return f"frames/{index:06d}.png"

        def append_event(self, ev):
            pass

    sinks = A._Sinks(Writer(), None, None, None, [], lambda: 0.0)
    track = SimpleNamespace(status="tracking", position=np.zeros(2), covariance=np.eye(2))
    for i in range(A.MAX_PENDING - 1):
        frame = SimpleNamespace(timestamp=i * 0.1, image=np.zeros((4, 4), np.uint8),
                                meta={"index": i})
        sinks.frame(frame, {"found": False}, track, None, {"segment_ms": 1.0})
    assert written == []                      # nothing written before the command goes out
    sinks.frame(SimpleNamespace(timestamp=1.0, image=np.zeros((4, 4), np.uint8),
                                meta={"index": 99}), {"found": False}, track, None, {})
    assert written == list(range(A.MAX_PENDING - 1)) + [99]
    sinks.drain()
    assert len(written) == A.MAX_PENDING


def test_run_follows_a_recorded_feed_with_robot_none_and_stops_at_its_end(tmp_path):
    """--source images:DIR --robot none: the loop observes the files in order (file frame
    times are not the loop's clock), logs what it would command, and holds at the end."""
    import json
    from pathlib import Path

    from navigator.recording import Recording

    sample = Path(__file__).resolve().parents[1] / "recordings" / "classic-rcca"
    px = tmp_path / "px.json"
    px.write_text(json.dumps(Recording.open(sample).session["landmark_pixels"]))
    res = A.run_navigation(A.RunConfig(anatomy="classic", target="rcca",
                                       source=f"images:{sample / 'frames'}", robot="none",
                                       landmarks=px, record=tmp_path / "rec"))
    s = res.summary()
    n = len(list((sample / "frames").glob("*.png")))
    assert s["stop"] == "no_frame" and "end" in s["reason"]
    assert s["frames"] == n and s["commands"] >= 1
    # from the frame's reading, not its file time: never longer than the run itself
    assert 0 < s["latency_ms_max"] <= 1e3 * s["duration_s"]
    cmds = [e for e in Recording.open(tmp_path / "rec").events() if e.get("type") == "command"]
    assert len(cmds) == s["commands"]


def test_stall_probe_counts_the_stops_of_a_busy_loop(monkeypatch):
    from navigator import loop_bench

    ticks = iter([0.0, 0.0, 0.001, 0.031, 0.032, 0.0325, 0.0505])
    monkeypatch.setattr(loop_bench.time, "perf_counter", lambda: next(ticks))
    probe = loop_bench.stall_probe(seconds=0.05)
    assert probe["stops_over_10_ms"] == 2          # 30 ms and 18 ms; the 1 ms steps are not
    assert probe["longest_stop_ms"] == 30.0


def _line_frame(width_px: int, seed: int) -> np.ndarray:
    import cv2

    a = np.full((1024, 1024), 180, np.uint8)
    cv2.line(a, (300, 900), (600, 500), 70, width_px, cv2.LINE_AA)
    noise = np.random.default_rng(seed).normal(0, 2, a.shape)
    return np.clip(cv2.GaussianBlur(a, (0, 0), 1.0) + noise, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("std_mm, gate_mm", [(4.0, 12.0), (None, 12.0), (4.0, 0.05)])
def test_a_tool_seen_without_its_wire_stands_for_the_tip_at_its_end_nearest_the_track(
        std_mm, gate_mm):
    """A thin wire ending at (600, 500) starts the track; then only a catheter-wide tool is
    seen (the wire curled or foreshortened at its end): its end nearest the track's
    prediction is the tip, marked as such; not with tool_end_std_mm None, nor when that end
    lies beyond tool_end_gate_mm of the prediction."""
    from navigator.imaging.sources import Frame
    from navigator.perception import Perception, PerceptionSettings

    frames = iter([Frame(0.1, _line_frame(2, 0), {"index": 0}),
                   Frame(0.2, _line_frame(10, 1), {"index": 1})])

    class Feed:
        def read(self, timeout_s=1.0):
            return next(frames)

    tube = straight_tube(60.0, 5.0, 400)
    p = Perception(Feed(), load_carm(), Registration(np.eye(3), np.zeros(3)), tube,
                   settings=PerceptionSettings(tool_end_std_mm=std_mm, tool_end_gate_mm=gate_mm))
    first = p.observe(0.0)
    assert first.found and first.meta["tip_from"] == "wire"
    second = p.observe(0.15)
    assert "only catheter visible" in second.meta["reason"]
    if std_mm is None or gate_mm < 1.0:
        assert not second.found and second.meta["tip_from"] is None
    else:
        assert second.found and second.meta["tip_from"] == "catheter_end"
        assert np.linalg.norm(second.tip_px - [600, 500]) < 8.0


def _folded_frame(fold: bool) -> np.ndarray:
    """A catheter-wide line ending at (500, 600) and a thin wire beyond it: folded, 7 mm up,
    a half circle and back down to touch the catheter's end; else 35 mm straight up."""
    import cv2

    a = np.full((1024, 1024), 180, np.uint8)
    cv2.line(a, (300, 900), (500, 600), 70, 10, cv2.LINE_AA)
    th = np.linspace(np.pi, 0.0, 30)
    arc = np.stack([515 + 15 * np.cos(th), 530 - 15 * np.sin(th)], axis=1)
    pts = (np.vstack([[[500, 600], [500, 530]], arc, [[530, 570], [502, 592]]]) if fold
           else np.array([[500, 600], [500, 430]]))
    cv2.polylines(a, [np.round(pts).astype(np.int32)], False, 70, 3, cv2.LINE_AA)
    noise = np.random.default_rng(0).normal(0, 2, a.shape)
    return np.clip(cv2.GaussianBlur(a, (0, 0), 1.0) + noise, 0, 255).astype(np.uint8)


def test_perception_reports_a_folded_wire_as_folded_not_as_a_tip_at_the_fold():
    from navigator.imaging.sources import Frame
    from navigator.perception import Perception

    frames = iter([Frame(0.1, _folded_frame(False), {"index": 0}),
                   Frame(0.2, _folded_frame(True), {"index": 1})])

    class Feed:
        def read(self, timeout_s=1.0):
            return next(frames)

    tube = straight_tube(60.0, 5.0, 400)
    p = Perception(Feed(), load_carm(), Registration(np.eye(3), np.zeros(3)), tube)
    straight = p.observe(0.0)
    assert straight.found and not straight.meta["folded"]
    folded = p.observe(0.15)  # after a motion: the tracker's gate would pass the fold's apex
    assert not folded.found and folded.meta["folded"]
    assert "folded" in folded.meta["reason"]


def test_when_none_of_the_first_seeds_stays_in_the_lumen_more_are_tried(monkeypatch):
    """None of the first 4 seeds stays in the lumen (as bovine RCCA seed 32's did on the
    machine of 2026-12-12): more are tried until one does, and it is kept. Replans
    (more_attempts=0) stop at their seeds."""
    bovine = load("bovine")
    _leaving_first(monkeypatch, A.PLAN_ATTEMPTS, by_mm=1.06)
    p = A.make_plan(bovine, "RCCA", 32)
    tried = p.stats["feasibility"]
    assert p.success and len(tried) > A.PLAN_ATTEMPTS
    assert all(t["excursion_mm"] > A.MAX_EXCURSION_MM for t in tried[:-1] if "excursion_mm" in t)
    assert tried[-1]["excursion_mm"] <= A.MAX_EXCURSION_MM and p.seed == tried[-1]["seed"]
    _leaving_first(monkeypatch, A.PLAN_ATTEMPTS, by_mm=1.06)
    q = A.make_plan(bovine, "RCCA", 32, more_attempts=0)
    assert not q.success and len(q.stats["feasibility"]) == A.PLAN_ATTEMPTS


def test_the_first_plan_is_one_the_view_frames_a_margin_inside_the_detector(classic):
    carm = load_carm().with_view(45.0, 0.0)
    mmpp = carm.mm_per_px_at_isocentre
    centre = classic.vertices.mean(axis=0)
    tall = [centre, centre + [0.0, 0.0, (1024 - 100) * mmpp]]   # framed 50 px from the edge
    short = [centre, centre + [0.0, 0.0, 100.0]]
    assert not A.frames_with_margin(carm, tall) and A.frames_with_margin(carm, short)
    # classic RCCA seed 42: its shortest lumen-safe plan runs down the ascending aorta and
    # back (306 mm), framed 38 px from the edge; the first plan is the shortest that frames
    p = A.first_plan(classic, "RCCA", 42, carm)
    assert p.success and A.frames_with_margin(carm, A.route_view_points(classic, p, "RCCA"))
    tried = p.stats["feasibility"]
    assert any(t.get("accepted") is False for t in tried)
    kept = [t["length_mm"] for t in tried
            if t.get("accepted") and t["excursion_mm"] <= A.MAX_EXCURSION_MM]
    assert p.path_length_mm == pytest.approx(min(kept), abs=0.05)
    # a margin no route meets: the best plan regardless, not none
    anyway = A.first_plan(classic, "RCCA", 42, carm, margin_px=600.0)
    assert anyway.success and anyway.path_length_mm == pytest.approx(
        A.make_plan(classic, "RCCA", 42).path_length_mm)


def test_the_perception_warm_up_loads_every_kernel_a_frame_can_call():
    """In a fresh process (other tests compile the kernels too): after the warm-up every
    compiled function of the segmenter called from Python has its signature loaded."""
    import subprocess
    import sys

    code = ("import numba\n"
            "from navigator.app import warm_up_perception\n"
            "from navigator.imaging import segment as S\n"
            "from navigator.imaging.carm import load_carm\n"
            "warm_up_perception(load_carm())\n"
            "cold = [n for n in dir(S) if isinstance(getattr(S, n), numba.core.registry"
            ".CPUDispatcher) and not getattr(S, n).signatures and n != '_bilinear']\n"
            "print(cold)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
