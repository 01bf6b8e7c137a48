"""Geometry kernels against ground truth: trimesh, analytic shapes, hand-made triangles."""

import numpy as np
import pytest
import trimesh
from scipy import stats

from navigator.anatomy.model import Anatomy
from navigator.errors import InputError
from navigator.geometry import (build_surface, closest_points, contains_points, fast, ray_hits,
                                reference, sample_points)
from navigator.geometry.meshes import capped_tube, icosphere

BACKENDS = [fast, reference]
R_TUBE, L_TUBE = 6.0, 80.0


@pytest.fixture(scope="module")
def sphere_pair():
    a = icosphere(3, radius_mm=12.0)
    return a, build_surface(a)


@pytest.fixture(scope="module")
def tube_pair():
    a = capped_tube(1200, length_mm=L_TUBE, radius_mm=R_TUBE)
    return a, build_surface(a)


def _mesh(a):
    return trimesh.Trimesh(a.vertices, a.faces, process=False)


def test_closest_point_distance_equals_trimesh_on_icosphere(sphere_pair):
    a, S = sphere_pair
    rng = np.random.default_rng(10)
    P = rng.uniform(-20, 20, (300, 3))
    _, dist_tm, _ = trimesh.proximity.closest_point(_mesh(a), P)
    Q, F, dist = closest_points(S, P)
    np.testing.assert_allclose(dist, dist_tm, atol=1e-9, rtol=0)
    np.testing.assert_allclose(np.linalg.norm(Q - P, axis=1), dist, atol=1e-9)


def test_closest_point_distance_equals_trimesh_on_tube_wall_without_caps(tube_pair):
    a, S = tube_pair
    wall_only = trimesh.Trimesh(a.vertices, a.faces[a.wall_faces], process=False)
    rng = np.random.default_rng(11)
    P = np.column_stack([rng.uniform(-9, 9, (300, 2)), rng.uniform(-5, L_TUBE + 5, 300)])
    _, dist_tm, _ = trimesh.proximity.closest_point(wall_only, P)
    _, F, dist = closest_points(S, P)
    np.testing.assert_allclose(dist, dist_tm, atol=1e-9, rtol=0)
    assert S.wall[F].all()


def test_ray_first_hit_equals_trimesh_first_intersection_on_icosphere(sphere_pair):
    a, S = sphere_pair
    rng = np.random.default_rng(12)
    O = rng.uniform(-6, 6, (200, 3))  # |O| < 10.4 mm: inside the sphere
    D = rng.normal(size=(200, 3))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    intersector = trimesh.ray.ray_triangle.RayMeshIntersector(_mesh(a))
    loc, ray_idx, tri_idx = intersector.intersects_location(O, D, multiple_hits=True)
    T, F, Q = ray_hits(S, O, D)
    for i in range(len(O)):
        mine = ray_idx == i
        t_tm = np.linalg.norm(loc[mine] - O[i], axis=1)
        # all origins are inside the sphere: every ray hits exactly once
        assert F[i] >= 0 and abs(T[i] - t_tm.min()) < 1e-9
        assert F[i] in tri_idx[mine][np.abs(t_tm - t_tm.min()) < 1e-9]
        np.testing.assert_allclose(Q[i], O[i] + T[i] * D[i], atol=1e-12)


def test_contains_matches_analytic_sphere_and_trimesh(sphere_pair):
    a, S = sphere_pair
    rng = np.random.default_rng(13)
    P = rng.uniform(-14, 14, (1500, 3))
    r = np.linalg.norm(P, axis=1)
    inside = contains_points(S, P)
    r_in = 12.0 * 0.98  # the inscribed radius of a 3-times subdivided icosphere exceeds this
    assert inside[r < r_in].all() and not inside[r > 12.0].any()
    between = (r >= r_in) & (r <= 12.0)
    assert between.any()
    np.testing.assert_array_equal(inside[between], _mesh(a).contains(P[between]))


def test_contains_treats_caps_as_surface_and_is_robust_on_edges_and_vertices(tube_pair):
    a, S = tube_pair
    for be in BACKENDS:
        assert be.contains(S, np.array([0.0, 0.0, 0.5]))  # just inside the bottom cap
        assert not be.contains(S, np.array([0.0, 0.0, -0.5]))  # just beyond it
        assert be.contains(S, np.array([0.0, 0.0, L_TUBE - 0.5]))
        assert not be.contains(S, np.array([0.0, 0.0, L_TUBE + 0.5]))
        assert not be.contains(S, np.array([R_TUBE + 0.5, 0.0, 40.0]))
    # points on the tube axis lie in the plane of many edges (the cap fans' spokes, the
    # grid's rings): the answer must not depend on those coincidences
    z = np.linspace(0.25, L_TUBE - 0.25, 157)
    axis = np.column_stack([np.zeros_like(z), np.zeros_like(z), z])
    assert contains_points(S, axis).all()
    assert all(reference.contains(S, p) for p in axis[::10])
    # mesh vertices pushed slightly inwards / outwards along the radius
    v = a.vertices[(a.vertices[:, 2] > 1) & (a.vertices[:, 2] < L_TUBE - 1)]
    radial = np.column_stack([v[:, :2], np.zeros(len(v))]) / R_TUBE
    assert contains_points(S, v - 1e-6 * radial).all()
    assert not contains_points(S, v + 1e-6 * radial).any()


def test_ray_that_reaches_a_cap_has_left_the_anatomy(tube_pair):
    _, S = tube_pair
    o = np.array([1.0, 0.5, 40.0])
    for be in BACKENDS:
        t, f, q = be.ray_first_hit(S, o, np.array([0.0, 0.0, 1.0]), np.inf, -1)
        assert f == -1 and t == np.inf and np.isnan(q).all()
        t, f, q = be.ray_first_hit(S, o, np.array([0.0, 0.0, -1.0]), np.inf, -1)
        assert f == -1 and t == np.inf
        t, f, q = be.ray_first_hit(S, o, np.array([1.0, 0.0, 0.0]), np.inf, -1)
        assert f >= 0 and S.wall[f] and abs(np.hypot(q[0], q[1]) - R_TUBE) < 0.2
        t2, f2, _ = be.ray_first_hit(S, o, np.array([1.0, 0.0, 0.0]), 0.5 * t, -1)
        assert f2 == -1  # t_max shorter than the hit
        # skip_face: a ray launched from a wall point across the lumen does not re-hit its face
        t3, f3, q3 = be.ray_first_hit(S, q, np.array([-1.0, 0.0, 0.0]), np.inf, f)
        assert f3 >= 0 and f3 != f and abs(t3 - (q[0] + np.sqrt(R_TUBE**2 - q[1]**2))) < 0.2


def test_closest_point_ignores_caps(tube_pair):
    _, S = tube_pair
    for be in BACKENDS:
        q, f, d = be.closest_point(S, np.array([0.0, 0.0, 0.3]))  # 0.3 mm from the cap
        assert S.wall[f] and d > 5.0 and abs(np.hypot(q[0], q[1]) - R_TUBE) < 0.2


def test_sampling_is_area_uniform_on_the_wall(tube_pair):
    _, S = tube_pair
    P, F = sample_points(S, 40000, seed=14)
    assert S.wall[F].all()
    # every sample lies on its face
    _, _, dist = closest_points(S, P)
    assert dist.max() < 1e-9
    # uniform along the axis and around it (chi-square, fixed seed)
    z_counts = np.histogram(P[:, 2], bins=20, range=(0, L_TUBE))[0]
    assert stats.chisquare(z_counts).pvalue > 1e-3
    ang_counts = np.histogram(np.arctan2(P[:, 1], P[:, 0]), bins=24, range=(-np.pi, np.pi))[0]
    assert stats.chisquare(ang_counts).pvalue > 1e-3


def test_sampling_picks_faces_in_proportion_to_area_and_uniformly_inside():
    # two triangles of area 1 : 3 (mm^2) and a cap that must never be sampled
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0], [0, 0, 5], [6, 0, 5], [0, 1, 5],
                  [0, 0, 9], [9, 0, 9], [0, 9, 9]], float)
    faces = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8]])
    S = build_surface(Anatomy(vertices=v, faces=faces, cap_faces=[False, False, True]))
    for be in BACKENDS:
        rng = np.random.default_rng(15)
        n = 8000
        counts = np.zeros(3)
        sub = np.zeros(4)  # the four midpoint sub-triangles of face 1, equal areas
        for r in rng.random((n, 3)):
            p, f = be.sample_surface(S, *r)
            counts[f] += 1
            if f == 1:
                x, y = p[0] / 6.0, p[1] / 1.0  # barycentric weights of corners 4 and 5
                sub[0 if x + y < 0.5 else 1 if x > 0.5 else 2 if y > 0.5 else 3] += 1
        assert counts[2] == 0
        assert stats.chisquare(counts[:2], n * np.array([0.25, 0.75])).pvalue > 1e-3
        assert stats.chisquare(sub).pvalue > 1e-3


def _pair(fold_deg: float) -> Anatomy:
    """Face 0 = (a, b, c) in z = 0, face 1 = (b, d, c) across the edge b -> c (edge 1 of
    face 0), folded down by fold_deg about that edge."""
    a, b, c = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]
    mid = np.array([0.5, 0.5, 0.0])
    out = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
    ang = np.radians(fold_deg)
    d = mid + np.sqrt(0.5) * (np.cos(ang) * out - np.sin(ang) * np.array([0.0, 0.0, 1.0]))
    return Anatomy(vertices=np.array([a, b, c, d]), faces=np.array([[0, 1, 2], [1, 3, 2]]))


@pytest.mark.parametrize("fold_deg", [0.0, 60.0])
def test_adjacent_face_toward_crosses_the_edge_the_tangent_points_at(fold_deg):
    S = build_surface(_pair(fold_deg))
    p = np.array([0.2, 0.2, 0.0])
    for be in BACKENDS:
        assert be.adjacent_face_toward(S, 0, p, np.array([1.0, 1.0, 0.0])) == (1, 1)
        assert be.adjacent_face_toward(S, 0, p, np.array([1.0, 0.2, 0.0])) == (1, 1)
        # out of plane components are projected away
        assert be.adjacent_face_toward(S, 0, p, np.array([1.0, 1.0, 5.0])) == (1, 1)
        assert be.adjacent_face_toward(S, 0, p, np.array([0.0, -1.0, 0.0])) == (-1, 0)  # open
        assert be.adjacent_face_toward(S, 0, p, np.array([-1.0, 0.0, 0.0])) == (-1, 2)  # open
        assert be.adjacent_face_toward(S, 0, p, np.array([0.0, 0.0, 1.0])) == (-1, -1)
        # from face 1 back toward face 0 across its edge 2 (c -> b)
        q = S.tri[1].mean(axis=0)
        toward = S.tri[0].mean(axis=0) - q
        assert be.adjacent_face_toward(S, 1, q, toward) == (0, 2)


def test_build_surface_rejects_empty_and_non_finite_meshes():
    with pytest.raises(InputError, match="no faces"):
        build_surface(Anatomy(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), int)))
    v = np.array([[0, 0, 0], [1, 0, 0], [0, np.nan, 0]], float)
    with pytest.raises(InputError, match="face 0 has NaN"):
        build_surface(Anatomy(vertices=v, faces=[[0, 1, 2]]))


def test_median_split_tree_gives_the_same_answers_as_sah_tree(tube_pair):
    a, S = tube_pair
    M = build_surface(a, median_split=True)
    rng = np.random.default_rng(16)
    P = rng.uniform(-8, 8, (200, 3)) + [0, 0, 40]
    D = rng.normal(size=(200, 3))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    for x, y in zip(closest_points(S, P), closest_points(M, P)):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(ray_hits(S, P, D), ray_hits(M, P, D)):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(contains_points(S, P), contains_points(M, P))
