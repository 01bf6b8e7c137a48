"""Surface queries by plain linear scans over all faces: what the paper's planner did.

Same names and signatures as `navigator.geometry.fast` and the same per-triangle
primitives, so the two backends must agree exactly; this one visits every face per query
(O(F)) and exists to cross-check the BVH and to show what the index buys (see
`navigator bench geometry`). Units: mm.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from navigator.geometry._prims import (EDGE_EPS, GRAZE_EPS, INF, PROBES, T_MIN,
                                       closest_on_triangle, exit_edge, pick_face,
                                       point_in_triangle, ray_triangle)


@njit(cache=True)
def sample_surface(S, r1, r2, r3):
    """Area-uniform point on a wall face from r1, r2, r3 in [0, 1): (p (3,) mm, face).

    r1 picks the face by a linear scan of the wall-area cdf; face -1 (p NaN) when the
    surface has no wall area.
    """
    p = np.empty(3)
    f = pick_face(S.cdf, r1, False)
    if f < 0:
        p[:] = np.nan
        return p, -1
    p[0], p[1], p[2] = point_in_triangle(S.tri, f, r2, r3)
    return p, f


@njit(cache=True)
def closest_point(S, p):
    """Nearest point on a WALL face to p (3,) mm: (q (3,) mm, face, dist mm)."""
    tri, wall = S.tri, S.wall  # locals: one reference count, not one per access
    px, py, pz = p[0], p[1], p[2]
    best_d2 = INF
    best_f = -1
    qx = qy = qz = np.nan
    for f in range(tri.shape[0]):
        if not wall[f]:
            continue
        x, y, z, d2 = closest_on_triangle(tri, f, px, py, pz)
        if d2 < best_d2:
            best_d2, best_f, qx, qy, qz = d2, f, x, y, z
    q = np.empty(3)
    q[0], q[1], q[2] = qx, qy, qz
    return q, best_f, math.sqrt(best_d2)


@njit(cache=True)
def _first_hit(S, ox, oy, oz, dx, dy, dz, t_min, t_max, skip_face):
    """Nearest face hit with t_min < t <= t_max, any face kind: (t, face, u, v)."""
    tri = S.tri
    best_t = INF
    best_f = -1
    best_u = best_v = 0.0
    for f in range(tri.shape[0]):
        if f == skip_face:
            continue
        th, u, v = ray_triangle(tri, f, ox, oy, oz, dx, dy, dz)
        if th > t_min and th <= t_max and th < best_t:
            best_t, best_f, best_u, best_v = th, f, u, v
    return best_t, best_f, best_u, best_v


@njit(cache=True)
def ray_first_hit(S, origin, direction, t_max, skip_face):
    """First wall hit of origin + t direction (unit), 1e-9 < t <= t_max mm: (t, face, q (3,)).

    skip_face (-1: none) is ignored. No hit, or a first hit on a cap: t inf, face -1, q NaN.
    """
    t, f, u, v = _first_hit(S, origin[0], origin[1], origin[2], direction[0], direction[1],
                            direction[2], T_MIN, t_max, skip_face)
    q = np.empty(3)
    if f < 0 or not S.wall[f]:
        q[:] = np.nan
        return INF, -1, q
    for a in range(3):
        q[a] = origin[a] + t * direction[a]
    return t, f, q


@njit(cache=True)
def contains(S, p):
    """True when p (3,) mm is inside the closed lumen (walls and caps) or on its surface.

    Same probe rule as `fast.contains`: the sign of the first hit face's normal along a
    fixed probe direction, the next direction when a probe hits an edge or grazes.
    """
    inside = False
    for j in range(PROBES.shape[0]):
        dx, dy, dz = PROBES[j, 0], PROBES[j, 1], PROBES[j, 2]
        t, f, u, v = _first_hit(S, p[0], p[1], p[2], dx, dy, dz, -T_MIN, INF, -1)
        if f < 0:
            return False
        if t <= T_MIN:
            return True
        cos = dx * S.normals[f, 0] + dy * S.normals[f, 1] + dz * S.normals[f, 2]
        inside = cos > 0.0
        if min(u, v, 1.0 - u - v) > EDGE_EPS and abs(cos) > GRAZE_EPS:
            return inside
    return inside


@njit(cache=True)
def adjacent_face_toward(S, face, p, u):
    """Face across the edge k of `face` through which the in-plane ray p + s u leaves it.

    The neighbour is found by scanning all faces for the one sharing that edge's two
    corners (the adjacency array is not used). Returns (adj, k); adj -1 when the edge is
    open; (-1, -1) when u is normal to the face or face is not a face id.
    """
    if face < 0 or face >= S.tri.shape[0]:
        return -1, -1
    k = exit_edge(S.tri, face, S.normals, p, u)
    if k < 0:
        return -1, -1
    tri = S.tri
    k1 = (k + 1) % 3
    ax, ay, az = tri[face, k, 0], tri[face, k, 1], tri[face, k, 2]
    bx, by, bz = tri[face, k1, 0], tri[face, k1, 1], tri[face, k1, 2]
    for g in range(tri.shape[0]):
        if g == face:
            continue
        for j in range(3):
            j1 = (j + 1) % 3
            at_a = tri[g, j, 0] == ax and tri[g, j, 1] == ay and tri[g, j, 2] == az
            at_b = tri[g, j, 0] == bx and tri[g, j, 1] == by and tri[g, j, 2] == bz
            to_a = tri[g, j1, 0] == ax and tri[g, j1, 1] == ay and tri[g, j1, 2] == az
            to_b = tri[g, j1, 0] == bx and tri[g, j1, 1] == by and tri[g, j1, 2] == bz
            if (at_b and to_a) or (at_a and to_b):
                return g, k
    return -1, k
