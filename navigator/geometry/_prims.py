"""Per-triangle and per-box primitives shared by the `fast` and `reference` backends.

Both backends call exactly these functions, so a query answered by both gives bit-identical
numbers; only the set of triangles visited differs. All inputs are scalars or rows of the
Surface arrays (mm); nothing here allocates.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

INF = np.inf
T_MIN = 1e-9  # mm: ray hits closer than this to the origin are ignored (contract)
STACK = 256  # traversal stack depth; build_surface guarantees the tree is shallower

# Fixed, generic probe directions for `contains` (no axis-aligned or symmetric ones, so a
# probe rarely runs along a mesh edge); the next is tried when a probe grazes an edge.
_D = np.array([[0.5434, 0.6511, 0.5297], [-0.6113, 0.3178, 0.7249], [0.2717, -0.8329, 0.4822],
               [-0.4436, -0.5121, -0.7355], [0.8562, -0.2133, -0.4706],
               [-0.1917, 0.9034, -0.3835], [0.7071, 0.0913, 0.7011]])
PROBES = _D / np.sqrt((_D * _D).sum(axis=1))[:, None]
EDGE_EPS = 1e-9  # barycentric margin under which a probe hit counts as on an edge
GRAZE_EPS = 1e-9  # |cos| between probe and face normal under which a probe grazes


@intrinsic
def _alloca_i8(typingctx, size):
    """A stack (not heap) buffer of `size` int64 that lives until the function returns."""
    if not isinstance(size, types.IntegerLiteral):
        return None
    n = size.literal_value

    def codegen(context, builder, sig, args):
        return cgutils.alloca_once(builder, context.get_value_type(types.int64), size=n)

    return types.CPointer(types.int64)(size), codegen


@intrinsic
def _alloca_f8(typingctx, size):
    """A stack buffer of `size` float64 that lives until the function returns."""
    if not isinstance(size, types.IntegerLiteral):
        return None
    n = size.literal_value

    def codegen(context, builder, sig, args):
        return cgutils.alloca_once(builder, context.get_value_type(types.float64), size=n)

    return types.CPointer(types.float64)(size), codegen


@njit(cache=True, inline="always")
def stack_i8():
    """(STACK,) int64 scratch on the machine stack: zero heap allocation per query."""
    return numba.carray(_alloca_i8(256), 256)


@njit(cache=True, inline="always")
def stack_f8():
    """(STACK,) float64 scratch on the machine stack."""
    return numba.carray(_alloca_f8(256), 256)


@njit(cache=True)
def closest_on_segment(px, py, pz, ax, ay, az, bx, by, bz):
    """Closest point on segment ab to p: (qx, qy, qz, d2)."""
    ex, ey, ez = bx - ax, by - ay, bz - az
    ee = ex * ex + ey * ey + ez * ez
    s = 0.0
    if ee > 0.0:
        s = ((px - ax) * ex + (py - ay) * ey + (pz - az) * ez) / ee
        s = min(max(s, 0.0), 1.0)
    qx, qy, qz = ax + s * ex, ay + s * ey, az + s * ez
    dx, dy, dz = px - qx, py - qy, pz - qz
    return qx, qy, qz, dx * dx + dy * dy + dz * dz


@njit(cache=True)
def closest_on_triangle(tri, f, px, py, pz):
    """Closest point on triangle tri[f] (3,3) to p (Ericson, Real-Time Collision Det. 5.1.5).

    Returns (qx, qy, qz, d2) with d2 the squared distance in mm^2; degenerate triangles
    fall back to their edges.
    """
    ax, ay, az = tri[f, 0, 0], tri[f, 0, 1], tri[f, 0, 2]
    bx, by, bz = tri[f, 1, 0], tri[f, 1, 1], tri[f, 1, 2]
    cx, cy, cz = tri[f, 2, 0], tri[f, 2, 1], tri[f, 2, 2]
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:  # vertex region a
        return ax, ay, az, apx * apx + apy * apy + apz * apz
    bpx, bpy, bpz = px - bx, py - by, pz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:  # vertex region b
        return bx, by, bz, bpx * bpx + bpy * bpy + bpz * bpz
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0 and d1 - d3 > 0.0:  # edge region ab
        v = d1 / (d1 - d3)
        qx, qy, qz = ax + v * abx, ay + v * aby, az + v * abz
    else:
        cpx, cpy, cpz = px - cx, py - cy, pz - cz
        d5 = abx * cpx + aby * cpy + abz * cpz
        d6 = acx * cpx + acy * cpy + acz * cpz
        if d6 >= 0.0 and d5 <= d6:  # vertex region c
            return cx, cy, cz, cpx * cpx + cpy * cpy + cpz * cpz
        vb = d5 * d2 - d1 * d6
        va = d3 * d6 - d5 * d4
        if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0 and d2 - d6 > 0.0:  # edge region ac
            w = d2 / (d2 - d6)
            qx, qy, qz = ax + w * acx, ay + w * acy, az + w * acz
        elif va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0 and (d4 - d3) + (d5 - d6) > 0.0:
            w = (d4 - d3) / ((d4 - d3) + (d5 - d6))  # edge region bc
            qx, qy, qz = bx + w * (cx - bx), by + w * (cy - by), bz + w * (cz - bz)
        elif va + vb + vc > 0.0:  # interior
            denom = 1.0 / (va + vb + vc)
            v = vb * denom
            w = vc * denom
            qx = ax + abx * v + acx * w
            qy = ay + aby * v + acy * w
            qz = az + abz * v + acz * w
        else:  # degenerate (zero-area) triangle: nearest of its three edges
            qx, qy, qz, e2 = closest_on_segment(px, py, pz, ax, ay, az, bx, by, bz)
            rx, ry, rz, f2 = closest_on_segment(px, py, pz, bx, by, bz, cx, cy, cz)
            if f2 < e2:
                qx, qy, qz, e2 = rx, ry, rz, f2
            rx, ry, rz, f2 = closest_on_segment(px, py, pz, cx, cy, cz, ax, ay, az)
            if f2 < e2:
                qx, qy, qz = rx, ry, rz
    dx, dy, dz = px - qx, py - qy, pz - qz
    return qx, qy, qz, dx * dx + dy * dy + dz * dz


@njit(cache=True)
def ray_triangle(tri, f, ox, oy, oz, dx, dy, dz):
    """Moller-Trumbore ray/triangle tri[f]: (t_hit, u, v); t_hit = inf when the ray misses.

    u, v are the barycentric weights of corners 1 and 2; the hit point is o + t_hit d.
    Hits behind the origin are returned too (negative t_hit) so callers choose the range.
    """
    ax, ay, az = tri[f, 0, 0], tri[f, 0, 1], tri[f, 0, 2]
    e1x, e1y, e1z = tri[f, 1, 0] - ax, tri[f, 1, 1] - ay, tri[f, 1, 2] - az
    e2x, e2y, e2z = tri[f, 2, 0] - ax, tri[f, 2, 1] - ay, tri[f, 2, 2] - az
    px = dy * e2z - dz * e2y
    py = dz * e2x - dx * e2z
    pz = dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    if det == 0.0 or not math.isfinite(det):
        return INF, 0.0, 0.0
    inv = 1.0 / det
    sx, sy, sz = ox - ax, oy - ay, oz - az
    u = (sx * px + sy * py + sz * pz) * inv
    if u < 0.0 or u > 1.0:
        return INF, u, 0.0
    qx = sy * e1z - sz * e1y
    qy = sz * e1x - sx * e1z
    qz = sx * e1y - sy * e1x
    v = (dx * qx + dy * qy + dz * qz) * inv
    if v < 0.0 or u + v > 1.0:
        return INF, u, v
    th = (e2x * qx + e2y * qy + e2z * qz) * inv
    return th, u, v


@njit(cache=True)
def box_dist2(box, k, px, py, pz):
    """Squared distance (mm^2) from p to box k (box (N, 6) lo, hi); inf for an empty box."""
    if box[k, 0] > box[k, 3]:
        return INF
    d2 = 0.0
    d = max(box[k, 0] - px, 0.0, px - box[k, 3])
    d2 += d * d
    d = max(box[k, 1] - py, 0.0, py - box[k, 4])
    d2 += d * d
    d = max(box[k, 2] - pz, 0.0, pz - box[k, 5])
    d2 += d * d
    return d2


@njit(cache=True)
def inv_dir(d):
    """Reciprocal of a direction component, finite for d == 0 (keeps slab tests NaN-free)."""
    if d == 0.0:
        return 1e300
    return 1.0 / d


@njit(cache=True)
def ray_box(box, k, ox, oy, oz, ix, iy, iz, t_max):
    """Slab test of ray o + t d (ix.. = 1/d) against box k: entry t >= 0, or inf if missed."""
    t0 = (box[k, 0] - ox) * ix
    t1 = (box[k, 3] - ox) * ix
    tn = min(t0, t1)
    tf = max(t0, t1)
    t0 = (box[k, 1] - oy) * iy
    t1 = (box[k, 4] - oy) * iy
    tn = max(tn, min(t0, t1))
    tf = min(tf, max(t0, t1))
    t0 = (box[k, 2] - oz) * iz
    t1 = (box[k, 5] - oz) * iz
    tn = max(tn, min(t0, t1))
    tf = min(tf, max(t0, t1))
    tn = max(tn, 0.0)
    if tn > tf or tn > t_max:
        return INF
    return tn


@njit(cache=True)
def point_in_triangle(tri, f, r2, r3):
    """Area-uniform point of triangle tri[f] from r2, r3 in [0, 1) (Osada et al. 2002, eq. 1)."""
    s = math.sqrt(r2)
    wa = 1.0 - s
    wb = s * (1.0 - r3)
    wc = s * r3
    return (wa * tri[f, 0, 0] + wb * tri[f, 1, 0] + wc * tri[f, 2, 0],
            wa * tri[f, 0, 1] + wb * tri[f, 1, 1] + wc * tri[f, 2, 1],
            wa * tri[f, 0, 2] + wb * tri[f, 1, 2] + wc * tri[f, 2, 2])


@njit(cache=True)
def exit_edge(tri, f, n, p, u):
    """Edge k (0..2, corner k -> k+1) through which p + s u leaves triangle tri[f].

    u is projected onto the plane of normal n[f] (unit, out of the lumen, corners wound
    counter-clockwise about it). Returns -1 if u has no in-plane component.
    """
    un = u[0] * n[f, 0] + u[1] * n[f, 1] + u[2] * n[f, 2]
    ux, uy, uz = u[0] - un * n[f, 0], u[1] - un * n[f, 1], u[2] - un * n[f, 2]
    if ux * ux + uy * uy + uz * uz <= 1e-24 * (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]) or (
            ux == 0.0 and uy == 0.0 and uz == 0.0):
        return -1
    best_k = -1
    best_s = INF
    best_rate = -INF
    for k in range(3):
        k1 = (k + 1) % 3
        ex = tri[f, k1, 0] - tri[f, k, 0]
        ey = tri[f, k1, 1] - tri[f, k, 1]
        ez = tri[f, k1, 2] - tri[f, k, 2]
        # outward in-plane edge normal m = e x n
        mx = ey * n[f, 2] - ez * n[f, 1]
        my = ez * n[f, 0] - ex * n[f, 2]
        mz = ex * n[f, 1] - ey * n[f, 0]
        rate = ux * mx + uy * my + uz * mz
        if rate <= 0.0:
            continue
        gap = ((tri[f, k, 0] - p[0]) * mx + (tri[f, k, 1] - p[1]) * my
               + (tri[f, k, 2] - p[2]) * mz)
        s = gap / rate
        if s < best_s or (s == best_s and rate > best_rate):
            best_s = s
            best_rate = rate
            best_k = k
    return best_k


@njit(cache=True)
def search_cdf_linear(cdf, x):
    """First face f with cdf[f] > x by a linear scan (the reference backend)."""
    for f in range(len(cdf)):
        if cdf[f] > x:
            return f
    return -1


@njit(cache=True)
def search_cdf_binary(cdf, x):
    """First face f with cdf[f] > x by bisection (same answer as the linear scan)."""
    lo = 0
    hi = len(cdf)
    while lo < hi:
        mid = (lo + hi) >> 1
        if cdf[mid] > x:
            hi = mid
        else:
            lo = mid + 1
    return lo if lo < len(cdf) else -1


@njit(cache=True)
def pick_face(cdf, r1, binary):
    """Face whose wall-area cdf interval holds r1 * total area; -1 when there is no wall."""
    n = len(cdf)
    if n == 0 or not cdf[n - 1] > 0.0:
        return -1
    x = min(max(r1, 0.0), 1.0) * cdf[n - 1]
    if binary:
        f = search_cdf_binary(cdf, x)
    else:
        f = search_cdf_linear(cdf, x)
    if f < 0:  # r1 == 1: the last face with positive wall area
        f = n - 1
        while f > 0 and not cdf[f] > cdf[f - 1]:
            f -= 1
    return f
