"""Landmark 2D/3D registration (2 points similarity, >= 4 PnP) and back-projection."""

import json

import numpy as np
import pytest

from navigator.errors import InputError
from navigator.imaging import scenes
from navigator.imaging.carm import load_carm
from navigator.registration import (Registration, WallRayCaster, _rot_axis, back_project, read_landmark_pixels,
                                    register_from_pixels, register_landmarks)


@pytest.fixture(scope="module")
def classic():
    from navigator.anatomy.phantoms import build_phantom

    an = build_phantom("classic", 2000)
    return an, load_carm().centred_on(scenes.view_points(an))


def _true_pose(carm, angle_deg=7.0, shift=(3.0, -12.0, 4.0)):
    rot = _rot_axis(carm.basis[2], np.radians(angle_deg))
    iso = np.asarray(carm.isocentre_mm)
    return Registration(rot, iso - rot @ iso + np.asarray(shift))


def test_two_aorta_landmarks_recover_an_in_plane_pose_exactly(classic):
    an, carm = classic
    truth = _true_pose(carm)
    labels = ("ascending_aorta", "descending_aorta")
    pts = np.array([an.landmark(lab)[0] for lab in labels])
    reg = register_landmarks(carm, pts, truth.project(carm, pts), labels)
    assert reg.method == "similarity2d"
    assert reg.residuals_mm.max() < 1e-3
    probe = an.vertices[::50]
    err = np.linalg.norm(reg.project(carm, probe) - truth.project(carm, probe), axis=1)
    assert err.max() < 0.05


def test_pnp_with_many_landmarks_recovers_a_full_pose_and_reports_residuals_in_mm(classic):
    an, carm = classic
    rot = _rot_axis(np.array([0.3, 1.0, 0.2]), np.radians(6.0))
    iso = np.asarray(carm.isocentre_mm)
    truth = Registration(rot, iso - rot @ iso + [2.0, 5.0, -3.0])
    specs = ["ascending_aorta", "descending_aorta", "LCCA", "RCCA", "BCA#0", "LSA#0", "LSA#-1", "RSA#-1"]
    from navigator.registration import landmark_point

    pts = np.array([landmark_point(an, s) for s in specs])
    rng = np.random.default_rng(0)
    px = truth.project(carm, pts) + rng.normal(0, 0.3, (len(pts), 2))
    reg = register_landmarks(carm, pts, px, tuple(specs))
    assert reg.method == "pnp"
    assert reg.rms_mm < 0.2 and reg.residuals_mm.shape == (len(specs),)
    probe = an.vertices[::40]
    err_mm = np.linalg.norm(reg.to_world(probe) - truth.to_world(probe), axis=1)
    assert np.median(err_mm) < 2.0
    d = reg.to_dict()
    assert d["method"] == "pnp" and len(d["landmarks"]) == len(specs)


def test_landmark_pixels_from_json_and_bad_input_errors(tmp_path, classic):
    an, carm = classic
    truth = _true_pose(carm, 0.0, (0.0, 0.0, 0.0))
    px = {lab: truth.project(carm, an.landmark(lab)[:1])[0].tolist() for lab in ("ascending_aorta", "descending_aorta")}
    f = tmp_path / "lm.json"
    f.write_text(json.dumps({"landmarks": px}))
    reg = register_from_pixels(carm, an, read_landmark_pixels(f))
    assert reg.rms_mm < 1e-3 and np.allclose(reg.R, np.eye(3), atol=1e-6)
    f.write_text("{bad json")
    with pytest.raises(InputError, match="JSON"):
        read_landmark_pixels(f)
    with pytest.raises(InputError, match="not in the anatomy"):
        register_from_pixels(carm, an, {"nowhere": np.zeros(2), "LCCA": np.zeros(2)})


def test_back_projection_picks_the_wall_crossing_nearest_the_prediction(classic):
    an, carm = classic
    reg = Registration.identity()
    caster = WallRayCaster(an)
    # a wall point of the descending aorta, seen along its pixel ray
    rng = np.random.default_rng(2)
    for face in rng.choice(np.nonzero(an.wall_faces)[0], 10, replace=False):
        p = an.face_centers[face]
        px = carm.project(p[None])[0]
        o, d = carm.pixel_ray(px)
        t, hits = caster.hits(o, d)
        assert len(hits) >= 2
        near = back_project(px, carm, reg, prediction_mm=p + rng.normal(0, 0.5, 3), caster=caster)
        assert np.linalg.norm(near - p) < 0.5
    # without a prediction: the first crossing from the source (posterior wall in A/P)
    first = back_project(px, carm, reg, anatomy=an)
    np.testing.assert_allclose(first, hits[0])
    # a ray that misses: nan without a prediction, the ray point nearest it with one
    miss_px = np.array([2.0, 2.0])
    assert np.isnan(back_project(miss_px, carm, reg, caster=caster)).all()
    q = back_project(miss_px, carm, reg, prediction_mm=np.array(carm.isocentre_mm), caster=caster)
    assert np.isfinite(q).all()


def test_back_projection_keeps_the_predicted_depth_when_only_other_vessels_are_on_the_ray(
        classic):
    """A ray that misses the tip's vessel (its image on the wall, the registration off)
    still crosses others: a crossing more than max_depth_jump_mm deeper or shallower than
    the prediction is not taken for the tip; the ray point at the prediction's depth is."""
    an, carm = classic
    reg = Registration.identity()
    caster = WallRayCaster(an)
    p = an.face_centers[np.nonzero(an.wall_faces)[0][123]]
    px = carm.project(p[None])[0]
    o, d = carm.pixel_ray(px)
    t, hits = caster.hits(o, d)
    t_p = float((p - o) @ d)
    far = o + (t.max() + 50.0) * d  # on the ray, 50 mm beyond its last crossing
    q = back_project(px, carm, reg, prediction_mm=far, caster=caster)
    np.testing.assert_allclose(q, far, atol=1e-6)
    wide = back_project(px, carm, reg, prediction_mm=far, caster=caster,
                        max_depth_jump_mm=np.inf)
    np.testing.assert_allclose(wide, hits[-1], atol=1e-6)  # ungated: the deepest crossing
    near = back_project(px, carm, reg, prediction_mm=o + (t_p + 10.0) * d, caster=caster)
    assert np.linalg.norm(hits - near, axis=1).min() < 1e-6  # within the gate: a crossing


def test_back_projection_undoes_the_registration(classic):
    an, carm = classic
    truth = _true_pose(carm, 5.0, (4.0, -3.0, 2.0))
    caster = WallRayCaster(an)
    p = an.face_centers[np.nonzero(an.wall_faces)[0][123]]
    px = truth.project(carm, p[None])[0]
    q = back_project(px, carm, truth, prediction_mm=p, caster=caster)
    assert np.linalg.norm(q - p) < 0.3
