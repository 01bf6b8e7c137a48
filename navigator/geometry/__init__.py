"""Compiled surface geometry: a `Surface` of flat arrays with a BVH and two kernel backends.

- `surface.build_surface(anatomy) -> Surface`
- `fast` (BVH) and `reference` (linear scans, as in the paper): identical @njit kernels
  `sample_surface`, `closest_point`, `ray_first_hit`, `contains`, `adjacent_face_toward`,
  one query per call, callable from other @njit code.
- Batch numpy wrappers below (fast backend) for stages that query many points at once.
Units: mm.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from navigator.geometry import fast, reference
from navigator.geometry.surface import Surface, build_surface

__all__ = ["Surface", "build_surface", "fast", "reference", "closest_points", "ray_hits",
           "contains_points", "sample_points"]


def _points(name: str, a) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    if a.ndim == 1 and a.shape == (3,):
        a = a[None]
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    return a


def closest_points(S: Surface, P) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest wall points to P (N,3) mm: (Q (N,3) mm, faces (N,) int64, dist (N,) mm)."""
    P = _points("P", P)
    return _closest_points(S, P)


def ray_hits(S: Surface, O, D, t_max=np.inf, skip_faces=None):
    """First wall hits of rays O + t D (N,3 each, D unit): (t (N,), faces (N,), Q (N,3)).

    t_max scalar or (N,) mm; skip_faces (N,) int or None. No hit or a cap hit: face -1,
    t inf, Q NaN (see `fast.ray_first_hit`).
    """
    O = _points("O", O)
    D = _points("D", D)
    if O.shape != D.shape:
        raise ValueError(f"O and D must have the same shape, got {O.shape} and {D.shape}")
    n = len(O)
    tm = np.broadcast_to(np.asarray(t_max, dtype=np.float64), (n,)).copy()
    skip = (np.full(n, -1, np.int64) if skip_faces is None
            else np.broadcast_to(np.asarray(skip_faces, dtype=np.int64), (n,)).copy())
    return _ray_hits(S, O, D, tm, skip)


def contains_points(S: Surface, P) -> np.ndarray:
    """(N,) bool: P (N,3) mm inside the lumen (or on its surface)."""
    P = _points("P", P)
    return _contains_points(S, P)


def sample_points(S: Surface, n: int, seed: int | np.random.Generator | None = 0):
    """n area-uniform points on the wall: (P (n,3) mm, faces (n,) int64)."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    R = rng.random((int(n), 3))
    return _sample_points(S, R)


@njit(cache=True)
def _closest_points(S, P):
    n = P.shape[0]
    Q = np.empty((n, 3))
    F = np.empty(n, np.int64)
    dist = np.empty(n)
    for i in range(n):
        q, f, d = fast.closest_point(S, P[i])
        Q[i] = q
        F[i] = f
        dist[i] = d
    return Q, F, dist


@njit(cache=True)
def _ray_hits(S, O, D, t_max, skip):
    n = O.shape[0]
    T = np.empty(n)
    F = np.empty(n, np.int64)
    Q = np.empty((n, 3))
    for i in range(n):
        t, f, q = fast.ray_first_hit(S, O[i], D[i], t_max[i], skip[i])
        T[i] = t
        F[i] = f
        Q[i] = q
    return T, F, Q


@njit(cache=True)
def _contains_points(S, P):
    n = P.shape[0]
    out = np.empty(n, np.bool_)
    for i in range(n):
        out[i] = fast.contains(S, P[i])
    return out


@njit(cache=True)
def _sample_points(S, R):
    n = R.shape[0]
    P = np.empty((n, 3))
    F = np.empty(n, np.int64)
    for i in range(n):
        p, f = fast.sample_surface(S, R[i, 0], R[i, 1], R[i, 2])
        P[i] = p
        F[i] = f
    return P, F
