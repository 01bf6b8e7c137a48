"""C-arm geometry: projection, rays, rig loading, centring."""

import dataclasses

import numpy as np
import pytest

from navigator.errors import InputError
from navigator.imaging.carm import CArm, load_carm


def test_default_rig_is_an_ap_view_of_a_1024_detector_with_clinical_values():
    carm = load_carm()
    assert carm.detector_px == (1024, 1024)
    assert 1000 <= carm.sid_mm <= 1200 and 700 <= carm.sod_mm <= 800
    assert 0.2 <= carm.pixel_pitch_mm <= 0.3
    assert carm.primary_deg == 0 and carm.secondary_deg == 0
    # A/P: beam from posterior to anterior (-y), patient left to the image right, feet down
    e_u, e_v, e_d = carm.basis
    np.testing.assert_allclose(e_d, [0, -1, 0], atol=1e-12)
    p = carm.project(np.array([[0, 0, 0], [10, 0, 0], [0, 0, 10]]))
    assert p[1, 0] > p[0, 0] and p[2, 1] < p[0, 1]


def test_isocentre_projects_to_the_principal_point_and_mm_per_px_follows_magnification():
    carm = load_carm()
    np.testing.assert_allclose(carm.project(np.array(carm.isocentre_mm))[0], carm.principal_px, atol=1e-9)
    d = carm.project(np.array([[1.0, 0, 0]]))[0] - carm.project(np.zeros(3))[0]
    assert d[0] == pytest.approx(1.0 / carm.mm_per_px_at_isocentre, rel=1e-6)
    assert carm.mm_per_px_at_isocentre == pytest.approx(carm.pixel_pitch_mm * carm.sod_mm / carm.sid_mm)


@pytest.mark.parametrize("primary,secondary", [(0, 0), (30, 0), (-25, 15), (10, -20)])
def test_pixel_ray_passes_through_the_point_that_projected_to_that_pixel(primary, secondary):
    carm = dataclasses.replace(load_carm(), primary_deg=primary, secondary_deg=secondary,
                               isocentre_mm=(5.0, -3.0, 40.0))
    rng = np.random.default_rng(1)
    pts = np.asarray(carm.isocentre_mm) + rng.uniform(-60, 60, (20, 3))
    px = carm.project(pts)
    for p, q in zip(pts, px):
        o, d = carm.pixel_ray(q)
        assert np.linalg.norm(d) == pytest.approx(1.0)
        off = (p - o) - ((p - o) @ d) * d
        assert np.linalg.norm(off) < 1e-6


def test_lao_rotation_moves_the_detector_toward_the_patients_left():
    carm = load_carm().with_view(30.0)
    e_d = carm.basis[2]
    assert e_d[0] > 0.4 and e_d[1] < 0           # source -> detector points to +x (left), anterior


def test_centred_on_puts_the_bounding_box_centre_at_the_principal_point():
    pts = np.array([[10.0, 20, 30], [50, -20, 130]])
    carm = load_carm().centred_on(pts)
    np.testing.assert_allclose(carm.isocentre_mm, [30, 0, 80])
    np.testing.assert_allclose(carm.project(np.array([[30.0, 0, 80]]))[0], carm.principal_px, atol=1e-9)


def test_opencv_camera_is_right_handed_and_matches_project_after_the_mirror():
    carm = load_carm().with_view(20, 10)
    k, r, t = carm.opencv_camera()
    assert np.linalg.det(r) == pytest.approx(1.0)
    p = np.array([[12.0, -7, 33], [-40, 10, -5]])
    cam = p @ r.T + t
    uv = (cam @ k.T)[:, :2] / cam[:, 2:]
    np.testing.assert_allclose(carm.flip_u(uv), carm.project(p), atol=1e-9)


def test_scaled_rig_keeps_the_geometry_in_millimetres():
    carm = load_carm()
    half = carm.scaled(0.5)
    assert half.detector_px == (512, 512)
    assert half.mm_per_px_at_isocentre == pytest.approx(2 * carm.mm_per_px_at_isocentre)
    p = np.array([[20.0, 5, -30]])
    np.testing.assert_allclose((half.project(p) + 0.5) * 2 - 0.5, carm.project(p), atol=1e-9)


def test_bad_calibration_files_give_clear_input_errors(tmp_path):
    bad = tmp_path / "c.toml"
    bad.write_text("[carm]\nsid_mm = 1000\n")
    with pytest.raises(InputError, match="lacks"):
        load_carm(bad)
    bad.write_text("[carm\n")
    with pytest.raises(InputError, match="TOML"):
        load_carm(bad)
    with pytest.raises(InputError, match="not found"):
        load_carm(tmp_path / "missing.toml")
    with pytest.raises(InputError, match="sod_mm < sid_mm"):
        CArm(sid_mm=500, sod_mm=700, detector_px=(10, 10), pixel_pitch_mm=0.3)
