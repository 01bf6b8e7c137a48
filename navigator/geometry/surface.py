"""The compiled surface: flat numpy arrays of an Anatomy plus a bounding volume hierarchy.

`Surface` is a NamedTuple, so numba passes it to @njit functions as one typed argument:
`fast.closest_point(S, p)` works from inside another compiled loop.

The BVH is a binned-SAH tree over all faces (walls and caps), stored as flat arrays: node
0 is the root; an interior node k (`node_ref[k, 1] == 0`) has its two children at
`node_ref[k, 0]` and `node_ref[k, 0] + 1`; a leaf holds the `node_ref[k, 1]` faces in the
slots `node_ref[k, 0]...`, whose face ids are `order[slot]` and whose corners are copied
to `leaf_tri[slot]` (contiguous in memory). `node_box` bounds all faces of a node,
`node_wbox` only its wall faces (an empty box, lo > hi, when it has none) so that
closest-point queries never descend into cap-only nodes. Boxes are padded by a relative
1e-9 so that rounding in the box tests can never cull a triangle the exact per-triangle
test would accept.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from navigator.errors import InputError
from navigator.geometry._prims import STACK

LEAF_MAX = 8  # faces: a node larger than this is always split
BINS = 16  # SAH bins per axis
C_TRAVERSE = 1.0  # SAH cost of one box test relative to one triangle test


class Surface(NamedTuple):
    """Flat arrays of a triangle surface in mm (F faces, N BVH nodes)."""

    tri: np.ndarray  # (F, 3, 3) f8 mm corner coordinates
    normals: np.ndarray  # (F, 3) f8 unit, out of the lumen
    adjacency: np.ndarray  # (F, 3) i8 face across edge k (corner k -> k+1), -1 open
    wall: np.ndarray  # (F,) bool: True for vessel wall, False for caps
    cdf: np.ndarray  # (F,) f8 mm^2 cumulative wall-face area (caps add 0)
    area: np.ndarray  # (F,) f8 mm^2 face area
    node_box: np.ndarray  # (N, 6) f8 box (lo xyz, hi xyz) of all faces below the node
    node_wbox: np.ndarray  # (N, 6) f8 box of the wall faces only (lo > hi: none)
    node_ref: np.ndarray  # (N, 2) i8 interior: (first child, 0); leaf: (first slot, count)
    order: np.ndarray  # (F,) i8 face id of each leaf slot
    leaf_tri: np.ndarray  # (F, 3, 3) f8 tri[order]: the faces of a leaf are contiguous
    leaf_wall: np.ndarray  # (F,) bool wall[order]

    @property
    def n_faces(self) -> int:
        return len(self.tri)

    @property
    def n_nodes(self) -> int:
        return len(self.node_ref)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo (3,), hi (3,)) mm: the (padded) bounding box of the whole surface."""
        return self.node_box[0, :3].copy(), self.node_box[0, 3:].copy()

    @property
    def wall_area(self) -> float:
        """mm^2 total area of the wall faces."""
        return float(self.cdf[-1]) if len(self.cdf) else 0.0


def build_surface(anatomy, *, median_split: bool = False) -> Surface:
    """Compile an Anatomy (mm, normals out of the lumen, caps marked) into a Surface.

    `median_split=True` builds an object-median tree instead of SAH (for comparison).
    Raises InputError on an empty mesh or non-finite vertices.
    """
    tri = np.ascontiguousarray(anatomy.triangles, dtype=np.float64)
    n_faces = len(tri)
    where = f"anatomy {anatomy.name or anatomy.source or '(unnamed)'}"
    if n_faces == 0:
        raise InputError(f"{where}: the mesh has no faces; give a mesh with triangles")
    if not np.isfinite(tri).all():
        bad = int(np.nonzero(~np.isfinite(tri).reshape(n_faces, -1).all(axis=1))[0][0])
        raise InputError(f"{where}: face {bad} has NaN/inf vertex coordinates; "
                         "repair or re-export the mesh")
    wall = np.ascontiguousarray(~np.asarray(anatomy.cap_faces, dtype=bool))
    area = np.ascontiguousarray(anatomy.face_areas, dtype=np.float64)
    cdf = np.cumsum(np.where(wall, area, 0.0))
    normals = np.ascontiguousarray(anatomy.face_normals, dtype=np.float64)
    adjacency = np.ascontiguousarray(anatomy.face_adjacency, dtype=np.int64)

    lo_f = tri.min(axis=1)
    hi_f = tri.max(axis=1)
    cen = 0.5 * (lo_f + hi_f)
    pad = 1e-9 * (1.0 + float(np.abs(tri).max()))
    nodes = _build_bvh(lo_f, hi_f, cen, bool(median_split))
    child, start, count, order, depth = nodes
    if depth >= STACK // 2 and not median_split:
        # pathological SAH tree: a median tree is at most log2(F) deep
        return build_surface(anatomy, median_split=True)
    box, wbox = _node_boxes(lo_f, hi_f, wall, child, start, count, order, pad)
    ref = np.ascontiguousarray(np.column_stack([np.where(child >= 0, child, start), count]))
    return Surface(tri=tri, normals=normals, adjacency=adjacency, wall=wall, cdf=cdf,
                   area=area, node_box=box, node_wbox=wbox, node_ref=ref, order=order,
                   leaf_tri=np.ascontiguousarray(tri[order]),
                   leaf_wall=np.ascontiguousarray(wall[order]))


@njit(cache=True)
def _half_area(lo0, lo1, lo2, hi0, hi1, hi2):
    """Half the surface area of a box (the SAH weight)."""
    if lo0 > hi0:
        return 0.0
    a, b, c = hi0 - lo0, hi1 - lo1, hi2 - lo2
    return a * b + b * c + c * a


@njit(cache=True)
def _build_bvh(lo_f, hi_f, cen, median_split):
    """Binned-SAH (or median) BVH over face boxes: (child, start, count, order, depth)."""
    n_faces = len(cen)
    order = np.arange(n_faces)
    cap = max(2 * n_faces, 1)
    child = np.full(cap, -1, np.int64)
    start = np.zeros(cap, np.int64)
    count = np.zeros(cap, np.int64)
    st_node = np.empty(cap, np.int64)
    st_s = np.empty(cap, np.int64)
    st_e = np.empty(cap, np.int64)
    st_d = np.empty(cap, np.int64)
    bin_n = np.zeros(BINS, np.int64)
    bin_lo = np.empty((BINS, 3))
    bin_hi = np.empty((BINS, 3))
    right_area = np.empty(BINS)
    right_n = np.empty(BINS, np.int64)
    sp = 0
    st_node[0], st_s[0], st_e[0], st_d[0] = 0, 0, n_faces, 1
    sp = 1
    n_nodes = 1
    depth_max = 1
    while sp > 0:
        sp -= 1
        node, s, e, depth = st_node[sp], st_s[sp], st_e[sp], st_d[sp]
        depth_max = max(depth_max, depth)
        n = e - s
        # node box and centroid box
        blo = np.full(3, np.inf)
        bhi = np.full(3, -np.inf)
        clo = np.full(3, np.inf)
        chi = np.full(3, -np.inf)
        for i in range(s, e):
            f = order[i]
            for a in range(3):
                blo[a] = min(blo[a], lo_f[f, a])
                bhi[a] = max(bhi[a], hi_f[f, a])
                clo[a] = min(clo[a], cen[f, a])
                chi[a] = max(chi[a], cen[f, a])
        if n <= 2:
            start[node], count[node] = s, n
            continue
        best_axis = -1
        best_bin = -1
        best_cost = np.inf
        if not median_split:
            for a in range(3):
                ext = chi[a] - clo[a]
                if ext <= 0.0:
                    continue
                scale = BINS / ext
                bin_n[:] = 0
                bin_lo[:, :] = np.inf
                bin_hi[:, :] = -np.inf
                for i in range(s, e):
                    f = order[i]
                    b = min(int((cen[f, a] - clo[a]) * scale), BINS - 1)
                    bin_n[b] += 1
                    for c in range(3):
                        bin_lo[b, c] = min(bin_lo[b, c], lo_f[f, c])
                        bin_hi[b, c] = max(bin_hi[b, c], hi_f[f, c])
                # sweep from the right: area/count of bins b+1.. for split after bin b
                r0, r1, r2 = np.inf, np.inf, np.inf
                s0, s1, s2 = -np.inf, -np.inf, -np.inf
                rn = 0
                for b in range(BINS - 1, 0, -1):
                    r0, r1, r2 = min(r0, bin_lo[b, 0]), min(r1, bin_lo[b, 1]), min(r2, bin_lo[b, 2])
                    s0, s1, s2 = max(s0, bin_hi[b, 0]), max(s1, bin_hi[b, 1]), max(s2, bin_hi[b, 2])
                    rn += bin_n[b]
                    right_area[b - 1] = _half_area(r0, r1, r2, s0, s1, s2)
                    right_n[b - 1] = rn
                l0, l1, l2 = np.inf, np.inf, np.inf
                m0, m1, m2 = -np.inf, -np.inf, -np.inf
                ln = 0
                for b in range(BINS - 1):
                    l0, l1, l2 = min(l0, bin_lo[b, 0]), min(l1, bin_lo[b, 1]), min(l2, bin_lo[b, 2])
                    m0, m1, m2 = max(m0, bin_hi[b, 0]), max(m1, bin_hi[b, 1]), max(m2, bin_hi[b, 2])
                    ln += bin_n[b]
                    if ln == 0 or right_n[b] == 0:
                        continue
                    cost = _half_area(l0, l1, l2, m0, m1, m2) * ln + right_area[b] * right_n[b]
                    if cost < best_cost:
                        best_cost, best_axis, best_bin = cost, a, b
        node_area = _half_area(blo[0], blo[1], blo[2], bhi[0], bhi[1], bhi[2])
        mid = -1
        if best_axis >= 0:
            if n <= LEAF_MAX and node_area > 0.0 and C_TRAVERSE + best_cost / node_area >= n:
                start[node], count[node] = s, n
                continue
            a = best_axis
            scale = BINS / (chi[a] - clo[a])
            i, j = s, e - 1
            while i <= j:  # partition: bins <= best_bin to the left
                if min(int((cen[order[i], a] - clo[a]) * scale), BINS - 1) <= best_bin:
                    i += 1
                else:
                    order[i], order[j] = order[j], order[i]
                    j -= 1
            mid = i
        if mid <= s or mid >= e:
            # median split on the widest centroid axis (also when all centroids coincide)
            a = 0
            for c in range(1, 3):
                if chi[c] - clo[c] > chi[a] - clo[a]:
                    a = c
            keys = np.empty(n)
            for i in range(n):
                keys[i] = cen[order[s + i], a]
            perm = np.argsort(keys, kind="mergesort")
            seg = order[s:e].copy()
            for i in range(n):
                order[s + i] = seg[perm[i]]
            mid = s + n // 2
        left = n_nodes
        n_nodes += 2
        child[node] = left
        st_node[sp], st_s[sp], st_e[sp], st_d[sp] = left + 1, mid, e, depth + 1
        sp += 1
        st_node[sp], st_s[sp], st_e[sp], st_d[sp] = left, s, mid, depth + 1
        sp += 1
    return (child[:n_nodes].copy(), start[:n_nodes].copy(), count[:n_nodes].copy(), order,
            depth_max)


@njit(cache=True)
def _node_boxes(lo_f, hi_f, wall, child, start, count, order, pad):
    """Padded boxes (N, 6) of all faces and of the wall faces per node."""
    n = len(child)
    box = np.empty((n, 6))
    wbox = np.empty((n, 6))
    box[:, :3] = np.inf
    box[:, 3:] = -np.inf
    wbox[:, :3] = np.inf
    wbox[:, 3:] = -np.inf
    for k in range(n - 1, -1, -1):  # children always have larger indices than parents
        if child[k] < 0:
            for i in range(start[k], start[k] + count[k]):
                f = order[i]
                for a in range(3):
                    box[k, a] = min(box[k, a], lo_f[f, a] - pad)
                    box[k, 3 + a] = max(box[k, 3 + a], hi_f[f, a] + pad)
                    if wall[f]:
                        wbox[k, a] = min(wbox[k, a], lo_f[f, a] - pad)
                        wbox[k, 3 + a] = max(wbox[k, 3 + a], hi_f[f, a] + pad)
        else:
            c0 = child[k]
            for c in (c0, c0 + 1):
                for a in range(3):
                    box[k, a] = min(box[k, a], box[c, a])
                    box[k, 3 + a] = max(box[k, 3 + a], box[c, 3 + a])
                    wbox[k, a] = min(wbox[k, a], wbox[c, a])
                    wbox[k, 3 + a] = max(wbox[k, 3 + a], wbox[c, 3 + a])
    return box, wbox
