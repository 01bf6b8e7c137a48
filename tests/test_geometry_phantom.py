"""Geometry kernels on the built-in classic phantom (branches, ostia, caps)."""

import numpy as np
import pytest

from navigator.anatomy.phantoms import build_phantom
from navigator.geometry import (build_surface, closest_points, contains_points, fast, reference,
                                sample_points)

TOL = 1e-9


@pytest.fixture(scope="module")
def classic():
    a = build_phantom("classic", faces=1000)
    return a, build_surface(a)


def test_fast_and_reference_agree_on_the_classic_phantom(classic):
    _, S = classic
    rng = np.random.default_rng(20)
    lo, hi = S.bounds
    P = lo + (hi - lo) * rng.random((150, 3))
    D = rng.normal(size=(150, 3))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    for p, d in zip(P, D):
        qf, ff, df = fast.closest_point(S, p)
        qr, fr, dr = reference.closest_point(S, p)
        assert ff == fr and abs(df - dr) <= TOL
        tf, hf, _ = fast.ray_first_hit(S, p, d, np.inf, -1)
        tr, hr, _ = reference.ray_first_hit(S, p, d, np.inf, -1)
        assert hf == hr and (hf < 0 or abs(tf - tr) <= TOL)
        assert fast.contains(S, p) == reference.contains(S, p)
        assert (fast.adjacent_face_toward(S, ff, qf, d)
                == reference.adjacent_face_toward(S, fr, qr, d))


def test_phantom_branch_landmarks_lie_inside_the_lumen_away_from_the_wall(classic):
    a, S = classic
    # ascending/descending_aorta mark cap centres: on the surface, not inside it
    inner = [k for k in a.landmarks if k not in ("ascending_aorta", "descending_aorta")]
    assert "LCCA" in inner and "start" in inner
    pts = np.vstack([a.landmarks[k] for k in inner])
    assert contains_points(S, pts).all()
    _, _, dist = closest_points(S, pts)
    assert (dist > 0.5).all()


def test_contains_agrees_with_trimesh_on_the_classic_phantom(classic):
    import trimesh

    a, S = classic
    rng = np.random.default_rng(21)
    lo, hi = S.bounds
    P = lo + (hi - lo) * rng.random((3000, 3))
    # and points on both sides of the wall, 0.05 mm away from it
    Q, F = sample_points(S, 1000, rng)
    P = np.vstack([P, Q + 0.05 * S.normals[F], Q - 0.05 * S.normals[F]])
    mesh = trimesh.Trimesh(a.vertices, a.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent, "phantom is not watertight"
    inside = contains_points(S, P)
    truth = mesh.contains(P)
    np.testing.assert_array_equal(inside, truth)
    assert not inside[3000:4000].any() and inside[4000:].all()
