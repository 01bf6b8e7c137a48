"""The fast (BVH) and reference (linear scan) kernels agree, and both work from @njit code."""

import numpy as np
import pytest
from numba import njit

from navigator.geometry import (build_surface, closest_points, contains_points, fast, ray_hits,
                                reference, sample_points)
from navigator.geometry.meshes import capped_tube, icosphere

TOL = 1e-9  # mm


@pytest.fixture(scope="module")
def tube():
    return build_surface(capped_tube(1200, length_mm=80.0, radius_mm=6.0))


@pytest.fixture(scope="module")
def sphere():
    return build_surface(icosphere(3, radius_mm=12.0))


def _surfaces(tube, sphere):
    return {"tube": tube, "sphere": sphere}


@njit
def _call_every_kernel(S, backend_fast, p, d, r):
    """A tiny compiled caller, as the planner's RRT loop calls the kernels."""
    if backend_fast:
        s, sf = fast.sample_surface(S, r[0], r[1], r[2])
        q, qf, dist = fast.closest_point(S, p)
        t, hf, h = fast.ray_first_hit(S, p, d, np.inf, -1)
        inside = fast.contains(S, p)
        adj, k = fast.adjacent_face_toward(S, qf, q, d)
    else:
        s, sf = reference.sample_surface(S, r[0], r[1], r[2])
        q, qf, dist = reference.closest_point(S, p)
        t, hf, h = reference.ray_first_hit(S, p, d, np.inf, -1)
        inside = reference.contains(S, p)
        adj, k = reference.adjacent_face_toward(S, qf, q, d)
    return s, sf, q, qf, dist, t, hf, h, inside, adj, k


def test_every_kernel_is_callable_from_njit_code_with_the_surface(tube):
    p = np.array([1.0, -2.0, 40.0])
    d = np.array([0.6, 0.8, 0.0])
    r = np.array([0.3, 0.6, 0.2])
    got_fast = _call_every_kernel(tube, True, p, d, r)
    got_ref = _call_every_kernel(tube, False, p, d, r)
    s, sf, q, qf, dist, t, hf, h, inside, adj, k = got_fast
    assert sf >= 0 and tube.wall[sf]
    assert qf >= 0 and abs(np.hypot(q[0], q[1]) - 6.0) < 0.2
    assert inside
    assert hf >= 0 and t > 0 and np.allclose(h, p + t * d)
    assert 0 <= k < 3 and adj == tube.adjacency[qf, k]
    for a, b in zip(got_fast, got_ref):
        np.testing.assert_allclose(a, b, atol=TOL, rtol=0)


def _random_points(S, n, rng, margin=3.0):
    lo, hi = S.bounds
    lo, hi = lo - margin, hi + margin
    return lo + (hi - lo) * rng.random((n, 3))


@pytest.mark.parametrize("name", ["tube", "sphere"])
def test_closest_point_fast_matches_linear_scan_on_random_points(tube, sphere, name):
    S = _surfaces(tube, sphere)[name]
    rng = np.random.default_rng(1)
    P = _random_points(S, 400, rng)
    P[:100] = sample_points(S, 100, rng)[0]  # on the surface too
    for p in P:
        qf, ff, df = fast.closest_point(S, p)
        qr, fr, dr = reference.closest_point(S, p)
        assert abs(df - dr) <= TOL
        np.testing.assert_allclose(qf, qr, atol=TOL, rtol=0)
        assert ff == fr and S.wall[ff]


@pytest.mark.parametrize("name", ["tube", "sphere"])
def test_ray_first_hit_fast_matches_linear_scan_on_random_rays(tube, sphere, name):
    S = _surfaces(tube, sphere)[name]
    rng = np.random.default_rng(2)
    O = _random_points(S, 300, rng, margin=-1.0)
    Ps, Fs = sample_points(S, 100, rng)
    D = rng.normal(size=(400, 3))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    origins = np.vstack([O, Ps])
    skips = np.concatenate([np.full(300, -1), Fs])
    t_maxes = np.where(rng.random(400) < 0.3, rng.uniform(1.0, 10.0, 400), np.inf)
    n_hits = 0
    for o, d, skip, tm in zip(origins, D, skips, t_maxes):
        tf, ff, qf = fast.ray_first_hit(S, o, d, tm, skip)
        tr, fr, qr = reference.ray_first_hit(S, o, d, tm, skip)
        assert ff == fr
        if ff >= 0:
            n_hits += 1
            assert abs(tf - tr) <= TOL and tf <= tm and ff != skip
            np.testing.assert_allclose(qf, qr, atol=TOL, rtol=0)
        else:
            assert tf == np.inf and tr == np.inf
    assert n_hits > 100


@pytest.mark.parametrize("name", ["tube", "sphere"])
def test_contains_fast_matches_linear_scan_on_random_points(tube, sphere, name):
    S = _surfaces(tube, sphere)[name]
    rng = np.random.default_rng(3)
    P = _random_points(S, 600, rng)
    got_f = np.array([fast.contains(S, p) for p in P])
    got_r = np.array([reference.contains(S, p) for p in P])
    np.testing.assert_array_equal(got_f, got_r)
    assert 0.1 < got_f.mean() < 0.9  # both kinds of answer are exercised


@pytest.mark.parametrize("name", ["tube", "sphere"])
def test_sample_surface_fast_and_reference_use_the_same_cdf(tube, sphere, name):
    S = _surfaces(tube, sphere)[name]
    rng = np.random.default_rng(4)
    R = rng.random((500, 3))
    R[0] = [0.0, 0.0, 0.0]
    R[1] = [np.nextafter(1.0, 0.0), 0.999, 0.999]
    for r in R:
        pf, ff = fast.sample_surface(S, *r)
        pr, fr = reference.sample_surface(S, *r)
        assert ff == fr and S.wall[ff]
        np.testing.assert_allclose(pf, pr, atol=TOL, rtol=0)


@pytest.mark.parametrize("name", ["tube", "sphere"])
def test_adjacent_face_toward_fast_matches_edge_scan(tube, sphere, name):
    S = _surfaces(tube, sphere)[name]
    rng = np.random.default_rng(5)
    P, F = sample_points(S, 300, rng)
    U = rng.normal(size=(300, 3))
    for p, f, u in zip(P, F, U):
        assert fast.adjacent_face_toward(S, f, p, u) == reference.adjacent_face_toward(S, f, p, u)


def test_batch_wrappers_equal_single_queries(tube):
    rng = np.random.default_rng(6)
    P = _random_points(tube, 50, rng)
    D = rng.normal(size=(50, 3))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    Q, F, dist = closest_points(tube, P)
    T, H, X = ray_hits(tube, P, D)
    inside = contains_points(tube, P)
    S1, SF = sample_points(tube, 50, seed=7)
    S2, SF2 = sample_points(tube, 50, seed=7)
    np.testing.assert_array_equal(S1, S2)
    R = np.random.default_rng(7).random((50, 3))
    for i in range(50):
        q, f, d = fast.closest_point(tube, P[i])
        assert f == F[i] and d == dist[i] and np.array_equal(q, Q[i])
        t, h, x = fast.ray_first_hit(tube, P[i], D[i], np.inf, -1)
        assert h == H[i] and (t == T[i])
        assert inside[i] == fast.contains(tube, P[i])
        s, sf = fast.sample_surface(tube, *R[i])
        assert sf == SF[i] and np.array_equal(s, S1[i])


def test_batch_wrappers_reject_wrong_shapes(tube):
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        closest_points(tube, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="same shape"):
        ray_hits(tube, np.zeros((4, 3)), np.ones((3, 3)))


def test_degenerate_faces_do_not_break_either_backend():
    a = capped_tube(300, length_mm=40.0, radius_mm=5.0)
    v = a.vertices
    # zero-area slivers: repeated corners and collinear corners, all on the wall
    col = np.nonzero(np.isclose(v[:, 0], v[0, 0]) & np.isclose(v[:, 1], v[0, 1]))[0][:3]
    extra = np.array([[0, 0, 1], [0, 1, 1], col, [7, 7, 7]])
    from navigator.anatomy.model import Anatomy

    b = Anatomy(vertices=v, faces=np.vstack([a.faces, extra]),
                cap_faces=np.concatenate([a.cap_faces, np.zeros(len(extra), bool)]))
    S = build_surface(b)
    assert (S.area[-len(extra):] == 0).all()
    rng = np.random.default_rng(8)
    P = rng.uniform(-7, 7, (200, 3)) + [0, 0, 20]
    D = rng.normal(size=(200, 3))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    for p, d in zip(P, D):
        qf, ff, df = fast.closest_point(S, p)
        qr, fr, dr = reference.closest_point(S, p)
        assert ff == fr and abs(df - dr) <= TOL and np.isfinite(df)
        assert fast.ray_first_hit(S, p, d, np.inf, -1)[1] == reference.ray_first_hit(
            S, p, d, np.inf, -1)[1]
        inside = fast.contains(S, p)
        assert inside == reference.contains(S, p)
        r = np.hypot(p[0], p[1])
        if abs(r - 5.0) > 0.5 and abs(p[2] - 20.0) < 19.5:
            assert inside == (r < 5.0)
    _, F = sample_points(S, 2000, seed=9)
    assert (F < len(a.faces)).all()  # zero-area faces are never sampled
