"""CLI of the imaging stage: segment, calibrate intrinsics, register, bench perception."""

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from navigator.cli import build_app
from navigator.imaging import scenes
from navigator.imaging.carm import load_carm

runner = CliRunner()


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Two rendered frames (16-bit PNG with a wire, 8-bit PNG without) and their truth."""
    from navigator.anatomy.phantoms import build_phantom
    from navigator.imaging.render import FluoroRenderer

    d = tmp_path_factory.mktemp("frames")
    an = build_phantom("classic", 1000)
    carm = load_carm().centred_on(scenes.view_points(an))
    rend = FluoroRenderer(an, carm)
    pose = scenes.tool_pose(scenes.phantom_wire_path("classic", "LCCA"), 300, gap_mm=25.0)
    img, truth = rend.render(pose.guidewire, pose.catheter, 0.1778, 0.8333, noise="low", seed=1, bits=16)
    cv2.imwrite(str(d / "wire.png"), img)
    empty, _ = rend.render(None, None, 0.1778, 0.8333, noise="low", seed=2)
    cv2.imwrite(str(d / "empty.png"), empty)
    return d, truth, carm


def test_segment_prints_found_tip_and_not_found_as_json(frames):
    d, truth, carm = frames
    res = runner.invoke(build_app(), ["segment", str(d / "wire.png"), str(d / "empty.png"), "--json",
                                      "--mm-per-px", str(carm.mm_per_px_at_isocentre), "--overlay", str(d / "ov")])
    assert res.exit_code == 0, res.output
    rows = [json.loads(line) for line in res.output.strip().splitlines()]
    assert rows[0]["found"] and np.linalg.norm(np.array(rows[0]["tip_px"]) - truth.tip_px) < 2.5
    assert len(rows[0]["centerline_px"]) > 10 and rows[0]["visible_wire_mm"] > 5
    assert not rows[1]["found"] and rows[1]["reason"]
    assert len(list((d / "ov").glob("*.png"))) == 2


def test_segment_reads_a_video_source_and_reports_a_missing_file_in_one_line(frames, tmp_path):
    d, truth, carm = frames
    img = cv2.imread(str(d / "wire.png"), cv2.IMREAD_UNCHANGED)
    small = cv2.resize((img >> 8).astype(np.uint8), (512, 512), interpolation=cv2.INTER_AREA)
    vw = cv2.VideoWriter(str(tmp_path / "run.mkv"), cv2.VideoWriter_fourcc(*"FFV1"), 15, (512, 512))
    for _ in range(3):
        vw.write(cv2.cvtColor(small, cv2.COLOR_GRAY2BGR))
    vw.release()
    res = runner.invoke(build_app(), ["segment", f"video:{tmp_path / 'run.mkv'}"])
    assert res.exit_code == 0, res.output
    assert res.output.count("found tip") == 3
    from navigator.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["segment", str(tmp_path / "missing.png")])
    assert exc.value.code == 2


@pytest.mark.parametrize("pattern,spacing,circles", [((9, 6), 12.0, False), ((7, 5), 14.0, True)])
def test_calibrate_intrinsics_recovers_the_focal_length_of_rendered_target_views(tmp_path, pattern, spacing, circles):
    from navigator.imaging.calibrate import render_target
    from navigator.registration import _rot_axis

    carm = load_carm().scaled(0.5)
    iso = np.asarray(carm.isocentre_mm)
    paths = []
    # the board faces the beam (its normal along e_d), tilted about several axes
    e = carm.basis
    base_rot = np.stack([e[0], e[1], e[2]], axis=1)
    for k, (ax, ang) in enumerate([((1, 0, 0), 0), ((1, 0, 0), 25), ((0, 1, 0), -25), ((1, 1, 0), 30),
                                    ((1, -1, 0), -30), ((0, 1, 1), 20)]):
        rot = _rot_axis(np.asarray(ax, float), np.radians(ang)) @ base_rot
        img = render_target(carm, pattern, spacing, rot, iso + [5.0 * k - 10, 0, 3.0 * k], circles=circles)
        p = tmp_path / f"t{k}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    out = tmp_path / "carm_cal.toml"
    args = ["calibrate", "intrinsics", *paths, "--pattern", f"{pattern[0]}x{pattern[1]}", "--spacing-mm",
            str(spacing), "--out", str(out), "--json"] + (["--circles"] if circles else [])
    res = runner.invoke(build_app(), args)
    assert res.exit_code == 0, res.output
    r = json.loads(res.output)
    assert len(r["images_used"]) >= 5 and r["rms_px"] < 0.5
    assert r["sid_mm"] == pytest.approx(carm.sid_mm, rel=0.02)
    assert r["cx_px"] == pytest.approx(carm.principal_px[0], abs=8) and r["cy_px"] == pytest.approx(
        carm.principal_px[1], abs=8)
    cal = load_carm(out)                                      # the written file is a usable rig
    assert cal.detector_px == (512, 512) and cal.sid_mm == pytest.approx(r["sid_mm"])


def test_calibrate_with_too_few_views_says_what_to_do(tmp_path):
    p = tmp_path / "blank.png"
    cv2.imwrite(str(p), np.full((200, 200), 128, np.uint8))
    from navigator.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["calibrate", "intrinsics", str(p), str(p), str(p)])
    assert exc.value.code == 2


def test_register_from_command_line_pixels_reports_residuals(frames):
    d, truth, carm = frames
    from navigator.anatomy.phantoms import build_phantom

    an = build_phantom("classic", 1000)
    px = [f"{lab}={u:.3f},{v:.3f}" for lab in ("ascending_aorta", "descending_aorta")
          for u, v in carm.project(an.landmark(lab)[:1]) + [3.0, -2.0]]
    res = runner.invoke(build_app(), ["register", "classic", "--px", px[0], "--px", px[1], "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.output)
    assert r["method"] == "similarity2d" and r["rms_mm"] < 0.01 and len(r["landmarks"]) == 2


def test_bench_perception_smoke_runs_and_reports_every_metric():
    res = runner.invoke(build_app(), ["bench", "perception", "--frames", "3", "--phantoms", "classic",
                                      "--noise", "low", "--roadmap", "off", "--faces", "1000", "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.output)
    o = r["overall"]
    for key in ("detection_rate", "tip_px", "tip_mm", "centerline_mm", "false_detections", "wire_free_frames"):
        assert key in o
    assert o["visible_frames"] > 0 and o["wire_free_frames"] > 0
    assert {"render", "segment", "track"} <= set(r["timing_ms"])
