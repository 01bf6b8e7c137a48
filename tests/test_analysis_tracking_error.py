"""The paper's tracking error on synthetic recordings whose true errors are known."""

import json

import numpy as np
import pytest

from navigator.analysis.projection import projector_from_session, registration_transform
from navigator.analysis.tracking_error import (
    analyze_recording,
    error_stats,
    node_tracking_errors,
    point_polyline_distance,
    pooled_summary,
    tip_error_mm,
)
from navigator.errors import InputError
from navigator.recording import Recording, RecordingWriter

F, C, D = 2000.0, 256.0, 1000.0          # focal px, principal point px, depth mm
MM_PER_PX = D / F                        # 0.5 mm per px at the isocentre (z = 0 plane)
K = [[F, 0, C], [0, F, C], [0, 0, 1]]
CAL = {"K": K, "R": np.eye(3).tolist(), "t": [0, 0, D], "mm_per_px_at_isocentre": MM_PER_PX}


def _project(p, R=np.eye(3), t=np.zeros(3)):
    """Independent pinhole projection of anatomy points through a registration (R, t)."""
    x = np.atleast_2d(p) @ R.T + t + [0, 0, D]
    return F * x[:, :2] / x[:, 2:3] + C


def _nodes(n=6):
    """A straight plan along +x at z = 0 (mm): start + glides."""
    pts = np.c_[np.linspace(0, 50, n), np.zeros(n), np.zeros(n)]
    prims = ["start"] + ["glide", "rebound", "launch"] * n
    return [{"point": p.tolist(), "primitive": prims[i], "face": i} for i, p in enumerate(pts)]


def _write(rec_dir, nodes, offsets_mm, *, registration=None, step_mode=True, truth_mm=None,
           with_frames=True):
    """One frame per node i >= 1: the observed wire runs from node 0 to node i shifted by
    offsets_mm[i] along image +v (perpendicular to the plan), tip at its end."""
    R = np.eye(3) if registration is None else np.asarray(registration["R"])
    t = np.zeros(3) if registration is None else np.asarray(registration["t"])
    pts = np.array([n["point"] for n in nodes])
    px = _project(pts, R, t)
    session = {"target": "RCCA", "anatomy": {"spec": "synthetic"}, "calibration": CAL,
               "registration": registration, "plan": {"nodes": nodes, "target": "RCCA"}}
    with RecordingWriter(rec_dir, session) as w:
        for i in range(1, len(nodes)):
            shift = np.array([0.0, offsets_mm[i] / MM_PER_PX])
            line = np.linspace(px[0], px[i], 20) + shift
            ev = {"kind": "frame", "index": i, "t": 0.1 * i,
                  "detection": {"found": True, "tip_px": line[-1], "centerline_px": line}}
            if step_mode:
                ev["node_index"] = i
                ev["plan_id"] = 0
            if truth_mm is not None:
                gw = pts[: i + 1] + [0.0, 0.0, truth_mm[i]]
                ev["truth"] = {"guidewire": gw, "guidewire_tip": gw[-1]}
                ev["tracker"] = {"tip_mm": gw[-1] + [0.3, 0.4, 0.0]}
            if with_frames:
                w.write_frame(i, 0.1 * i, np.zeros((32, 32), np.uint8))
            w.append_event(ev)
    return Recording.open(rec_dir)


def test_point_polyline_distance_measures_to_segments_not_only_vertices():
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    d = point_polyline_distance(np.array([[5.0, 3.0], [13.0, 4.0], [-3.0, 0.0]]), line)
    np.testing.assert_allclose(d, [3.0, 5.0, 3.0])
    assert point_polyline_distance(np.array([[1.0, 1.0, 1.0]]), np.array([[1.0, 1.0, 3.0]]))[0] == 2.0


def test_tip_error_mm_scales_pixels_by_mm_per_px():
    assert tip_error_mm([10, 10], [13, 14], 0.25) == pytest.approx(1.25)


def test_node_tracking_errors_nearest_frame_and_given_frame():
    nodes = np.array([[0.0, 0.0], [10.0, 0.0]])
    wires = [np.array([[0.0, 4.0], [10.0, 4.0]]), np.array([[0.0, 1.0], [10.0, 1.0]]), None]
    np.testing.assert_allclose(node_tracking_errors(nodes, wires, 0.5), [0.5, 0.5])
    e = node_tracking_errors(nodes, wires, 0.5, node_frames=[0, 2])
    assert e[0] == pytest.approx(2.0) and np.isnan(e[1])


def test_error_stats_ignores_missing_values():
    s = error_stats([1.0, np.nan, 3.0, 2.0])
    assert (s["n"], s["median"], s["max"], s["mean"]) == (3, 2.0, 3.0, 2.0)
    assert error_stats([])["max"] is None


def test_reported_error_equals_the_known_offset_of_the_observed_wire(tmp_path):
    nodes = _nodes(6)
    offsets = [0.0, 0.1, 0.25, 0.4, 0.64, 0.3]
    rec = _write(tmp_path / "r", nodes, offsets)
    a = analyze_recording(rec)
    assert a.mode == "step"
    assert [n.node for n in a.nodes] == [1, 2, 3, 4, 5]
    np.testing.assert_allclose(a.errors(), offsets[1:], atol=1e-9)
    np.testing.assert_allclose(a.errors("tip_error_mm"), offsets[1:], atol=1e-9)
    s = a.summary()["tracking_error_mm"]
    assert s["max"] == pytest.approx(0.64) and s["n"] == 5
    assert s["median"] == pytest.approx(np.median(offsets[1:]))


def test_nearest_error_takes_each_node_at_the_frame_of_its_plan_that_came_nearest(tmp_path):
    # frame j's wire covers nodes 1..j at offsets[j]: a later, closer pass counts, and so
    # does nothing of another plan (plan 1's frame runs through every node exactly)
    nodes = _nodes(6)
    offsets = [0.0, 0.1, 0.25, 0.4, 0.64, 0.3]
    rec_dir = tmp_path / "r"
    _write(rec_dir, nodes, offsets)
    px = _project(np.array([n["point"] for n in nodes]))
    with open(rec_dir / "events.jsonl", "a") as fh:
        fh.write(json.dumps({"kind": "plan", "plan_id": 1, "plan": {"nodes": nodes[4:]}}) + "\n")
        fh.write(json.dumps({"kind": "frame", "index": 10, "plan_id": 1, "node_index": 1,
                             "detection": {"found": True, "tip_px": px[-1].tolist(),
                                           "centerline_px": px.tolist()}}) + "\n")
    a = analyze_recording(Recording.open(rec_dir))
    first = [n for n in a.nodes if n.plan_id == 0]
    np.testing.assert_allclose([n.error_mm for n in first], offsets[1:], atol=1e-9)
    np.testing.assert_allclose([n.nearest_error_mm for n in first], [0.1, 0.25, 0.3, 0.3, 0.3],
                               atol=1e-9)
    s = a.summary()["tracking_error_nearest_mm"]
    assert s["max"] == pytest.approx(0.3) and s["n"] == 6  # plan 1's node 1 scores 0
    assert pooled_summary([a])["tracking_error_nearest_mm"]["n"] == 6


def test_a_node_whose_own_frame_missed_the_wire_has_no_nearest_error_either(tmp_path):
    rec_dir = tmp_path / "r"
    _write(rec_dir, _nodes(4), [0.0, 0.1, 0.2, 0.3])
    with open(rec_dir / "events.jsonl", "a") as fh:  # node 2 left with the wire unseen
        fh.write(json.dumps({"kind": "frame", "index": 20, "plan_id": 0, "node_index": 2,
                             "detection": {"found": False}}) + "\n")
    a = analyze_recording(Recording.open(rec_dir))
    assert [n.error_mm is None for n in a.nodes] == [False, True, False]
    np.testing.assert_allclose(a.errors("nearest_error_mm"), [0.1, np.nan, 0.3], atol=1e-9)


def test_nearest_mode_without_node_index_finds_the_frame_closest_to_each_node(tmp_path):
    nodes = _nodes(5)
    offsets = [0.0, 0.2, 0.2, 0.2, 0.2]
    a = analyze_recording(_write(tmp_path / "r", nodes, offsets, step_mode=False))
    assert a.mode == "nearest"
    np.testing.assert_allclose(a.errors(), 0.2, atol=1e-9)
    np.testing.assert_allclose(a.errors("nearest_error_mm"), a.errors(), atol=0)


def test_registration_is_applied_before_projection(tmp_path):
    th = np.deg2rad(30)
    R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    reg = {"R": R.tolist(), "t": [5.0, -3.0, 2.0]}
    nodes = _nodes(5)
    rec = _write(tmp_path / "r", nodes, [0.0] * 5, registration=reg)
    np.testing.assert_allclose(analyze_recording(rec).errors(), 0.0, atol=1e-9)
    rec.session["registration"] = None  # the same wire judged without the registration
    assert np.nanmax(analyze_recording(rec).errors()) > 1.0


def test_inverse_registration_direction_round_trips():
    reg = {"R": np.eye(3), "t": [1.0, 2.0, 3.0], "scale": 2.0}
    s, R, t = registration_transform(reg)
    si, Ri, ti = registration_transform(dict(reg, direction="carm_to_anatomy"))
    p = np.array([4.0, -1.0, 7.0])
    np.testing.assert_allclose(si * Ri @ (s * R @ p + t) + ti, p)


def test_true_3d_error_and_tip_estimate_error_come_from_ground_truth(tmp_path):
    nodes = _nodes(5)
    truth = [0.0, 0.5, 1.0, 0.2, 0.7]
    a = analyze_recording(_write(tmp_path / "r", nodes, [0.1] * 5, truth_mm=truth))
    np.testing.assert_allclose(a.errors("true_error_3d_mm"), truth[1:], atol=1e-9)
    np.testing.assert_allclose(a.tip_estimate_3d_mm, 0.5, atol=1e-9)


def test_replanned_nodes_are_judged_against_the_plan_in_force(tmp_path):
    nodes = _nodes(4)
    rec_dir = tmp_path / "r"
    rec = _write(rec_dir, nodes, [0.0, 0.1, 0.1, 0.1])
    # a replan (plan 1) moves the last node 2 mm along image v; the wire followed it
    new_nodes = [dict(n) for n in nodes]
    new_nodes[3] = dict(new_nodes[3], point=[nodes[3]["point"][0], 2.0, 0.0])
    px = _project(np.array([n["point"] for n in new_nodes]))
    with open(rec_dir / "events.jsonl", "a") as fh:
        fh.write(json.dumps({"kind": "plan", "plan_id": 1, "plan": {"nodes": new_nodes}}) + "\n")
        fh.write(json.dumps({"kind": "frame", "index": 10, "plan_id": 1, "node_index": 3,
                             "detection": {"found": True, "tip_px": px[3].tolist(),
                                           "centerline_px": [px[0].tolist(), px[3].tolist()]}})
                 + "\n")
    a = analyze_recording(Recording.open(rec_dir))
    by = {(n.plan_id, n.node): n.error_mm for n in a.nodes}
    assert by[(1, 3)] == pytest.approx(0.0, abs=1e-9)
    assert by[(0, 3)] == pytest.approx(0.1)


def test_pooled_stats_cover_every_recording(tmp_path):
    a = analyze_recording(_write(tmp_path / "a", _nodes(3), [0, 0.1, 0.2]))
    b = analyze_recording(_write(tmp_path / "b", _nodes(3), [0, 0.3, 0.5]))
    p = pooled_summary([a, b])["tracking_error_mm"]
    assert p["n"] == 4 and p["max"] == pytest.approx(0.5) and p["mean"] == pytest.approx(0.275)


def test_session_without_calibration_is_an_actionable_error(tmp_path):
    rec = _write(tmp_path / "r", _nodes(3), [0, 0, 0])
    rec.session.pop("calibration")
    with pytest.raises(InputError, match="calibration"):
        analyze_recording(rec)


def test_plan_given_in_pixels_works_without_calibration(tmp_path):
    nodes = _nodes(4)
    rec = _write(tmp_path / "r", nodes, [0, 0.2, 0.2, 0.2])
    rec.session.pop("calibration")
    rec.session["plan_px"] = _project(np.array([n["point"] for n in nodes])).tolist()
    rec.session["mm_per_px_at_isocentre"] = MM_PER_PX
    np.testing.assert_allclose(analyze_recording(rec).errors(), 0.2, atol=1e-9)


def test_pinhole_projector_maps_isocentre_plane_at_mm_per_px():
    proj = projector_from_session({"calibration": CAL})
    px = proj.project(np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]))
    assert np.linalg.norm(px[1] - px[0]) * proj.mm_per_px_at_isocentre == pytest.approx(10.0)
