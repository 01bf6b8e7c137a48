"""Face regions derived from landmarks: goal (target tip), avoid (other branches), access.

One-off numpy computations (exact point-triangle distances with a k-d tree prefilter), not
per-iteration queries; the compiled kernels live in `navigator.geometry`.

Region semantics (`region_faces`): a label's points are one point or a polyline in order.
Each point i gets a band half-width w_i = d_wall_i + radius_i, where d_wall_i is its
distance to the nearest wall face and radius_i the local vessel radius there (or the
`radius` given). Along a polyline the polyline is sampled every <= 1/4 of the smaller
half-width and w is interpolated linearly between its points. A wall face belongs to the
region when its closest distance to some sample s is <= w(s). Cap faces never belong to a
region (no tree node lies on a cap).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from navigator.anatomy.model import TARGETS, Anatomy, canonical_label
from navigator.errors import InputError

BRANCHES = ("BCA", "LCCA", "RCCA", "LSA", "RSA", "vertebral")
# branches a catheter passes on its way into the target branch
ON_THE_WAY = {"LCCA": (), "RCCA": ("BCA",)}


COMMON_ORIGIN = ("BCA", "LCCA")  # the branches a `common_origin` landmark is the origin of


def shared_ostium(anatomy: Anatomy, target: str):
    """(point (3,), target_dir (3,), other_dirs (1, 3)) mm / unit, as
    `phantoms.shared_ostium`, from the `common_origin` landmark: the arch branch on the way
    to `target` (RCCA: the BCA) and the other of COMMON_ORIGIN, each direction from the
    origin to the branch's first landmark point; None without the origin or those branches."""
    t = _target(anatomy, target)
    mine = (ON_THE_WAY[t] or (t,))[0]
    marks = anatomy.landmarks
    if "common_origin" not in marks or mine not in COMMON_ORIGIN or not all(
            b in marks for b in COMMON_ORIGIN):
        return None
    o = np.asarray(marks["common_origin"][0], float)

    def direction(b: str) -> np.ndarray:
        d = np.asarray(marks[b][0], float) - o
        n = float(np.linalg.norm(d))
        if n < 1e-6:
            raise InputError(f"{anatomy.source or anatomy.name}: the {b} landmark's first "
                             "point is the common_origin; it must lie in the branch")
        return d / n

    other = next(b for b in COMMON_ORIGIN if b != mine)
    return o.copy(), direction(mine), direction(other)[None]


# --- exact point-triangle geometry, vectorised over triangles --------------------------

def closest_on_triangles(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(F,3) mm: the closest point to p (3,) on each triangle tri (F,3,3) (Ericson 5.1.5)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        out = a + ab * v[:, None] + ac * w[:, None]  # interior
        # edges
        t_ab = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[m] = (a + ab * t_ab[:, None])[m]
        t_ac = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[m] = (a + ac * t_ac[:, None])[m]
        t_bc = np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0)
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        out[m] = (b + (c - b) * t_bc[:, None])[m]
    # vertices
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = a[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = b[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = c[m]
    return out


class _WallIndex:
    """k-d tree over wall face centroids for exact nearest-face queries."""

    def __init__(self, anatomy: Anatomy, include_caps: bool = False):
        self.ids = np.arange(anatomy.n_faces) if include_caps else np.nonzero(anatomy.wall_faces)[0]
        if len(self.ids) == 0:
            raise InputError(f"{anatomy.source or anatomy.name}: the mesh has no wall faces")
        self.tri = anatomy.triangles[self.ids]
        self.cent = self.tri.mean(axis=1)
        self.rmax = float(np.linalg.norm(self.tri - self.cent[:, None], axis=2).max())
        self.tree = cKDTree(self.cent)

    def nearest(self, p: np.ndarray) -> tuple[np.ndarray, int, float]:
        """(closest point (3,), face id in the anatomy, distance mm)."""
        ub, _ = self.tree.query(p)
        cand = np.asarray(self.tree.query_ball_point(p, ub + self.rmax + 1e-9), dtype=np.int64)
        q = closest_on_triangles(p, self.tri[cand])
        d = np.linalg.norm(q - p, axis=1)
        k = int(np.argmin(d))
        return q[k], int(self.ids[cand[k]]), float(d[k])

    def within(self, p: np.ndarray, r: float) -> np.ndarray:
        """Anatomy face ids whose closest distance to p is <= r mm."""
        cand = np.asarray(self.tree.query_ball_point(p, r + self.rmax), dtype=np.int64)
        if len(cand) == 0:
            return cand
        d = np.linalg.norm(closest_on_triangles(p, self.tri[cand]) - p, axis=1)
        return self.ids[cand[d <= r]]


def distances_to_wall(anatomy: Anatomy, points: np.ndarray) -> np.ndarray:
    """(N,) mm: distance of each point (N,3) to the nearest wall face."""
    idx = _WallIndex(anatomy)
    return np.array([idx.nearest(p)[2] for p in np.atleast_2d(points)])


def winding_numbers(anatomy: Anatomy, points: np.ndarray) -> np.ndarray:
    """(N,) generalised winding number of the whole surface (caps included) at each point.

    About 1 inside a closed lumen, 0 outside (van Oosterom-Strackee solid angles / 4 pi).
    """
    tri = anatomy.triangles
    out = []
    for p in np.atleast_2d(points):
        a, b, c = tri[:, 0] - p, tri[:, 1] - p, tri[:, 2] - p
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        det = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc
               + np.einsum("ij,ij->i", b, c) * la + np.einsum("ij,ij->i", c, a) * lb)
        out.append(np.arctan2(det, den).sum() * 2.0 / (4.0 * np.pi))
    return np.array(out)


def _first_hit(tri: np.ndarray, o: np.ndarray, u: np.ndarray, skip: int) -> float:
    """Smallest t > 1e-9 with o + t u on a triangle (Moller-Trumbore); inf if none."""
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    h = np.cross(u, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - tri[:, 0]
    bu = inv * np.einsum("ij,ij->i", s, h)
    qv = np.cross(s, e1)
    bv = inv * (qv @ u)
    t = inv * np.einsum("ij,ij->i", e2, qv)
    hit = ok & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t > 1e-9)
    if 0 <= skip < len(hit):
        hit[skip] = False
    return float(t[hit].min()) if hit.any() else float("inf")


# --- radii and regions -------------------------------------------------------------------

def _local_radius(anatomy: Anatomy, idx: _WallIndex, point: np.ndarray) -> float:
    q, face, d = idx.nearest(point)
    n = anatomy.face_normals[face]
    inside = d > 1e-6 and float(np.dot(point - q, n)) < 0  # on the lumen side of its wall
    u = (point - q) / d if inside else -n
    t = _first_hit(anatomy.triangles[anatomy.wall_faces], q, u,
                   int(np.searchsorted(idx.ids, face)))
    if np.isfinite(t):
        return 0.5 * t
    return d if d > 0 else float("nan")


def local_radius(anatomy: Anatomy, point) -> float:
    """Vessel radius (mm) around a point (3,) in the lumen or on the wall.

    Half the chord from the nearest wall point q across the lumen: along q -> point for a
    point on the lumen side of that wall face, along the inward normal at q for a point on
    the wall or outside.
    Exact on a straight tube; NaN when the chord never meets the wall again.
    """
    p = np.asarray(point, dtype=np.float64).reshape(3)
    return _local_radius(anatomy, _WallIndex(anatomy), p)


def region_faces(anatomy: Anatomy, points, radius: float | None = None) -> np.ndarray:
    """(K,) int64 sorted wall-face ids of the band around a point or polyline (N,3) mm.

    See the module docstring for the semantics; `radius` (mm) overrides the local radius.
    """
    return _region(anatomy, _WallIndex(anatomy), points, radius)


def _region(anatomy: Anatomy, idx: _WallIndex, points, radius: float | None = None) -> np.ndarray:
    P = np.atleast_2d(np.asarray(points, dtype=np.float64))
    if P.shape[1] != 3 or len(P) == 0:
        raise ValueError(f"points must be (N, 3), got {P.shape}")
    d_wall = np.array([idx.nearest(p)[2] for p in P])
    if radius is None:
        rad = np.array([_local_radius(anatomy, idx, p) for p in P])
        rad = np.where(np.isfinite(rad), rad, d_wall)
    else:
        rad = np.full(len(P), float(radius))
    w = d_wall + rad
    samples, widths = [P[0]], [w[0]]
    for i in range(len(P) - 1):
        seg = np.linalg.norm(P[i + 1] - P[i])
        step = max(0.25 * min(w[i], w[i + 1]), 1e-3)
        n = max(1, int(np.ceil(seg / step)))
        for k in range(1, n + 1):
            a = k / n
            samples.append((1 - a) * P[i] + a * P[i + 1])
            widths.append((1 - a) * w[i] + a * w[i + 1])
    found = [idx.within(s, r) for s, r in zip(samples, widths)]
    return np.unique(np.concatenate(found)).astype(np.int64) if found else np.zeros(0, np.int64)


def _target(anatomy: Anatomy, target: str) -> str:
    t = canonical_label(str(target))
    if t not in TARGETS:
        raise InputError(f"unknown target {target!r}; use one of {', '.join(TARGETS)}")
    if t not in anatomy.landmarks:
        raise InputError(f"{anatomy.source or anatomy.name}: no {t} landmark, so no goal; "
                         f"present: {', '.join(sorted(anatomy.landmarks)) or 'none'} "
                         "(annotate the distal tip of the branch in a .mrk.json)")
    return t


def goal_faces(anatomy: Anatomy, target: str) -> np.ndarray:
    """(K,) wall faces around the target's distal tip: the LAST point of its label."""
    t = _target(anatomy, target)
    return region_faces(anatomy, anatomy.landmarks[t][-1:])


def avoid_faces(anatomy: Anatomy, target: str) -> np.ndarray:
    """(K,) wall faces of every branch label present except the target and those on its way.

    The bands of the target's own polyline and of the branches on the way (BCA for RCCA)
    are removed from the result, so bifurcations on the route stay usable.
    """
    t = _target(anatomy, target)
    route = (t, *ON_THE_WAY[t])
    idx = _WallIndex(anatomy)
    avoid = [_region(anatomy, idx, anatomy.landmarks[b]) for b in BRANCHES
             if b in anatomy.landmarks and b not in route]
    if not avoid:
        return np.zeros(0, np.int64)
    keep = [_region(anatomy, idx, anatomy.landmarks[b]) for b in route if b in anatomy.landmarks]
    return np.setdiff1d(np.unique(np.concatenate(avoid)), np.concatenate(keep)).astype(np.int64)


def access_faces(anatomy: Anatomy) -> np.ndarray:
    """(K,) wall faces of the band around the `descending_aorta` point(s): the start region."""
    if "descending_aorta" not in anatomy.landmarks:
        raise InputError(f"{anatomy.source or anatomy.name}: no descending_aorta landmark, so no "
                         "access region; annotate a point (or polyline) in the descending aorta")
    return region_faces(anatomy, anatomy.landmarks["descending_aorta"])
