"""Regions from landmarks: local radius, bands, goal / avoid / access faces."""

from pathlib import Path

import numpy as np
import pytest

from navigator.anatomy import load, shapes
from navigator.anatomy import regions as R
from navigator.anatomy.model import Anatomy
from navigator.anatomy.slicer import landmarks_from_centerlines
from navigator.errors import InputError

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "stEVE_bench-dualdevicenav"


@pytest.fixture(scope="module")
def tube():
    return shapes.straight_tube(length_mm=60, radius_mm=5, faces=2000)


@pytest.fixture(scope="module")
def tee():
    return shapes.t_junction(main_radius_mm=5, branch_radius_mm=3, faces=3000)


@pytest.fixture(scope="module")
def steve():
    a = load(str(DATA / "vessel_architecture_collision.obj"))
    marks = landmarks_from_centerlines(DATA / "Centrelines_comb")
    return Anatomy(a.vertices, a.faces, marks, a.cap_faces, a.name, a.source)


def _brute_distances(anatomy, p):
    """Exact point-triangle distances by dense barycentric sampling plus the vertices."""
    t = anatomy.triangles
    u, v = np.meshgrid(np.linspace(0, 1, 41), np.linspace(0, 1, 41))
    m = (u + v) <= 1
    u, v = u[m], v[m]
    pts = t[:, None, 0] + u[None, :, None] * (t[:, None, 1] - t[:, None, 0]) + v[None, :, None] * (t[:, None, 2] - t[:, None, 0])
    return np.linalg.norm(pts - p, axis=2).min(axis=1)


def test_closest_point_on_triangles_matches_dense_sampling(tube):
    rng = np.random.default_rng(1)
    sub = Anatomy(tube.vertices, tube.faces[:200])
    for p in rng.uniform(-8, 8, size=(5, 3)) + [0, 0, 5]:
        exact = np.linalg.norm(R.closest_on_triangles(p, sub.triangles) - p, axis=1)
        brute = _brute_distances(sub, p)
        assert np.all(exact <= brute + 1e-9)
        assert np.all(brute - exact < 0.05)  # sampling resolution of the brute force


def test_local_radius_of_a_straight_tube_is_its_radius_anywhere_in_the_lumen(tube):
    wall = tube.face_centers[tube.wall_faces][100]
    for p in ([0, 0, 30], [2.5, 1.0, 20], wall):
        assert R.local_radius(tube, p) == pytest.approx(5.0, abs=0.1)


def test_local_radius_tells_the_branch_from_the_main_vessel(tee):
    assert R.local_radius(tee, [0, 0, 15]) == pytest.approx(5.0, abs=0.3)
    assert R.local_radius(tee, tee.landmarks["LCCA"][0]) == pytest.approx(3.0, abs=0.3)


def test_region_of_one_point_is_every_wall_face_within_d_wall_plus_radius(tube):
    p = np.array([1.0, 0.0, 30.0])
    got = R.region_faces(tube, p[None])
    d_face = np.linalg.norm(np.stack([R.closest_on_triangles(p, tube.triangles[i:i + 1])[0]
                                      for i in range(tube.n_faces)]) - p, axis=1)
    d_wall = d_face[tube.wall_faces].min()
    expect = np.nonzero(tube.wall_faces & (d_face <= d_wall + R.local_radius(tube, p)))[0]
    np.testing.assert_array_equal(got, expect)
    # an explicit radius narrows the band
    narrow = R.region_faces(tube, p[None], radius=1.0)
    assert set(narrow) < set(got) and len(narrow) > 0
    assert not np.any(tube.cap_faces[got])


def test_region_of_a_polyline_covers_the_band_along_it(tube):
    line = np.array([[0, 0, 15.0], [0, 0, 45.0]])
    faces = R.region_faces(tube, line, radius=1.0)
    z = tube.face_centers[faces][:, 2]
    # half-width w = d_wall + 1 mm: a sphere of radius w around each end meets the wall
    # (radius ~5) sqrt(w^2 - 5^2) beyond the end
    w = R.distances_to_wall(tube, line[:1])[0] + 1.0
    reach = np.sqrt(w**2 - R.distances_to_wall(tube, line[:1])[0] ** 2)
    assert abs(z.min() - (15 - reach)) < 1.0 and abs(z.max() - (45 + reach)) < 1.0
    # every wall face whose centre is inside the band in the middle is in it: whole rings
    mid = tube.wall_faces & (np.abs(tube.face_centers[:, 2] - 30) < 10)
    assert set(np.nonzero(mid)[0]) <= set(faces)


def test_goal_avoid_and_access_on_a_t_junction(tee):
    goal_l, avoid_l = R.goal_faces(tee, "lcca"), R.avoid_faces(tee, "LCCA")
    goal_r, avoid_r = R.goal_faces(tee, "RCCA"), R.avoid_faces(tee, "rcca")
    access = R.access_faces(tee)
    assert len(goal_l) and len(avoid_l) and len(goal_r) and len(avoid_r) and len(access)
    assert not set(goal_l) & set(avoid_l) and not set(goal_r) & set(avoid_r)
    # LCCA goal at the branch tip, RCCA (the other target) avoided when going to LCCA
    tip = tee.landmarks["LCCA"][0]
    w = R.distances_to_wall(tee, tip[None])[0] + R.local_radius(tee, tip)
    d_goal = np.linalg.norm(R.closest_on_triangles(tip, tee.triangles[goal_l]) - tip, axis=1)
    assert np.all(d_goal <= w + 1e-9) and 5.0 < w < 7.0  # branch radius 3: about 2 x 3 mm
    assert set(goal_r) <= set(avoid_l) | set(goal_l)
    assert set(goal_l) <= set(avoid_r)
    start = tee.landmarks["descending_aorta"][0]
    w = R.distances_to_wall(tee, start[None])[0] + R.local_radius(tee, start)
    d_acc = np.linalg.norm(R.closest_on_triangles(start, tee.triangles[access]) - start, axis=1)
    assert np.all(d_acc <= w + 1e-9)


def test_bca_is_avoided_for_lcca_but_not_for_rcca(tee):
    marks = dict(tee.landmarks, BCA=np.array([[0.0, 0.0, 45.0]]))
    a = Anatomy(tee.vertices, tee.faces, marks, tee.cap_faces)
    bca = set(R.region_faces(a, marks["BCA"]))
    assert bca & set(R.avoid_faces(a, "LCCA"))
    assert not bca & set(R.avoid_faces(a, "RCCA"))


def test_bad_targets_and_missing_landmarks_raise_input_error(tube):
    with pytest.raises(InputError, match="unknown target 'LSA'"):
        R.goal_faces(tube, "LSA")
    bare = Anatomy(tube.vertices, tube.faces, {}, tube.cap_faces, name="bare")
    with pytest.raises(InputError, match="bare: no RCCA landmark"):
        R.goal_faces(bare, "RCCA")
    with pytest.raises(InputError, match="no descending_aorta"):
        R.access_faces(bare)


def test_regions_on_the_real_stEVE_mesh_are_separate_and_where_the_landmarks_say(steve):
    c = steve.face_centers
    for t, other in (("LCCA", "RCCA"), ("RCCA", "LCCA")):
        goal, avoid = R.goal_faces(steve, t), R.avoid_faces(steve, t)
        assert 5 < len(goal) < 100 and len(avoid) > 100
        assert not set(goal) & set(avoid)
        tip = steve.landmarks[t][-1]
        assert np.all(np.linalg.norm(c[goal] - tip, axis=1) < 15)
        # the other carotid's tip region is avoided
        near_other = np.nonzero(np.linalg.norm(c - steve.landmarks[other][-1], axis=1) < 3)[0]
        assert len(near_other) and set(near_other) <= set(avoid)
    # the vertebrals are avoided for both, the BCA only on the way to the LCCA
    vert = set(R.region_faces(steve, steve.landmarks["vertebral"]))
    bca = set(R.region_faces(steve, steve.landmarks["BCA"]))
    assert vert & set(R.avoid_faces(steve, "LCCA")) and vert & set(R.avoid_faces(steve, "RCCA"))
    assert bca & set(R.avoid_faces(steve, "LCCA")) and not bca & set(R.avoid_faces(steve, "RCCA"))
    access = R.access_faces(steve)
    assert len(access) > 50 and not set(access) & set(R.goal_faces(steve, "LCCA"))


def test_the_stEVE_common_origin_gives_each_carotid_its_branch_and_the_other(steve):
    """`landmarks_from_centerlines` marks where the BCA's curve starts at the LCCA's (a
    bovine-type arch); `shared_ostium` then names the route's arch branch (RCCA: the BCA)
    and the other, each by the direction from the origin to its first landmark point."""
    o = steve.landmarks["common_origin"]
    assert o.shape == (1, 3) and R._local_radius(steve, R._WallIndex(steve), o[0]) > 8.0
    point, into, others = R.shared_ostium(steve, "RCCA")
    bca, lcca = (steve.landmarks[b][0] - o[0] for b in ("BCA", "LCCA"))
    assert np.allclose(point, o[0]) and others.shape == (1, 3)
    assert np.allclose(into, bca / np.linalg.norm(bca))
    assert np.allclose(others[0], lcca / np.linalg.norm(lcca))
    p2, into2, others2 = R.shared_ostium(steve, "LCCA")
    assert np.allclose(p2, point) and np.allclose(into2, others[0]) and np.allclose(others2[0], into)
    plain = Anatomy(steve.vertices, steve.faces,
                    {k: v for k, v in steve.landmarks.items() if k != "common_origin"},
                    steve.cap_faces, steve.name, steve.source)
    assert R.shared_ostium(plain, "RCCA") is None and R.shared_ostium(plain, "LCCA") is None
    bad = Anatomy(steve.vertices, steve.faces, {**steve.landmarks, "common_origin": steve.landmarks["BCA"][:1]},
                  steve.cap_faces, steve.name, steve.source)
    with pytest.raises(InputError, match="BCA landmark's first point is the common_origin"):
        R.shared_ostium(bad, "RCCA")
