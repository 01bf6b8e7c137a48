"""`analyze` on a folder a user assembles (frames + session.json, no events), on the loop's
own decision events, and through the perception stage's C-arm model."""

import json

import cv2
import numpy as np
import pytest

from navigator.analysis.projection import projector_from_session
from navigator.analysis.tracking_error import analyze_recording
from navigator.recording import Recording, RecordingWriter


@pytest.fixture(scope="module")
def rig():
    from navigator.anatomy.shapes import straight_tube
    from navigator.imaging.carm import load_carm

    an = straight_tube(60.0, 5.0, 800)
    return an, load_carm().centred_on(an.vertices).scaled(0.5)


def _wire(an, length_mm, n=40):
    """A straight guidewire along the tube axis (z), 2 mm off-axis in x, tip last."""
    gw = np.zeros((n, 3))
    gw[:, 0] = 2.0
    gw[:, 2] = 5.0 + np.linspace(0.0, length_mm, n)
    return gw


class _TruthSegmenter:
    """Stands in for segment_wire: returns the renderer's truth for a known frame."""

    def __init__(self):
        self.truth = {}

    def __call__(self, image, mm_per_px=None):
        t = self.truth[image.tobytes()]
        return type("Det", (), {"found": True, "tip_px": t.tip_px,
                                "centerline_px": t.centerline_px})()


def _user_folder(d, an, carm, offset_mm, seg):
    from navigator.imaging.render import render_frame

    d.mkdir()
    nodes = [{"point": [2.0 + offset_mm, 0.0, 5.0], "primitive": "start"}]
    for k, L in enumerate([12.0, 22.0, 32.0]):
        gw = _wire(an, L)
        img, truth = render_frame(an, carm, gw, gw[:4], 0.45, 1.0, noise="low", seed=k)
        seg.truth[img.tobytes()] = truth
        cv2.imwrite(str(d / f"frame_{k + 1}.png"), img)
        # the plan's node sits offset_mm beside (in x, the image columns) where the tip went
        nodes.append({"point": (gw[-1] + [offset_mm, 0, 0]).tolist(), "primitive": "glide"})
    (d / "session.json").write_text(json.dumps({
        "calibration": {"carm": carm.to_dict()}, "registration": None,
        "plan": {"nodes": nodes}, "target": "LCCA"}))
    return Recording.open(d)


@pytest.mark.parametrize("offset_mm", [0.0, 1.5])
def test_user_folder_frames_are_segmented_and_scored_through_the_carm(tmp_path, rig, offset_mm):
    an, carm = rig
    seg = _TruthSegmenter()
    a = analyze_recording(_user_folder(tmp_path / "user", an, carm, offset_mm, seg), segment=seg)
    assert a.mode == "nearest" and len(a.nodes) == 3
    np.testing.assert_allclose(a.errors(), offset_mm, atol=1e-6)


def test_user_folder_with_the_real_segmenter_scores_a_plan_offset(tmp_path, rig):
    """End to end through navigator.imaging.segment.segment_wire (its accuracy ~0.3 mm) on
    full-size frames (at 512 px a 0.9 mm wire blurs into what it calls a catheter)."""
    from navigator.imaging.carm import load_carm

    an, _ = rig
    carm = load_carm().centred_on(an.vertices)
    a = analyze_recording(_user_folder(tmp_path / "user", an, carm, 1.5, _TruthSegmenter()))
    assert a.n_frames_seen == 3, "segment_wire found no wire in plain rendered frames"
    np.testing.assert_allclose(a.errors(), 1.5, atol=0.4)


def test_projection_through_the_session_carm_matches_the_carm_model(rig):
    _, carm = rig
    proj = projector_from_session({"calibration": {"carm": carm.to_dict()},
                                   "registration": {"t": [1.0, 0.0, 0.0]}})
    p = np.array([[0.0, 0.0, 10.0], [3.0, 1.0, 40.0]])
    np.testing.assert_allclose(proj.project(p), carm.project(p + [1.0, 0, 0]))
    assert proj.mm_per_px_at_isocentre == pytest.approx(carm.mm_per_px_at_isocentre)


def test_the_loops_decision_events_are_scored_per_node_and_plan(tmp_path, rig):
    """Events as navigator.loop's sink writes them ("type": "decision", replans)."""
    _, carm = rig
    nodes = [{"point": [0.0, 0.0, z], "primitive": p} for z, p in
             [(5, "start"), (15, "glide"), (25, "rebound")]]
    px = carm.project(np.array([n["point"] for n in nodes]))
    mpp = carm.mm_per_px_at_isocentre
    rec_dir = tmp_path / "r"
    with RecordingWriter(rec_dir, {"calibration": {"carm": carm.to_dict()},
                                   "plan": {"nodes": nodes}}) as w:
        def decision(frame, step, tip):
            w.append_event({"type": "decision", "t": 0.0, "frame_index": frame,
                            "decision": {"kind": "continue", "step": step},
                            "tip_px": tip, "tip_mm": None, "expected_px": px[step].tolist()})
        decision(0, 1, (px[1] + [0.5 / mpp, 0]).tolist())   # 0.5 mm off, then corrected:
        decision(1, 1, (px[1] + [0.2 / mpp, 0]).tolist())   # the last frame at node 1 counts
        decision(2, 2, (px[2] + [0, 0.3 / mpp]).tolist())
        w.append_event({"type": "replan", "success": True})
        decision(3, 2, (px[2] + [0, 4.0 / mpp]).tolist())   # plan 1: not in the recording
    a = analyze_recording(Recording.open(rec_dir))
    assert [(n.plan_id, n.node) for n in a.nodes] == [(0, 1), (0, 2)]
    np.testing.assert_allclose(a.errors(), [0.2, 0.3], atol=1e-9)


def test_registration_dict_of_the_perception_stage_is_understood(rig):
    """navigator.registration.Registration.to_dict() writes {"method", "R", "t_mm", ...}
    for w = R p + t."""
    _, carm = rig
    th = np.deg2rad(10.0)
    R = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    t = np.array([2.0, -1.0, 3.0])
    reg = {"method": "pnp", "R": R.tolist(), "t_mm": t.tolist(), "rms_mm": 0.1}
    proj = projector_from_session({"calibration": {"carm": carm.to_dict()}, "registration": reg})
    p = np.array([[0.0, 0.0, 10.0], [3.0, 1.0, 40.0]])
    np.testing.assert_allclose(proj.project(p), carm.project(p @ R.T + t), atol=1e-9)
