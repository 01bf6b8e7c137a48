"""A biplane's second plane: triangulation, the two-plane registration, and the loop's use
of it (a goal confirmed or refuted; a goal found when the steps run out; the wire moved
by the triangulated tip's lag), on the twin and live (two frame sources)."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from navigator import loop as L
from navigator.errors import InputError
from navigator.imaging.carm import load_carm
from navigator.registration import (Registration, register_biplane, register_landmarks,
                                    triangulate)

from test_loop_state_machine import Clock, FakeRobot, TipFollowsInsertion, make_loop


@pytest.fixture(scope="module")
def planes():
    a = load_carm().with_view(45.0, 0.0)
    return a, a.with_view(-45.0, 0.0)


def pose(turn_deg=(0.0, 0.0, 8.0), shift=(3.0, -2.0, 5.0)) -> Registration:
    R = Rotation.from_euler("xyz", turn_deg, degrees=True).as_matrix()
    return Registration(R, np.asarray(shift, float))


def test_two_planes_triangulate_a_point_and_tell_rays_of_two_points_apart(planes):
    a, b = planes
    reg = pose()
    p = np.array([12.0, -20.0, 40.0])
    got, gap = triangulate(reg.project(a, p[None])[0], a, reg.project(b, p[None])[0], b, reg)
    assert got == pytest.approx(p, abs=1e-6) and gap < 1e-6
    q = p + [0.0, 0.0, 6.0]  # the planes turn about z: z moves both images' rows
    _, gap = triangulate(reg.project(a, p[None])[0], a, reg.project(b, q[None])[0], b, reg)
    assert gap > 4.0
    nan, gap = triangulate([500, 500], a, [500, 500], a, reg)  # one ray twice: no point
    assert np.isnan(nan).all() and gap == np.inf


def test_the_biplane_registration_recovers_the_depth_that_one_plane_leaves_open(planes):
    """Exact pixels give a shifted pose back exactly, and a turned one too without the
    prior on the turn; three landmarks picked 1.5 mm off: the one-plane fit leaves the
    depth along plane A's beam to their spread, the two-plane fit pins it."""
    a, b = planes
    rng = np.random.default_rng(3)
    pts = a.isocentre_mm + rng.uniform(-60, 60, size=(5, 3))
    shifted = pose(turn_deg=(0.0, 0.0, 0.0))
    got = register_biplane(a, b, pts[:3], shifted.project(a, pts[:3]),
                           shifted.project(b, pts[:3]))
    assert got.R == pytest.approx(np.eye(3), abs=1e-7)
    assert got.t == pytest.approx(shifted.t, abs=1e-5) and got.method == "biplane"
    assert got.residuals_px.shape == (6,) and got.residuals_px.max() < 1e-6
    turned = pose(turn_deg=(4.0, -3.0, 7.0))
    free = register_biplane(a, b, pts, turned.project(a, pts), turned.project(b, pts),
                            rotation_sd_deg=np.inf)
    assert free.R == pytest.approx(turned.R, abs=1e-7)
    picked = pts[:3] + 1.5 * rng.normal(size=(3, 3)) / np.sqrt(3)
    one = register_landmarks(a, pts[:3], a.project(picked))
    two = register_biplane(a, b, pts[:3], a.project(picked), b.project(picked))
    far = pts[3:]  # where no landmark is, as the carotid goals are
    err_one = np.linalg.norm(one.to_world(far) - far, axis=1).max()
    err_two = np.linalg.norm(two.to_world(far) - far, axis=1).max()
    assert err_two < 0.5 * err_one
    with pytest.raises(InputError, match="a pixel in each plane"):
        register_biplane(a, b, pts[:3], a.project(pts[:3]), b.project(pts[:2]))


class SecondPlane:
    """A scripted second plane: each look returns the next verdict."""

    def __init__(self, *verdicts):
        self.verdicts, self.looks = list(verdicts), []

    def __call__(self, obs):
        self.looks.append(obs.frame_index)
        verdict = self.verdicts.pop(0) if len(self.verdicts) > 1 else self.verdicts[0]
        return {"verdict": verdict, "goal_distance_mm": 1.0 if verdict == "goal" else 9.0}


def run_with(second_view, at_goal=None, **limits):
    clock, robot = Clock(), FakeRobot()
    loop = make_loop(robot, TipFollowsInsertion(robot, clock), clock, **limits)
    if at_goal is not None:
        loop.at_goal = at_goal
    loop.second_view = second_view
    events = []
    loop.sink = events.append
    return loop.run(), robot, events


def test_a_goal_the_second_plane_refutes_is_not_claimed_and_the_robot_is_held():
    """The main plane sees the tip at the goal (a target along its beam); the second plane
    puts it 9 mm away: no goal is claimed there, and with the steps done the loop holds.
    Without the second plane the same run claims the goal."""
    out, robot, events = run_with(SecondPlane("not_goal"))
    assert out.stop == L.STEPS_EXHAUSTED and robot.held
    refuted = [e for e in events if e["type"] == "decision" and e["goal_refuted"]]
    assert len(refuted) == 1 and refuted[0]["decision"]["kind"] != "goal"
    assert [e["why"] for e in events if e["type"] == "second_view"] == ["confirm", "end"]
    out, robot, _ = run_with(None)
    assert out.stop == L.GOAL and not robot.held


def test_a_goal_the_second_plane_confirms_or_cannot_judge_is_claimed():
    for verdict in ("goal", "unsure"):
        out, robot, events = run_with(SecondPlane(verdict))
        assert out.stop == L.GOAL and not robot.held and f"second plane: {verdict}" in out.reason
        assert [e["why"] for e in events if e["type"] == "second_view"] == ["confirm"]


def test_when_the_steps_run_out_the_second_plane_finds_a_goal_the_main_one_missed():
    """The main plane never sees the tip in the goal (its disk less the margin): with the
    steps done the second plane is asked, once, and its "goal" ends the run at the goal;
    "unsure" or no second plane (or none of its looks left) hold as before."""
    never = lambda tip_mm, tip_px: False  # noqa: E731
    plane = SecondPlane("goal")
    out, robot, events = run_with(plane, at_goal=never)
    assert out.stop == L.GOAL and "second plane" in out.reason and not robot.held
    assert len(plane.looks) == 1
    assert [e["why"] for e in events if e["type"] == "second_view"] == ["end"]
    for view, limits in ((SecondPlane("unsure"), {}), (None, {}),
                         (SecondPlane("goal"), {"max_second_looks": 0})):
        out, robot, _ = run_with(view, at_goal=never, **limits)
        assert out.stop == L.STEPS_EXHAUSTED and robot.held


def test_a_refuted_goal_is_not_asked_about_again_until_the_tip_has_moved():
    """After a refutation the main plane's goal at the same place is not claimed and the
    second plane not asked again while the tip's image stays within refuted_mm."""
    clock, robot = Clock(), FakeRobot()
    loop = make_loop(robot, TipFollowsInsertion(robot, clock), clock, refuted_mm=2.0)
    loop.state.refuted_px = np.array([10.0, 20.0])
    near = L.Observation(0.0, True, np.array([10.0, 23.0]), None)  # 1.5 mm at 0.5 mm/px
    far = L.Observation(0.0, True, np.array([10.0, 25.0]), None)   # 2.5 mm
    assert loop._refuted_here(near) and not loop._refuted_here(far)


def test_the_goal_lag_correction_is_the_triangulated_tips_lag_along_the_routes_end():
    """The lag is measured along the route's last 10 mm towards the goal's centre: short,
    the wire goes on by correction_gain of it; past, it comes back; within goal_lag_min_mm,
    further off the goal's line than its radius (6 mm), inside the goal by its margin
    ("goal") or with no tip triangulated, nothing moves."""
    route = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 20.0], [0.0, 10.0, 30.0], [0.0, 13.0, 34.0]])
    u = L.route_end_direction(route)
    assert u == pytest.approx(np.array([0.0, 13.0, 14.0]) / np.hypot(13.0, 14.0))
    assert L.route_end_direction(route[:2]) == pytest.approx([0.0, 0.0, 1.0])
    assert L.route_end_direction(route[[0, 0]]) is None
    lim, goal = L.LoopLimits(), route[-1]

    def correction(tip, verdict="unsure", **limits):
        seen = {"verdict": verdict, "tip_mm": list(tip), "goal_mm": list(goal),
                "goal_radius_mm": 6.0}
        return L.goal_lag_correction_mm(seen, route, L.LoopLimits(**limits))

    side = np.cross(u, [1.0, 0.0, 0.0])
    push, lag = correction(goal - 5.0 * u + 3.0 * side)
    assert lag == pytest.approx(5.0) and push == pytest.approx(lim.correction_gain * 5.0)
    push, lag = correction(goal + 4.0 * u)
    assert lag == pytest.approx(-4.0) and push == pytest.approx(-lim.correction_gain * 4.0)
    assert correction(goal - 40.0 * u)[0] == lim.max_correction_mm
    assert correction(goal - 0.8 * u + 5.0 * side) == (0.0, pytest.approx(0.8))
    assert correction(goal - 5.0 * u + 6.5 * side) == (0.0, pytest.approx(5.0))
    assert correction(goal - 5.0 * u, verdict="goal")[0] == 0.0
    no_tip = {"verdict": "unsure", "goal_mm": list(goal)}
    assert L.goal_lag_correction_mm(no_tip, route, lim)[0] == 0.0
    assert correction(goal - 5.0 * u, goal_lag_min_mm=np.inf)[0] == 0.0


class Reports:
    """A scripted second plane that triangulates the tip: each look the next report."""

    def __init__(self, *reports):
        self.reports, self.looks = list(reports), []

    def __call__(self, obs):
        self.looks.append(obs.frame_index)
        return self.reports.pop(0) if len(self.reports) > 1 else self.reports[0]


def report(verdict, tip_z, goal_z=16.0):
    """The straight test plan's route runs along +z to its goal at z = 16 mm."""
    return {"verdict": verdict, "tip_mm": [0.0, 0.0, tip_z], "goal_mm": [0.0, 0.0, goal_z],
            "goal_distance_mm": abs(goal_z - tip_z), "goal_radius_mm": 3.0}


def test_a_goal_the_second_plane_puts_short_is_pushed_on_and_claimed_when_confirmed():
    """The main plane claims the goal at the route's end (insertion 16 mm; its goal region
    runs on along the beam); the second plane triangulates the tip 5 mm short of the goal's
    centre: the wire goes on by 0.6 x 5 mm, and the goal is claimed when the second plane
    confirms it. Every move is new."""
    along_beam = lambda tip_mm, tip_px: tip_mm[2] >= 15.5  # noqa: E731
    out, robot, events = run_with(Reports(report("unsure", 11.0), report("goal", 14.5)),
                                  at_goal=along_beam)
    assert out.stop == L.GOAL and not robot.held and "second plane: goal" in out.reason
    inserted = [m[1].guidewire_insertion_mm for m in robot.moves]
    assert inserted[-2:] == [16.0, pytest.approx(16.0 + 0.6 * 5.0)]
    assert len({m[0] for m in robot.moves}) == len(robot.moves)
    moved = [e for e in events if e["type"] == "decision" and "second plane" in
             e["decision"]["reason"] and e["decision"]["kind"] == "correct"]
    assert len(moved) == 1 and "push the wire on 3.00 mm" in moved[0]["decision"]["reason"]
    assert [e["why"] for e in events if e["type"] == "second_view"] == ["confirm", "confirm"]


def test_when_the_steps_run_out_the_second_plane_brings_back_a_tip_past_the_goal():
    """The main plane never sees the goal; when the steps run out the second plane puts the
    tip 6 mm past the goal's centre: the last step is sent again 0.6 x 6 mm shorter (a
    decision marked end_look; the main plane's own corrections follow), then a look finds
    the goal. With the commands used up, or
    the tip beside the goal rather than past it, nothing more moves: the robot is held."""
    never = lambda tip_mm, tip_px: False  # noqa: E731
    out, robot, events = run_with(Reports(report("not_goal", 22.0), report("goal", 17.0)),
                                  at_goal=never)
    assert out.stop == L.GOAL and not robot.held
    inserted = [m[1].guidewire_insertion_mm for m in robot.moves]
    assert inserted[3:5] == [16.0, pytest.approx(16.0 - 0.6 * 6.0)]
    end = [e for e in events if e.get("end_look")]
    assert len(end) == 1 and end[0]["decision"]["shortfall_mm"] == pytest.approx(-3.6)
    assert end[0]["frame_index"] == [e for e in events if e["type"] == "second_view"][0][
        "frame_index"]
    out, robot, _ = run_with(Reports(report("not_goal", 22.0)), at_goal=never, max_steps=4)
    assert out.stop == L.STEPS_EXHAUSTED and robot.held and len(robot.moves) == 4
    beside = {**report("not_goal", 16.0), "tip_mm": [9.0, 0.0, 16.0]}
    out, robot, _ = run_with(Reports(beside), at_goal=never)
    assert out.stop == L.STEPS_EXHAUSTED and robot.held and len(robot.moves) == 4


def test_goal_lag_corrections_end_when_the_second_planes_looks_are_spent():
    """A tip the pushes do not move (held by the wall): each look asks for more, until
    max_second_looks; then the main plane's claim stands, as with no second plane."""
    plane = Reports(report("unsure", 11.0))
    clock, robot = Clock(), FakeRobot()
    stuck = TipFollowsInsertion(robot, clock)
    stuck.observe = lambda after, inner=stuck.observe: replace(  # the tip stays at z <= 16
        inner(after), tip_px=np.array([0.0, min(robot.insertion, 16.0) / 0.5]),
        tip_mm=np.array([0.0, 0.0, min(robot.insertion, 16.0)]))
    loop = make_loop(robot, stuck, clock, max_second_looks=3)
    loop.second_view = plane
    out = loop.run()
    assert out.stop == L.GOAL and len(plane.looks) == 3
    assert robot.moves[-1][1].guidewire_insertion_mm == pytest.approx(16.0 + 3 * 3.0)


class FakeView:
    """SecondView's interface with a scripted look; plane B a real calibration."""

    def __init__(self, carm_b, registration, look):
        self.carm_b, self.registration, self.look = carm_b, registration, look


def test_the_checker_judges_the_triangulated_tip_against_the_goal_ball(planes):
    """Inside the ball by the margin: goal; beyond it by refuted_mm: not_goal; between, or
    no tip in plane B: unsure. Planes whose rays disagree still refute a goal when plane
    B's tip lies outside the goal's disk there by refuted_mm."""
    from navigator.anatomy import load
    from navigator.app import GOAL_MARGIN_MM, GOAL_REFUTED_MM, goal_sphere, second_view_checker

    classic = load("classic")
    a, b = planes
    c, r = goal_sphere(classic, "RCCA")
    reg = Registration.identity()
    obs = L.Observation(0.0, True, np.array([500.0, 500.0]), c)
    side = np.cross(b.basis[2], [0.0, 0.0, 1.0])  # across plane B's image

    def verdict(**seen):
        def look(px, mm, at, tip_direction=None):
            return {"found": True, "reason": "", "gap_mm": 0.1, **seen}
        return second_view_checker(classic, "RCCA", FakeView(b, reg, look))(obs)

    for d, want in ((r - GOAL_MARGIN_MM - 0.2, "goal"), (r, "unsure"),
                    (r + GOAL_REFUTED_MM + 0.2, "not_goal")):
        p = c + d * side
        got = verdict(tip_mm=p, tip_px_b=b.project(p[None])[0])
        assert got["verdict"] == want and got["goal_distance_mm"] == pytest.approx(d)
    far = c + (r + GOAL_REFUTED_MM + 3.0) * side
    apart = verdict(found=False, gap_mm=5.0, tip_px_b=b.project(far[None])[0])
    assert apart["verdict"] == "not_goal" and "goal_distance_mm" not in apart
    near = verdict(found=False, gap_mm=5.0, tip_px_b=b.project(c[None])[0])
    assert near["verdict"] == "unsure"
    assert verdict(found=False, tip_px_b=None)["verdict"] == "unsure"


def test_the_twins_second_plane_leaves_its_clock_and_main_frames_untouched():
    """Frames of plane B come between the main plane's: the twin's clock and the main
    frames (noise included) are those of a twin without plane B; plane B sees the tip
    where its own projection of the true tip is."""
    from navigator.anatomy import load
    from navigator.twin.rig import DigitalTwin

    anatomy = load("classic")
    start = np.asarray(anatomy.landmarks["descending_aorta"][0], float)
    carm = load_carm().with_view(45.0, 0.0).centred_on(anatomy.vertices)
    plane_b = carm.with_view(-45.0, 0.0)
    frames = []
    for with_b in (False, True):
        twin = DigitalTwin(anatomy, carm, start, np.array([0.0, 0.0, 1.0]), 20.0)
        try:
            src, b = twin.source(), twin.plane(plane_b)
            seen = [src.read()]
            if with_b:
                fb = b.read()
                tip = fb.meta["truth"]["guidewire_tip"]
                assert fb.meta["truth"]["tip_px"] == pytest.approx(
                    plane_b.project(np.asarray(tip)[None])[0], abs=1.0)
                assert fb.timestamp == seen[0].timestamp and fb.meta["index"] == 0
            seen.append(src.read())
            frames.append([(f.timestamp, f.image) for f in seen])
        finally:
            twin.close()
    for (t0, i0), (t1, i1) in zip(*frames):
        assert t0 == t1 and np.array_equal(i0, i1)


def test_bench_registration_smoke_prints_both_registrations_errors():
    from typer.testing import CliRunner

    from navigator.cli import build_app

    res = CliRunner().invoke(build_app(), ["bench", "registration", "--seeds", "2",
                                           "--anatomies", "classic", "--json"])
    assert res.exit_code == 0, res.output
    import json

    r = json.loads(res.output)["classic"]
    assert set(r) == {"one_plane", "biplane"}
    assert r["biplane"]["median"] < r["one_plane"]["median"]


def test_with_biplane_tracking_perception_gives_the_triangulated_tip(planes):
    """Perception with a second plane (`plane_b`, the bench mode closed-biplane) reports
    the tip triangulated from both planes' frames of the same tools, at the true tip;
    without it, the tip back-projected onto the wall."""
    from navigator.anatomy import load
    from navigator.imaging.render import FluoroRenderer
    from navigator.imaging.sources import Frame
    from navigator.perception import Perception, SecondView

    anatomy = load("classic")
    base = np.asarray(anatomy.landmarks["descending_aorta"][0], float)
    wire = base + np.linspace(0.0, 60.0, 61)[:, None] * np.array([0.0, 0.0, 1.0])
    tip = wire[-1]
    a = planes[0].centred_on(wire)
    b = a.with_view(-45.0, 0.0)

    class Rendered:
        live, spec = False, "test"

        def __init__(self, carm):
            self.renderer, self.i = FluoroRenderer(anatomy, carm), 0

        def read(self, timeout_s=1.0):
            img, _truth = self.renderer.render(wire, wire[:30], 0.45, 1.0, seed=self.i)
            self.i += 1
            return Frame(timestamp=float(self.i), image=img, meta={"index": self.i})

    reg = Registration.identity()
    one = Perception(Rendered(a), a, reg, anatomy).observe(after=0.0)
    two = Perception(Rendered(a), a, reg, anatomy)
    two.plane_b = SecondView(Rendered(b), a, b, reg)
    seen = two.observe(after=0.0)
    assert one.found and seen.found
    assert np.linalg.norm(seen.tip_mm - tip) < 0.5
    # this wire runs up the aorta's middle; one plane's ray meets the tip's vessel at a wall
    assert np.linalg.norm(one.tip_mm - tip) > 5.0


def test_a_live_biplane_on_files_confirms_the_goal_with_its_second_plane(tmp_path):
    """--source images:A --source-b images:B (robot none), both planes' calibrations and
    landmark pixels: the tools drawn with the wire's tip at the RCCA goal in both planes.
    The main plane claims the goal, plane B's frame of the same time confirms it, the tip
    triangulated at the drawn one; the recording keeps plane B (its session entry and the
    frame it judged), and replay takes the look again on that frame. A second plane without
    its calibration, with a wrong one (view angle 30 deg off), or with fewer than 2
    landmarks picked in both planes, is refused before anything moves."""
    import json

    import cv2

    import navigator.app as app
    from navigator.anatomy import load
    from navigator.errors import InputError
    from navigator.imaging.render import FluoroRenderer
    from navigator.recording import Recording, read_image
    from navigator.registration import landmark_point
    from navigator.replay import replay

    anatomy = load("classic")
    carm0 = load_carm()
    plan0 = app.first_plan(anatomy, "rcca", 0, carm0)
    carm = carm0.centred_on(app.route_view_points(anatomy, plan0, "rcca"))
    carm_b = carm.with_view(-60.0, 0.0)
    c, _r = app.goal_sphere(anatomy, "RCCA")
    centres, _radii = app.lumen_centres(anatomy, np.array([n.point for n in plan0.nodes]))
    wire = np.vstack([centres, c])
    toml = tmp_path / "plane_b.toml"
    toml.write_text("[carm]\n" + "\n".join(
        f"{k} = {json.dumps(list(v) if isinstance(v, tuple) else v)}"
        for k, v in carm0.with_view(-60.0, 0.0).to_dict().items()) + "\n")
    labels = sorted(anatomy.landmarks)
    pts = np.array([landmark_point(anatomy, lab) for lab in labels])
    for name, rig in (("a", carm), ("b", carm_b)):
        (tmp_path / name).mkdir()
        for i in range(3):
            img, _truth = FluoroRenderer(anatomy, rig).render(wire, wire[: len(wire) // 2],
                                                              0.45, 1.0, seed=i)
            cv2.imwrite(str(tmp_path / name / f"{i:03d}.png"), img)
        px = dict(zip(labels, rig.project(pts).tolist()))
        (tmp_path / f"{name}.json").write_text(json.dumps(px))
    cfg = app.RunConfig(anatomy="classic", target="rcca", source=f"images:{tmp_path / 'a'}",
                        robot="none", landmarks=tmp_path / "a.json",
                        source_b=f"images:{tmp_path / 'b'}", calibration_b=toml,
                        landmarks_b=tmp_path / "b.json", record=tmp_path / "rec")
    res = app.run_navigation(cfg)
    assert res.outcome.stop == L.GOAL and "second plane: goal" in res.outcome.reason
    r = Recording.open(tmp_path / "rec")
    look = [e for e in r.events() if e.get("type") == "second_view"][0]
    assert look["why"] == "confirm" and look["plane_b_frame"] == 0
    assert np.linalg.norm(np.subtract(look["tip_mm"], c)) < 2.0
    b = r.session["plane_b"]
    assert b["carm"]["primary_deg"] == -60.0 and b["carm"]["isocentre_mm"] == pytest.approx(
        list(carm.isocentre_mm))
    assert b["registration"]["method"] == "biplane" and b["source"].startswith("images:")
    kept = r.plane_b_frames()[0].path  # the frame plane B judged, losslessly
    assert np.array_equal(read_image(kept), read_image(tmp_path / "b" / "000.png"))
    rep = replay(tmp_path / "rec")
    assert rep["differences"] == [] and rep["second_plane"]["agree"] == 1
    with pytest.raises(InputError, match="--calibration-b"):
        app.run_navigation(replace(cfg, calibration_b=None))
    with pytest.raises(InputError, match="needs the closed loop"):
        replace(cfg, closed_loop=False).check()
    toml.write_text(toml.read_text().replace("primary_deg = -60.0", "primary_deg = -30.0"))
    with pytest.raises(InputError, match="landmark pixels disagree.*plane B's calibration"):
        app.run_navigation(replace(cfg, record=None))
    (tmp_path / "one.json").write_text(json.dumps({labels[0]: [500.0, 500.0]}))
    with pytest.raises(InputError, match="2\\+ landmarks picked in both planes"):
        app.run_navigation(replace(cfg, landmarks_b=tmp_path / "one.json", record=None))


def test_the_shipped_plane_b_calibration_is_plane_a_turned_lateral():
    from pathlib import Path

    b = load_carm(Path(__file__).resolve().parents[1] / "calibration" / "carm_b.toml")
    assert b == load_carm().with_view(90.0, 0.0)
