"""Surface queries through the BVH of a `Surface`: one query per call, @njit, no heap
allocation except the returned (3,) point.

Same names and signatures as `navigator.geometry.reference` (the linear-scan backend);
both call the same per-triangle primitives, so their answers agree bit for bit. Ties
(equal distance or ray parameter on a shared edge or vertex) go to the lowest face id.
Units: mm. Call from Python or from inside other @njit code: `fast.closest_point(S, p)`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from navigator.geometry._prims import (EDGE_EPS, GRAZE_EPS, INF, PROBES, T_MIN, box_dist2,
                                       closest_on_triangle, exit_edge, inv_dir, pick_face,
                                       point_in_triangle, ray_box, ray_triangle, stack_f8,
                                       stack_i8)


@njit(cache=True)
def sample_surface(S, r1, r2, r3):
    """Area-uniform point on a wall face from r1, r2, r3 in [0, 1): (p (3,) mm, face).

    r1 picks the face through the wall-area cdf (bisection), r2, r3 the point in it.
    face is -1 (p NaN) when the surface has no wall area.
    """
    p = np.empty(3)
    f = pick_face(S.cdf, r1, True)
    if f < 0:
        p[:] = np.nan
        return p, -1
    p[0], p[1], p[2] = point_in_triangle(S.tri, f, r2, r3)
    return p, f


@njit(cache=True)
def closest_point(S, p):
    """Nearest point on a WALL face to p (3,) mm: (q (3,) mm, face, dist mm).

    face is -1 (q NaN, dist inf) when the surface has no wall face.
    """
    tri, wall, order, ref, box = S.leaf_tri, S.leaf_wall, S.order, S.node_ref, S.node_wbox
    px, py, pz = p[0], p[1], p[2]
    best_d2 = INF
    best_f = -1
    qx = qy = qz = np.nan
    stack = stack_i8()
    dist = stack_f8()
    sp = 0
    d0 = box_dist2(box, 0, px, py, pz)
    if d0 < INF:
        stack[0] = 0
        dist[0] = d0
        sp = 1
    while sp > 0:
        sp -= 1
        if dist[sp] > best_d2:
            continue
        k = stack[sp]
        c = ref[k, 0]
        n = ref[k, 1]
        if n > 0:  # leaf: slots c .. c + n - 1
            for i in range(c, c + n):
                if not wall[i]:
                    continue
                f = order[i]
                x, y, z, d2 = closest_on_triangle(tri, i, px, py, pz)
                if d2 < best_d2 or (d2 == best_d2 and f < best_f):
                    best_d2, best_f, qx, qy, qz = d2, f, x, y, z
        else:
            da = box_dist2(box, c, px, py, pz)
            db = box_dist2(box, c + 1, px, py, pz)
            if da > db:  # visit the nearer child first: push it last
                da, db = db, da
                near, far = c + 1, c
            else:
                near, far = c, c + 1
            if db <= best_d2:
                stack[sp] = far
                dist[sp] = db
                sp += 1
            if da <= best_d2:
                stack[sp] = near
                dist[sp] = da
                sp += 1
    q = np.empty(3)
    q[0], q[1], q[2] = qx, qy, qz
    return q, best_f, math.sqrt(best_d2)


@njit(cache=True)
def _first_hit(S, ox, oy, oz, dx, dy, dz, t_min, t_max, skip_face):
    """Nearest face hit with t_min < t <= t_max, any face kind: (t, face, u, v)."""
    tri, order, ref, box = S.leaf_tri, S.order, S.node_ref, S.node_box
    ix, iy, iz = inv_dir(dx), inv_dir(dy), inv_dir(dz)
    best_t = t_max
    best_f = -1
    best_u = best_v = 0.0
    stack = stack_i8()
    tent = stack_f8()
    sp = 0
    t0 = ray_box(box, 0, ox, oy, oz, ix, iy, iz, best_t)
    if t0 < INF:
        stack[0] = 0
        tent[0] = t0
        sp = 1
    while sp > 0:
        sp -= 1
        if tent[sp] > best_t:
            continue
        k = stack[sp]
        c = ref[k, 0]
        n = ref[k, 1]
        if n > 0:  # leaf: slots c .. c + n - 1
            for i in range(c, c + n):
                f = order[i]
                if f == skip_face:
                    continue
                th, u, v = ray_triangle(tri, i, ox, oy, oz, dx, dy, dz)
                if th > t_min and th <= t_max and th < INF:
                    if th < best_t or (th == best_t and (best_f < 0 or f < best_f)):
                        best_t, best_f, best_u, best_v = th, f, u, v
        else:
            ta = ray_box(box, c, ox, oy, oz, ix, iy, iz, best_t)
            tb = ray_box(box, c + 1, ox, oy, oz, ix, iy, iz, best_t)
            if ta > tb:
                ta, tb = tb, ta
                near, far = c + 1, c
            else:
                near, far = c, c + 1
            if tb < INF:
                stack[sp] = far
                tent[sp] = tb
                sp += 1
            if ta < INF:
                stack[sp] = near
                tent[sp] = ta
                sp += 1
    if best_f < 0:
        best_t = INF
    return best_t, best_f, best_u, best_v


@njit(cache=True)
def ray_first_hit(S, origin, direction, t_max, skip_face):
    """First wall hit of origin + t direction (unit), 1e-9 < t <= t_max mm: (t, face, q (3,)).

    skip_face (-1: none) is ignored. No hit, or a first hit on a cap (the ray left the
    anatomy): t inf, face -1, q NaN.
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

    The first face a probe ray from p hits is entered from inside iff the ray leaves
    through it along its outward normal; a probe hitting an edge, a vertex or grazing a
    face is replaced by the next fixed direction.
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

    p (3,) mm on the face, u (3,) a direction (projected onto the face plane). Returns
    (adj, k); adj -1 when that edge is open; (-1, -1) when u is normal to the face or
    `face` is not a face id.
    """
    if face < 0 or face >= S.tri.shape[0]:
        return -1, -1
    k = exit_edge(S.tri, face, S.normals, p, u)
    if k < 0:
        return -1, -1
    return S.adjacency[face, k], k
