"""Fluoroscopy renderer: exact path lengths, truth, determinism, output formats."""

import numpy as np
import pytest

from navigator.imaging import scenes
from navigator.imaging.carm import load_carm
from navigator.imaging.render import FluoroRenderer, path_length_image, render_frame, split_opaque_tip


@pytest.fixture(scope="module")
def tube():
    # a tube along x (perpendicular to the A/P beam) of radius 10 mm
    return scenes.tube_anatomy(np.array([[-60.0, 0, 0], [60.0, 0, 0]]), 10.0, sides=48, step_mm=5.0)


def test_path_length_through_a_tube_is_its_chord(tube):
    carm = load_carm().scaled(0.25).centred_on(tube.vertices)
    pl = path_length_image(tube, carm)
    # the central column of pixels crosses the tube at heights v: chord = 2 sqrt(R^2 - z^2)
    col = int(round(carm.principal_px[0]))
    for row in range(pl.shape[0]):
        o, d = carm.pixel_ray([col, row])
        # z where the ray crosses the tube axis plane (y = 0)
        z = (o + d * (-o[1] / d[1]))[2]
        expect = 2 * np.sqrt(max(10.0 ** 2 - z ** 2, 0.0)) / abs(d[1])
        if abs(abs(z) - 10.0) > 0.6:          # away from the faceted silhouette
            assert pl[row, col] == pytest.approx(expect, abs=0.35), (row, z)


def test_path_length_matches_trimesh_ray_casts_on_a_phantom():
    import trimesh
    from navigator.anatomy.phantoms import build_phantom

    an = build_phantom("classic", 1000)
    carm = load_carm().scaled(0.125).centred_on(scenes.view_points(an))
    pl = path_length_image(an, carm)
    mesh = trimesh.Trimesh(an.vertices, an.faces, process=False)
    rng = np.random.default_rng(0)
    px = np.argwhere(pl > 1.0)[rng.choice(int((pl > 1.0).sum()), 30, replace=False)][:, ::-1].astype(float)
    o, d = carm.pixel_rays(px)
    loc, ri, _ = mesh.ray.intersects_location(o, d, multiple_hits=True)
    for i, (u, v) in enumerate(px.astype(int)):
        t = np.sort(np.linalg.norm(loc[ri == i] - o[i], axis=1))
        if len(t) % 2:
            continue                           # a grazing ray: trimesh missed one crossing
        ref = float(np.sum(t[1::2] - t[0::2]))
        assert pl[v, u] == pytest.approx(ref, abs=0.05)


def test_render_is_deterministic_per_seed_and_noise_changes_with_it(tube):
    carm = load_carm().scaled(0.5).centred_on(tube.vertices)
    wire = np.array([[-40.0, 0, 0], [30.0, 0, 2.0]])
    a, _ = render_frame(tube, carm, wire, wire[:1], 0.2, 0.8, noise="medium", seed=3)
    b, _ = render_frame(tube, carm, wire, wire[:1], 0.2, 0.8, noise="medium", seed=3)
    c, _ = render_frame(tube, carm, wire, wire[:1], 0.2, 0.8, noise="medium", seed=4)
    assert a.dtype == np.uint8 and a.shape == (512, 512)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a.astype(int) - c.astype(int)).max() > 0


def test_truth_gives_the_projected_tip_centerline_and_a_mask_where_the_wire_is_dark(tube):
    carm = load_carm().centred_on(tube.vertices)
    wire = scenes.resample(np.array([[-50.0, 0, 0], [20.0, 0, 3.0]]), 1.0)
    img, truth = render_frame(tube, carm, wire, np.zeros((0, 3)), 0.18, 0.8, noise=None, seed=0, bits=16)
    assert img.dtype == np.uint16
    np.testing.assert_allclose(truth.tip_px, carm.project(wire[-1:])[0])
    assert len(truth.centerline_px) == len(wire) and truth.tip_visible
    assert truth.mask.sum() > 100
    inside = img[truth.mask].mean()
    ring = img[np.roll(truth.mask, 6, axis=0) & ~truth.mask].mean()
    assert inside < 0.9 * ring                 # radio-opaque wire: darker than beside it


def test_roadmap_darkens_the_vessel_and_not_the_background(tube):
    carm = load_carm().scaled(0.25).centred_on(tube.vertices)
    rend = FluoroRenderer(tube, carm)
    plain, _ = rend.render(None, None, 0.2, 0.8, noise=None)
    road, _ = rend.render(None, None, 0.2, 0.8, noise=None, roadmap=True)
    vessel = rend.pathlen > 5
    assert road[vessel].mean() < 0.8 * plain[vessel].mean()
    np.testing.assert_allclose(road[rend.pathlen == 0].mean(), plain[rend.pathlen == 0].mean(), rtol=0.02)


def test_opaque_tip_split_keeps_the_length_and_shares_the_cut_point():
    wire = scenes.resample(np.array([[0.0, 0, 0], [100.0, 0, 0]]), 1.0)
    shaft, tip = split_opaque_tip(wire, 30.0)
    assert scenes.arc_length(tip) == pytest.approx(30.0)
    assert scenes.arc_length(shaft) == pytest.approx(70.0)
    np.testing.assert_allclose(shaft[-1], tip[0])
