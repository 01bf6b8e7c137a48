"""Implicit tube networks -> watertight lumen meshes (private helper of shapes/phantoms).

A network is a list of `Tube`s (centerline polyline with per-point radius, mm). Each tube
is a signed-distance-like field (distance to its polyline minus the local radius), clipped
flat by a plane at every capped end, and merged into the network with a cubic smooth-min
(C2 fillet of width `blend_mm` where it meets what is already there). The zero level is
extracted by marching cubes on a grid of spacing `h` mm and decimated by quadric error
to the requested face count. Faces lying on a clipping plane are marked as caps.
Deterministic: same inputs -> identical arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass(frozen=True)
class Tube:
    """One vessel: centerline `points` (N,3) mm, `radii` (N,) mm, which ends get flat caps.

    `blend_mm` is the fillet width used when this tube is merged into the tubes before it.
    """

    points: np.ndarray
    radii: np.ndarray
    cap_start: bool = False
    cap_end: bool = True
    blend_mm: float = 0.0


@dataclass(frozen=True)
class Cap:
    """A flat vessel end: `center` (3,) mm, outward unit `normal` (3,), `radius` mm."""

    center: np.ndarray
    normal: np.ndarray
    radius: float


@njit(cache=True)
def _splat(field, origin, h, pa, pb, ra, rb, band):
    """field[i,j,k] = min(field, distance to the cone segments - radius); only near them."""
    for s in range(pa.shape[0]):
        rmax = max(ra[s], rb[s]) + band
        lo = np.empty(3, np.int64)
        hi = np.empty(3, np.int64)
        for d in range(3):
            lo[d] = max(int(np.floor((min(pa[s, d], pb[s, d]) - rmax - origin[d]) / h)), 0)
            hi[d] = min(int(np.ceil((max(pa[s, d], pb[s, d]) + rmax - origin[d]) / h)) + 1,
                        field.shape[d])
        ex = pb[s, 0] - pa[s, 0]
        ey = pb[s, 1] - pa[s, 1]
        ez = pb[s, 2] - pa[s, 2]
        ee = ex * ex + ey * ey + ez * ez
        for i in range(lo[0], hi[0]):
            x = origin[0] + i * h - pa[s, 0]
            for j in range(lo[1], hi[1]):
                y = origin[1] + j * h - pa[s, 1]
                for k in range(lo[2], hi[2]):
                    z = origin[2] + k * h - pa[s, 2]
                    t = (x * ex + y * ey + z * ez) / ee if ee > 0 else 0.0
                    t = min(max(t, 0.0), 1.0)
                    dx = x - t * ex
                    dy = y - t * ey
                    dz = z - t * ez
                    dist = np.sqrt(dx * dx + dy * dy + dz * dz) - (ra[s] + t * (rb[s] - ra[s]))
                    if dist < field[i, j, k]:
                        field[i, j, k] = dist
    return field


@njit(cache=True)
def _clip(field, origin, h, center, normal, ball):
    """field = max(field, signed distance past the plane) inside a ball around `center`."""
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    for d in range(3):
        lo[d] = max(int(np.floor((center[d] - ball - origin[d]) / h)), 0)
        hi[d] = min(int(np.ceil((center[d] + ball - origin[d]) / h)) + 1, field.shape[d])
    for i in range(lo[0], hi[0]):
        x = origin[0] + i * h - center[0]
        for j in range(lo[1], hi[1]):
            y = origin[1] + j * h - center[1]
            for k in range(lo[2], hi[2]):
                z = origin[2] + k * h - center[2]
                if x * x + y * y + z * z > ball * ball:
                    continue
                plane = x * normal[0] + y * normal[1] + z * normal[2]
                if plane > field[i, j, k]:
                    field[i, j, k] = plane
    return field


@njit(cache=True)
def _smin_into(dst, src, k):
    """dst = cubic smooth-min(dst, src) with blend width k (k <= 0: plain min)."""
    a = dst.ravel()
    b = src.ravel()
    for n in range(a.shape[0]):
        m = min(a[n], b[n])
        if k > 0:
            w = max(k - abs(a[n] - b[n]), 0.0) / k
            m -= w * w * w * k / 6.0  # cubic smooth minimum (C2)
        a[n] = m
    return dst


def _fan_caps(verts, faces, caps, tol):
    """Close every open loop lying on a cap plane with a fan to the cap centre."""
    a = faces.reshape(-1)
    b = faces[:, [1, 2, 0]].reshape(-1)
    m = len(verts) + len(caps) + 1
    open_e = ~np.isin(b * m + a, a * m + b)
    a, b = a[open_e], b[open_e]
    new_v, fans = [], []
    for cap in caps:
        on = np.abs((verts - cap.center) @ cap.normal) < tol
        sel = on[a] & on[b] & (np.linalg.norm(verts[a] - cap.center, axis=1) < 1.5 * cap.radius + 1)
        if sel.any():
            c_i = len(verts) + len(new_v)
            new_v.append(cap.center)
            fans.append(np.c_[b[sel], a[sel], np.full(sel.sum(), c_i)])
    if not fans:
        return verts, faces
    return np.vstack([verts, np.array(new_v)]), np.vstack([faces] + fans).astype(np.int64)


def decimate(verts: np.ndarray, faces: np.ndarray, target: int, caps: list[Cap] = (),
             h: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation of a closed manifold mesh to about `target` faces, kept closed.

    fast-simplification decimates the walls with the cap rims held fixed (it folds faces
    at sharp rims otherwise), then the caps are re-fanned; libigl's qslim (exact count,
    keeps it manifold, slower) takes it the rest of the way when that is not enough.
    """
    if len(faces) <= target * 1.02:
        return verts, faces
    import fast_simplification

    tol = 1e-6 * h
    capf = np.zeros(len(faces), dtype=bool)
    for cap in caps:
        capf |= (np.abs((verts[faces] - cap.center) @ cap.normal) < tol).all(axis=1)
    # fan faces after re-capping = rim edges = open edges of the wall part
    wall = faces[~capf]
    a, b = wall.reshape(-1), wall[:, [1, 2, 0]].reshape(-1)
    m = len(verts) + 1
    n_rim = int((~np.isin(b * m + a, a * m + b)).sum())
    goal = max(target, 12000)
    if len(wall) + n_rim > goal * 1.05:
        v1, f1 = fast_simplification.simplify(verts, wall.astype(np.int32),
                                              target_count=int(goal - n_rim),
                                              preserve_border=True)
        v1, f1 = _clean(np.asarray(v1, np.float64), np.asarray(f1, np.int64))
        v1, f1 = _fan_caps(v1, _flip_slivers(v1, f1), list(caps), tol)
        if edge_counts_ok(f1):
            verts, faces = v1, f1
    if len(faces) > target * 1.02:
        import igl

        plane = np.full(len(verts), -1, dtype=np.int64)  # which cap plane a vertex is on
        for c_i, cap in enumerate(caps):
            on = np.abs((verts - cap.center) @ cap.normal) < tol
            on &= np.linalg.norm(verts - cap.center, axis=1) < 1.5 * cap.radius + 2 * h
            plane[on] = c_i
        out = igl.qslim(np.asfortranarray(verts), np.asfortranarray(faces.astype(np.int32)),
                        int(target))
        v2 = np.array(out[0], dtype=np.float64)
        born = plane[np.asarray(out[3], dtype=np.int64)]
        for c_i, cap in enumerate(caps):  # vertices born on a cap stay exactly on it
            sel = born == c_i
            v2[sel] -= np.outer((v2[sel] - cap.center) @ cap.normal, cap.normal)
        verts, faces = _clean(v2, np.asarray(out[1], np.int64))
        faces = _flip_slivers(verts, faces)
    return np.ascontiguousarray(verts), np.ascontiguousarray(faces)


def tube_caps(tubes: list[Tube]) -> list[Cap]:
    """The flat ends of the network, outward normals along the centerline."""
    caps = []
    for tb in tubes:
        p = np.asarray(tb.points, float)
        r = np.asarray(tb.radii, float)
        if tb.cap_start:
            n = p[0] - p[1]
            caps.append(Cap(p[0].copy(), n / np.linalg.norm(n), float(r[0])))
        if tb.cap_end:
            n = p[-1] - p[-2]
            caps.append(Cap(p[-1].copy(), n / np.linalg.norm(n), float(r[-1])))
    return caps


def surface_area_estimate(tubes: list[Tube]) -> float:
    """mm^2: sum of the tube walls (2 pi r ds), an estimate used to size the grid."""
    total = 0.0
    for tb in tubes:
        p = np.asarray(tb.points, float)
        r = np.asarray(tb.radii, float)
        ds = np.linalg.norm(np.diff(p, axis=0), axis=1)
        total += float(np.sum(2 * np.pi * 0.5 * (r[1:] + r[:-1]) * ds))
    return total


def simplify_polyline(points: np.ndarray, radii: np.ndarray, tol: float) -> np.ndarray:
    """Indices of a Douglas-Peucker subset of the (point, radius) polyline within `tol` mm."""
    q = np.c_[points, radii]
    keep = np.zeros(len(q), dtype=bool)
    keep[[0, -1]] = True
    stack = [(0, len(q) - 1)]
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        a, b = q[i], q[j]
        ab = b - a
        t = np.clip((q[i + 1:j] - a) @ ab / max(ab @ ab, 1e-300), 0.0, 1.0)
        dev = np.linalg.norm(q[i + 1:j] - (a + t[:, None] * ab), axis=1)
        k = int(np.argmax(dev))
        if dev[k] > tol:
            m = i + 1 + k
            keep[m] = True
            stack.extend([(i, m), (m, j)])
    return np.nonzero(keep)[0]


def sdf_grid(tubes: list[Tube], h: float, band: float) -> tuple[np.ndarray, np.ndarray]:
    """(field (nx,ny,nz) float32, origin (3,) mm): the merged, clipped field on a grid."""
    pts = np.concatenate([np.asarray(t.points, float) for t in tubes])
    rad = np.concatenate([np.asarray(t.radii, float) for t in tubes])
    margin = float(rad.max()) + 8 * h
    lo = np.floor((pts.min(0) - margin) / h) * h
    hi = pts.max(0) + margin
    shape = tuple(int(np.ceil((hi[d] - lo[d]) / h)) + 1 for d in range(3))
    field = np.full(shape, band, dtype=np.float32)
    for tb in tubes:
        p = np.asarray(tb.points, dtype=np.float64)
        r = np.asarray(tb.radii, dtype=np.float64)
        keep = simplify_polyline(p, r, tol=min(0.03, 0.05 * h))  # fewer, longer segments
        p, r = p[keep], r[keep]
        # capped ends run on 4h past their cap plane and end flat 3h past it; the exact
        # flat cap is cut later (`cut_caps`), so marching cubes never sees the sharp rim
        ends = tube_caps([tb])
        if tb.cap_start:
            p, r = np.vstack([p[0] + 4 * h * ends[0].normal, p]), np.r_[r[0], r]
        if tb.cap_end:
            p, r = np.vstack([p, p[-1] + 4 * h * ends[-1].normal]), np.r_[r, r[-1]]
        p, r = np.ascontiguousarray(p), np.ascontiguousarray(r)
        rmax = float(r.max()) + band + 2 * h
        blo = np.maximum(np.floor((p.min(0) - rmax - lo) / h).astype(int), 0)
        bhi = np.minimum(np.ceil((p.max(0) + rmax - lo) / h).astype(int) + 1, shape)
        sub_origin = lo + blo * h
        g = np.full(tuple(bhi - blo), band, dtype=np.float32)
        _splat(g, sub_origin, h, p[:-1], p[1:], r[:-1], r[1:], band)
        for cap in ends:
            _clip(g, sub_origin, h, cap.center + 3 * h * cap.normal, cap.normal,
                  1.5 * cap.radius + band + 6 * h)
        view = field[blo[0]:bhi[0], blo[1]:bhi[1], blo[2]:bhi[2]]
        sub = np.ascontiguousarray(view)
        _smin_into(sub, g, float(tb.blend_mm))
        view[...] = sub
    return field, lo


def _clean(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop degenerate faces and unreferenced vertices (order-preserving)."""
    f = faces
    good = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[good]
    used = np.zeros(len(verts), bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    return verts[used], remap[f].astype(np.int64)


def _flip_slivers(verts: np.ndarray, faces: np.ndarray, rel: float = 1e-6) -> np.ndarray:
    """Remove collinear (zero-area) faces by flipping their longest edge; keeps the mesh closed."""
    faces = faces.copy()
    for _ in range(100):
        t = verts[faces]
        e = np.stack([t[:, 1] - t[:, 0], t[:, 2] - t[:, 1], t[:, 0] - t[:, 2]], axis=1)
        el = np.linalg.norm(e, axis=2)
        area2 = np.linalg.norm(np.cross(e[:, 0], -e[:, 2]), axis=1)
        bad = np.nonzero(area2 <= rel * el.max(axis=1) ** 2)[0]
        if len(bad) == 0:
            return faces
        edge_face = {}
        for f_i, (x, y, z) in enumerate(faces):
            edge_face[(x, y)] = f_i
            edge_face[(y, z)] = f_i
            edge_face[(z, x)] = f_i
        done = set()
        for f_i in bad:
            if f_i in done:
                continue
            k = int(np.argmax(el[f_i]))
            a, b, c = faces[f_i, k], faces[f_i, (k + 1) % 3], faces[f_i, (k + 2) % 3]
            g = edge_face.get((b, a))
            if g is None or g in done:
                continue
            d = [v for v in faces[g] if v != a and v != b][0]
            if (c, d) in edge_face or (d, c) in edge_face:
                continue
            faces[f_i] = (c, a, d)
            faces[g] = (c, d, b)
            done.update((f_i, g))
    return faces


def _unfold(verts: np.ndarray, faces: np.ndarray, max_deg: float = 120.0,
            rounds: int = 20) -> np.ndarray:
    """Flip edges between folded face pairs (dihedral > max_deg) when that unfolds them."""
    from navigator.anatomy.model import face_adjacency

    faces = faces.copy()
    cos_max = np.cos(np.radians(max_deg))

    def normal(tri):
        t = verts[list(tri)]
        c = np.cross(t[1] - t[0], t[2] - t[0])
        n = np.linalg.norm(c)
        return c / n if n > 0 else c

    for _ in range(rounds):
        t = verts[faces]
        cr = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        nrm = cr / np.maximum(np.linalg.norm(cr, axis=1, keepdims=True), 1e-300)
        adj = face_adjacency(faces)
        cos = np.einsum("ij,ikj->ik", nrm, nrm[np.maximum(adj, 0)])
        bad = np.argwhere((cos < cos_max) & (adj >= 0))
        if len(bad) == 0:
            break
        edges = {}
        for f_i, (x, y, z) in enumerate(faces):
            edges[(x, y)] = f_i
            edges[(y, z)] = f_i
            edges[(z, x)] = f_i
        done, changed = set(), False
        for f_i, k in bad:
            g = adj[f_i, k]
            if f_i in done or g in done:
                continue
            a, b = faces[f_i, k], faces[f_i, (k + 1) % 3]
            c = faces[f_i, (k + 2) % 3]
            d = [v for v in faces[g] if v != a and v != b][0]
            if (c, d) in edges or (d, c) in edges:
                continue
            n1, n2 = normal((c, a, d)), normal((c, d, b))
            old = min(cos[f_i, k], 1.0)
            if n1 @ n2 > old + 1e-9 and n1 @ n2 > cos_max:
                faces[f_i], faces[g] = (c, a, d), (c, d, b)
                done.update((f_i, g))
                changed = True
        if not changed:
            break
    return faces


def signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    """mm^3, positive when the normals point outward."""
    t = verts[faces]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def edge_counts_ok(faces: np.ndarray) -> bool:
    """True when every undirected edge is used by exactly two faces, once each way."""
    a = faces.reshape(-1)
    b = faces[:, [1, 2, 0]].reshape(-1)
    directed = a.astype(np.int64) * (faces.max() + 1) + b
    if len(np.unique(directed)) != len(directed):
        return False
    undirected = np.minimum(a, b).astype(np.int64) * (faces.max() + 1) + np.maximum(a, b)
    _, counts = np.unique(undirected, return_counts=True)
    return bool(np.all(counts == 2))


def n_components(faces: np.ndarray, n_vertices: int) -> int:
    """Connected components of the face graph (through shared vertices)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rows = np.repeat(np.arange(len(faces)), 3)
    m = coo_matrix((np.ones(len(rows)), (rows, faces.ravel())),
                   shape=(len(faces), n_vertices)).tocsr()
    n, _ = connected_components(m @ m.T, directed=False)
    return int(n)


def _near_caps(verts, caps, tol, rim):
    """(V,) bool: vertices on a cap plane (within tol) inside its disc (plus rim mm)."""
    out = np.zeros(len(verts), dtype=bool)
    for cap in caps:
        rel = verts - cap.center
        dist = rel @ cap.normal
        radial = np.linalg.norm(rel - np.outer(dist, cap.normal), axis=1)
        out |= (np.abs(dist) < tol) & (radial < cap.radius + rim)
    return out


def taubin_smooth(verts, faces, fixed, iterations: int = 10, lam: float = 0.5,
                  mu: float = -0.53) -> np.ndarray:
    """Taubin lambda|mu smoothing (no shrinkage) of marching-cubes noise; `fixed` stay put."""
    from scipy.sparse import coo_matrix, diags

    n = len(verts)
    i = faces[:, [0, 1, 2, 1, 2, 0]].ravel()
    j = faces[:, [1, 2, 0, 0, 1, 2]].ravel()
    w = coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
    w.data[:] = 1.0
    w = diags(1.0 / np.maximum(np.asarray(w.sum(axis=1)).ravel(), 1)) @ w
    v = verts.copy()
    free = ~fixed
    for _ in range(iterations):
        for c in (lam, mu):
            v[free] += c * (w @ v - v)[free]
    return v


def _beyond_region(faces: np.ndarray, d: np.ndarray, core: np.ndarray) -> np.ndarray:
    """(F,) bool: faces with a vertex past the plane (d > 0), connected to `core` vertices."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from navigator.anatomy.model import face_adjacency

    past = (d[faces] > 0).any(axis=1)
    idx = np.nonzero(past)[0]
    if len(idx) == 0:
        return past
    adj = face_adjacency(faces)[idx]
    pos = np.full(len(faces), -1, dtype=np.int64)
    pos[idx] = np.arange(len(idx))
    rows = np.repeat(np.arange(len(idx)), 3)
    cols = pos[np.maximum(adj.ravel(), 0)]
    ok = (adj.ravel() >= 0) & (cols >= 0)
    g = coo_matrix((np.ones(ok.sum()), (rows[ok], cols[ok])), shape=(len(idx), len(idx)))
    _, lab = connected_components(g, directed=False)
    seeds = np.unique(lab[core[faces[idx]].any(axis=1)])
    out = np.zeros(len(faces), dtype=bool)
    out[idx[np.isin(lab, seeds)]] = True
    return out


def cut_caps(verts: np.ndarray, faces: np.ndarray, caps: list[Cap], h: float,
             snap: float | None = None):
    """Cut each tube end exactly at its cap plane and close it with a flat fan (mm).

    Everything past the plane near the cap is removed; vertices within `snap` mm of the
    plane (default 1e-3 h) are moved onto it first, so no sliver faces appear.
    """
    snap = 1e-3 * h if snap is None else snap
    for cap in caps:
        n_v = len(verts)
        allv = verts.copy()
        rel = allv - cap.center
        d = rel @ cap.normal
        dist = np.linalg.norm(rel, axis=1)
        d[np.abs(d) < snap] = 0.0
        allv[d == 0.0] -= np.outer(((allv - cap.center) @ cap.normal)[d == 0.0], cap.normal)
        # the faces past the plane that are connected to this end (not other vessels)
        fl = _beyond_region(faces, d, dist < 1.3 * cap.radius + 3 * h)
        fd = d[faces]
        drop = fl & (fd >= 0).all(axis=1)
        split = fl & (fd < 0).any(axis=1) & (fd > 0).any(axis=1)
        new_faces = []
        edge_pt = {}
        new_pts = []
        for f_i in np.nonzero(split)[0]:
            poly = []
            tri_v = faces[f_i]
            for k in range(3):
                a, b = int(tri_v[k]), int(tri_v[(k + 1) % 3])
                if d[a] <= 0:
                    poly.append(a)
                if (d[a] < 0 < d[b]) or (d[b] < 0 < d[a]):
                    key = (min(a, b), max(a, b))
                    if key not in edge_pt:
                        t = d[a] / (d[a] - d[b])
                        edge_pt[key] = n_v + len(new_pts)
                        new_pts.append(allv[a] + t * (allv[b] - allv[a]))
                    poly.append(edge_pt[key])
            for k in range(1, len(poly) - 1):
                new_faces.append((poly[0], poly[k], poly[k + 1]))
        keep = ~(drop | split)
        allv = np.vstack([allv] + ([np.array(new_pts)] if new_pts else []))
        faces = np.vstack([faces[keep]] + ([np.array(new_faces, np.int64)] if new_faces else []))
        # boundary edges on the plane -> fan to the cap centre, same orientation as the walls
        on = np.zeros(len(allv), dtype=bool)
        on[:n_v] = d == 0.0
        on[n_v:] = True
        loc = faces[on[faces].sum(axis=1) >= 2]
        a = loc.reshape(-1)
        b = loc[:, [1, 2, 0]].reshape(-1)
        m = len(allv) + 1
        both = on[a] & on[b]
        a, b = a[both], b[both]
        open_e = ~np.isin(b * m + a, a * m + b)
        centre_i = len(allv)
        fan = np.c_[b[open_e], a[open_e], np.full(open_e.sum(), centre_i)]
        allv = np.vstack([allv, cap.center])
        faces = np.vstack([faces, fan]).astype(np.int64)
        verts = allv
    return _clean(verts, faces)


def _mark_caps(verts, faces, caps, tol, rim):
    """(F,) bool: faces with all corners within `tol` of one cap plane, inside its disc
    (plus `rim` mm), facing out of it."""
    on_cap = np.full(len(verts), -1, dtype=np.int64)
    for c_i, cap in enumerate(caps):
        rel = verts - cap.center
        dist = rel @ cap.normal
        radial = np.linalg.norm(rel - np.outer(dist, cap.normal), axis=1)
        near = (np.abs(dist) < tol) & (radial < cap.radius + rim)
        on_cap[near] = c_i
    lab = on_cap[faces]
    same = (lab[:, 0] >= 0) & (lab[:, 0] == lab[:, 1]) & (lab[:, 1] == lab[:, 2])
    t = verts[faces]
    cr = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    nrm = cr / np.maximum(np.linalg.norm(cr, axis=1, keepdims=True), 1e-300)
    cap_n = np.array([c.normal for c in caps]) if caps else np.zeros((1, 3))
    aligned = np.einsum("ij,ij->i", nrm, cap_n[np.maximum(lab[:, 0], 0)]) > 0.9
    return same & aligned


def mesh_tubes(tubes: list[Tube], faces: int, h: float | None = None,
               h_max: float = 1.0, oversample: float = 2.0):
    """(vertices (V,3) mm, faces (F,3) int64, cap_faces (F,) bool, h mm) of a tube network.

    The grid spacing is chosen so marching cubes gives about `oversample * faces` faces,
    never coarser than `h_max` (which must resolve the thinnest tube). Pipeline: field ->
    marching cubes -> Taubin smoothing (removes the voxel staircase) -> exact flat caps cut
    at the planes -> quadric decimation to `faces` -> folded pairs flipped open.
    """
    from skimage.measure import marching_cubes

    if faces < 16:
        raise ValueError(f"faces={faces} is too few for a tube network (need >= 16)")
    area = surface_area_estimate(tubes)
    if h is None:
        # marching cubes gives about 2.2 faces per h^2 of surface (measured)
        h = min(h_max, float(np.sqrt(2.2 * area / (oversample * faces))))
        h = float(np.round(h, 4))
    blend = max(float(t.blend_mm) for t in tubes)
    band = blend + 3 * h
    field, origin = sdf_grid(tubes, h, band)
    verts, tri, _, _ = marching_cubes(field, 0.0, spacing=(h, h, h), allow_degenerate=False,
                                      method="lewiner")
    verts = verts.astype(np.float64) + origin
    tri = tri.astype(np.int64)
    verts, tri = _clean(verts, tri)
    if signed_volume(verts, tri) < 0:
        tri = tri[:, ::-1].copy()
    caps = tube_caps(tubes)
    verts = taubin_smooth(verts, tri, np.zeros(len(verts), dtype=bool))
    # cut exact caps, then decimate the walls with the rims held (and, below ~12k faces,
    # qslim keeping the vertices born on a cap on its plane)
    verts, tri = cut_caps(verts, tri, caps, h, snap=0.05 * h)
    verts, tri = decimate(verts, tri, faces, caps, h)
    tri = _unfold(verts, _flip_slivers(verts, tri, rel=1e-3))
    verts = np.ascontiguousarray(verts)
    cap_faces = _mark_caps(verts, tri, caps, tol=0.25 * h, rim=2 * h)
    return verts, np.ascontiguousarray(tri), cap_faces, h


def winding_numbers(verts: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) generalized winding number of each point (1 inside a closed outward mesh, 0 out)."""
    pts = np.atleast_2d(np.asarray(points, float))
    out = np.empty(len(pts))
    tri = verts[faces]
    for i, p in enumerate(pts):
        a, b, c = tri[:, 0] - p, tri[:, 1] - p, tri[:, 2] - p
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        det = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc
               + np.einsum("ij,ij->i", b, c) * la + np.einsum("ij,ij->i", c, a) * lb)
        out[i] = np.sum(2 * np.arctan2(det, den)) / (4 * np.pi)  # Van Oosterom-Strackee
    return out
