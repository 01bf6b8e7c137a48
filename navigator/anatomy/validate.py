"""Diagnose and repair vessel meshes and their annotations before the planner sees them.

Every check returns `Finding`s (severity "error" | "warning" | "info", a stable `code`, a
message naming the file) instead of raising, so `navigator anatomy check` can print them
all; `io.load` raises one `InputError` listing the errors.

Definitions used throughout:
- components: faces connected across manifold edges (edges with exactly two faces), the
  way a surface walk sees the mesh. Components under `DEBRIS_FACES` faces are "debris".
- non-manifold edge: an edge shared by three or more faces.
- open end: a closed loop of boundary edges (edges with one face) of a non-debris component;
  loops under `HOLE_EDGES` edges are reported as small holes (both are closed by `--cap`).
- cap faces (`detect_caps`): a planar cluster of at least `MIN_CAP_FACES` faces (adjacent
  normals within 1 degree, all corners within 1e-4 of the mesh diagonal of the cluster
  plane) whose outline is one closed loop, that meets the rest of the mesh at a crease
  (mean angle between normals across the outline >= 30 degrees) and is round (isoperimetric
  ratio 4 pi A / P^2 >= 0.6) and spans the lumen (from half its radius rho = 2A/P inside,
  the wall is within 2.5 rho in 8 directions parallel to it). This is how a vessel end cut flat and closed looks; a flat
  patch on a tube wall fails the crease, roundness or spanning test.
- capping (`cap_open_ends`): each open-end loop is closed by a fan of triangles from the
  loop's centroid, wound to agree with the wall, and marked as cap faces.
- orientation: the signed volume of the (virtually capped) mesh; negative means the
  normals point into the lumen, which `orient_outward` fixes by flipping every face.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

DEBRIS_FACES = 10
HOLE_EDGES = 6  # boundary loops with fewer edges are reported as holes, not vessel ends
_COS_PLANAR = np.cos(np.radians(1.0))
_MEAN_CREASE_DEG = 30.0
MIN_CAP_FACES = 4


@dataclass(frozen=True)
class Finding:
    """One diagnosis: severity "error" (planner cannot use it), "warning" (repaired), "info"."""

    severity: str
    code: str
    message: str

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class MeshReport:
    """What `inspect_mesh` measured (mm)."""

    source: str
    n_vertices: int
    n_faces: int
    extents: tuple[float, float, float]
    watertight: bool
    components: list[int]  # faces per component, largest first
    non_manifold_edges: int
    degenerate_faces: int
    open_ends: list[dict]  # {"edges", "centre", "perimeter_mm"}
    cap_faces: int
    signed_volume: float
    inconsistent_edges: int
    findings: list[Finding] = field(default_factory=list)
    cap_mask: np.ndarray | None = field(default=None, repr=False)  # (F,) detected caps

    def to_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k not in ("findings", "cap_mask")}
        d["findings"] = [f.to_dict() for f in self.findings]
        return d


# --- topology ----------------------------------------------------------------------------

def edge_table(faces: np.ndarray):
    """Undirected edges: (unique (E,2), edge id per face-edge (3F,), faces per edge (E,))."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    lo, hi = np.minimum(e[:, 0], e[:, 1]), np.maximum(e[:, 0], e[:, 1])
    base = int(hi.max()) + 1 if len(hi) else 1
    key, inv, cnt = np.unique(lo * base + hi, return_inverse=True, return_counts=True)
    return np.stack([key // base, key % base], axis=1), inv.reshape(-1), cnt


def component_labels(faces: np.ndarray) -> np.ndarray:
    """(F,) component id per face, ids ordered by size (0 = largest); see module docstring."""
    n = len(faces)
    if n == 0:
        return np.zeros(0, np.int64)
    _, inv, cnt = edge_table(faces)
    fid = np.tile(np.arange(n), 3)
    order = np.argsort(inv, kind="stable")
    man = np.nonzero(cnt == 2)[0]
    start = np.searchsorted(inv[order], man)
    a, b = fid[order[start]], fid[order[start + 1]]
    g = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    sizes = np.bincount(lab)
    rank = np.empty_like(sizes)
    rank[np.argsort(-sizes, kind="stable")] = np.arange(len(sizes))
    return rank[lab]


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Closed loops of boundary edges, each an ordered vertex array following the faces' winding."""
    if len(faces) == 0:
        return []
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    _, inv, cnt = edge_table(faces)
    directed = e[cnt[inv] == 1]
    nxt: dict[int, list[int]] = {}
    for a, b in directed:
        nxt.setdefault(int(a), []).append(int(b))
    loops = []
    while nxt:
        start = next(iter(nxt))
        loop, v = [start], start
        while True:
            outs = nxt.get(v)
            if not outs:
                break
            w = outs.pop()
            if not outs:
                del nxt[v]
            if w == start:
                loops.append(np.array(loop))
                break
            loop.append(w)
            v = w
    return loops


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((F,3) unit normals (zero when degenerate), (F,) areas mm^2)."""
    t = vertices[faces]
    c = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    n = np.linalg.norm(c, axis=1)
    return np.divide(c, n[:, None], out=np.zeros_like(c), where=n[:, None] > 0), 0.5 * n


def degenerate_faces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) bool: repeated corner indices or area below 1e-10 of the squared mesh diagonal."""
    _, area = face_normals(vertices, faces)
    diag = float(np.linalg.norm(np.ptp(vertices, axis=0))) if len(vertices) else 1.0
    rep = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    return rep | (area <= 1e-10 * diag * diag)


def inconsistent_edges(faces: np.ndarray) -> int:
    """Manifold edges whose two faces run the same direction (winding disagrees)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    _, inv, cnt = edge_table(faces)
    fwd = (e[:, 0] < e[:, 1]).astype(np.int64)
    s = np.bincount(inv, weights=fwd, minlength=len(cnt))
    return int(np.sum((cnt == 2) & (s != 1)))


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """mm^3 of the mesh with its open ends virtually closed by centroid fans."""
    t = vertices[faces]
    vol = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0
    for loop in boundary_loops(faces):
        c = vertices[loop].mean(axis=0)
        a, b = vertices[loop], vertices[np.roll(loop, -1)]
        # the cap runs opposite to the boundary edge direction: (b, a, c)
        vol += np.einsum("ij,ij->i", b, np.cross(a, np.broadcast_to(c, a.shape))).sum() / 6.0
    return float(vol)


# --- caps --------------------------------------------------------------------------------

def detect_caps(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) bool: faces of flat end caps (see the module docstring for the criteria)."""
    n_f = len(faces)
    caps = np.zeros(n_f, dtype=bool)
    if n_f == 0:
        return caps
    normals, area = face_normals(vertices, faces)
    _, inv, cnt = edge_table(faces)
    fid = np.tile(np.arange(n_f), 3)
    order = np.argsort(inv, kind="stable")
    man = np.nonzero(cnt == 2)[0]
    start = np.searchsorted(inv[order], man)
    a, b = fid[order[start]], fid[order[start + 1]]
    cos = np.einsum("ij,ij->i", normals[a], normals[b])
    flat = cos >= _COS_PLANAR
    g = coo_matrix((np.ones(flat.sum()), (a[flat], b[flat])), shape=(n_f, n_f))
    _, lab = connected_components(g, directed=False)
    # per face-edge: the neighbour across it (-1 if none) and the crease cosine
    nb = np.full(3 * n_f, -1, dtype=np.int64)
    fe_cos = np.ones(3 * n_f)
    ea, eb = order[start], order[start + 1]  # face-edge slots of each manifold edge
    nb[ea], nb[eb] = b, a
    fe_cos[ea], fe_cos[eb] = cos, cos
    own = np.tile(np.arange(n_f), 3)
    outline = (nb < 0) | (lab[np.maximum(nb, 0)] != lab[own])
    crease = np.where(outline, np.degrees(np.arccos(np.clip(fe_cos, -1, 1))), 0.0)
    n_out = np.bincount(lab[own], weights=outline, minlength=lab.max() + 1)
    sum_crease = np.bincount(lab[own], weights=crease, minlength=lab.max() + 1)
    sizes = np.bincount(lab)
    cand = np.nonzero((sizes >= MIN_CAP_FACES) & (sizes <= n_f // 2) & (n_out >= 4)
                      & (sum_crease >= _MEAN_CREASE_DEG * n_out))[0]
    diag = float(np.linalg.norm(np.ptp(vertices, axis=0)))
    members = np.argsort(lab, kind="stable")
    first = np.searchsorted(lab[members], cand)
    for cl, f0 in zip(cand, first):
        fs = members[f0:f0 + sizes[cl]]
        nrm = (normals[fs] * area[fs, None]).sum(axis=0)
        if np.linalg.norm(nrm) == 0:
            continue
        nrm /= np.linalg.norm(nrm)
        pts = vertices[np.unique(faces[fs])]
        if np.abs((pts - pts.mean(axis=0)) @ nrm).max() > 1e-4 * diag:
            continue
        loops = sorted(boundary_loops(faces[fs]), key=len)
        if not loops or len(loops[-1]) < 0.8 * sum(len(lp) for lp in loops):
            continue
        loop = vertices[loops[-1]]
        perim = np.linalg.norm(loop - np.roll(loop, -1, axis=0), axis=1).sum()
        if 4 * np.pi * area[fs].sum() / perim**2 < 0.6:
            continue
        if not _spans_lumen(vertices[faces], fs, normals, area, nrm, perim):
            continue
        caps[fs] = True
    return caps


def _spans_lumen(tri, fs, normals, area, nrm, perim) -> bool:
    """True when the patch closes the vessel: from half its radius rho = 2A/P inside it, the
    wall is within 2.5 rho in all 8 directions parallel to it (a wall patch sees the vessel
    run on along its axis)."""
    from navigator.anatomy.regions import _first_hit

    rho = 2.0 * area[fs].sum() / perim
    c = (tri[fs].mean(axis=1) * area[fs, None]).sum(axis=0) / area[fs].sum()
    x = c - 0.5 * rho * nrm
    reach = 2.5 * rho  # only faces whose bounding box meets the cube of this half-size matter
    tri = tri[np.all((tri.min(axis=1) <= x + reach) & (tri.max(axis=1) >= x - reach), axis=1)]
    e1 = np.cross(nrm, [1.0, 0.0, 0.0] if abs(nrm[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(nrm, e1)
    for ang in np.arange(8) * np.pi / 4:
        u = np.cos(ang) * e1 + np.sin(ang) * e2
        if _first_hit(tri, x, u, -1) > 2.5 * rho:
            return False
    return True


def cap_open_ends(vertices: np.ndarray, faces: np.ndarray):
    """Close every boundary loop with a centroid fan: (vertices, faces, cap (F',) bool, n_loops).

    Fans of loops with at least `HOLE_EDGES` edges (vessel ends) are marked as caps; fans
    filling smaller holes are wall.
    """
    loops = [lp for lp in boundary_loops(faces) if len(lp) >= 3]
    V, F = [vertices], [faces]
    n_v = len(vertices)
    for lp in loops:
        c = vertices[lp].mean(axis=0)
        V.append(c[None])
        nxt = np.roll(lp, -1)
        # boundary edge (a -> b) of the wall; the cap face runs (b, a, c)
        F.append(np.stack([nxt, lp, np.full(len(lp), n_v)], axis=1))
        n_v += 1
    caps = np.zeros(sum(len(f) for f in F), dtype=bool)
    at = len(faces)
    for lp in loops:  # small holes are filled as wall, only vessel ends become caps
        caps[at:at + len(lp)] = len(lp) >= HOLE_EDGES
        at += len(lp)
    return np.concatenate(V), np.concatenate(F).astype(np.int64), caps, len(loops)


def keep_largest(faces: np.ndarray, caps: np.ndarray | None = None):
    """(faces of the largest component, its cap flags, number of faces removed)."""
    lab = component_labels(faces)
    keep = lab == 0
    return faces[keep], (None if caps is None else caps[keep]), int((~keep).sum())


def orient_outward(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, bool]:
    """(faces wound so the normals point out of the lumen, whether they were flipped)."""
    if signed_volume(vertices, faces) < 0:
        return faces[:, ::-1].copy(), True
    return faces, False


# --- the mesh diagnosis -----------------------------------------------------------------

def _at(p) -> str:
    return "(" + ", ".join(f"{x:.1f}" for x in p) + ")"


def inspect_mesh(vertices: np.ndarray, faces: np.ndarray, source: str) -> MeshReport:
    """Measure the mesh and list its problems; vertices mm (V,3), faces (F,3) int64."""
    out: list[Finding] = []
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    V = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    finite = np.all(np.isfinite(V), axis=1)
    if not finite.all():
        bad = np.nonzero(~finite)[0]
        out.append(Finding("error", "non_finite_vertices",
                           f"{source}: {len(bad)} vertices have NaN or infinite coordinates "
                           f"(first: vertex {bad[0]}); fix or delete them in a mesh editor"))
        used_bad = np.isin(F, bad).any(axis=1)
        F = F[~used_bad]
        V = np.where(finite[:, None], V, 0.0)
    ext = tuple(float(x) for x in (np.ptp(V[np.unique(F)], axis=0) if len(F) else np.zeros(3)))
    deg = degenerate_faces(V, F) if len(F) else np.zeros(0, bool)
    lab = component_labels(F)
    sizes = np.bincount(lab).tolist() if len(F) else []
    _, _, cnt = edge_table(F) if len(F) else (None, None, np.zeros(0, int))
    n_nm = int(np.sum(cnt > 2))
    n_incons = inconsistent_edges(F) if len(F) else 0
    body = F[np.isin(lab, np.nonzero(np.array(sizes) >= DEBRIS_FACES)[0])] if len(F) else F
    loops = boundary_loops(body) if len(body) else []
    ends = []
    for lp in loops:
        P = V[lp]
        ends.append({"edges": len(lp), "centre": [round(float(x), 3) for x in P.mean(axis=0)],
                     "perimeter_mm": round(float(np.linalg.norm(P - np.roll(P, -1, 0), axis=1).sum()), 3)})
    caps = detect_caps(V, F) if len(F) and not loops else np.zeros(len(F), bool)
    vol = signed_volume(V, F) if len(F) else 0.0
    watertight = bool(len(F)) and bool(np.all(cnt == 2))

    if deg.any():
        i = np.nonzero(deg)[0]
        where = "all in debris components (--keep-largest removes them)" if np.all(lab[i] > 0) \
            else "fix them in a mesh editor (e.g. Blender: Mesh > Clean Up > Degenerate Dissolve)"
        out.append(Finding("error", "degenerate_faces",
                           f"{source}: {len(i)} degenerate faces (zero area or repeated corners; "
                           f"first: face {i[0]} at {_at(V[F[i[0]]].mean(axis=0))}); {where}"))
    if len(sizes) > 1:
        small = sum(1 for s in sizes[1:] if s < DEBRIS_FACES)
        out.append(Finding("error", "components",
                           f"{source}: {len(sizes)} separate components (faces: "
                           f"{', '.join(map(str, sizes[:8]))}{', ...' if len(sizes) > 8 else ''}; "
                           f"{small} debris under {DEBRIS_FACES} faces); the planner needs one "
                           "connected lumen: use --keep-largest to keep the largest"))
    if n_nm:
        ue, inv_e, _ = edge_table(F)
        nm = np.nonzero(cnt > 2)[0]
        main = F[lab == 0]
        _, _, cnt_main = edge_table(main)
        ue_main = edge_table(main)[0]
        key = lambda u: u[:, 0] * (len(V) + 1) + u[:, 1]
        in_main = np.isin(key(ue[nm]), key(ue_main[cnt_main > 2]))
        where = "; ".join(_at(V[ue[e]].mean(axis=0)) for e in nm[:4])
        tail = (f"{int(in_main.sum())} of them within the largest component"
                + (f", {len(nm) - int(in_main.sum())} go away with the debris (--keep-largest)"
                   if len(sizes) > 1 else ""))
        out.append(Finding("error", "non_manifold_edges",
                           f"{source}: {n_nm} non-manifold edges (shared by 3 or more faces) at "
                           f"{where}{' ...' if len(nm) > 4 else ''}; {tail}; repair the mesh "
                           "(e.g. Blender: Select > All by Trait > Non Manifold)"))
    if loops:
        big = [e for e in ends if e["edges"] >= HOLE_EDGES]
        small = [e for e in ends if e["edges"] < HOLE_EDGES]
        desc = "; ".join(f"{e['edges']} edges around {_at(e['centre'])}" for e in big[:6])
        parts = []
        if big:
            parts.append(f"{len(big)} open ends [{desc}]")
        if small:
            parts.append(f"{len(small)} small holes (under {HOLE_EDGES} edges, at "
                         + ", ".join(_at(e["centre"]) for e in small[:4]) + ")")
        out.append(Finding("error", "open_ends",
                           f"{source}: {' and '.join(parts)}; the lumen must be closed: use "
                           "--cap to close them with marked cap faces"))
    if n_incons:
        out.append(Finding("error", "inconsistent_winding",
                           f"{source}: {n_incons} edges where neighbouring faces disagree in "
                           "winding; recalculate normals in a mesh editor"))
    if len(F) and max(ext) < 1.0:
        out.append(Finding("error", "units",
                           f"{source}: the mesh is only {max(ext):.3g} units across; it looks like "
                           "metres while millimetres were expected: load it with --units m"))
    if len(F) and watertight and not caps.any():
        out.append(Finding("info", "no_flat_caps",
                           f"{source}: no flat end caps found; its closed ends count as vessel "
                           "wall (a wire reaching them stops there)"))
    if len(F) and not loops and vol < 0:
        out.append(Finding("info", "inward_normals",
                           f"{source}: face normals point into the lumen (signed volume "
                           f"{vol:.0f} mm^3)"))
    return MeshReport(source=source, n_vertices=int(len(np.unique(F))) if len(F) else 0,
                      n_faces=int(len(F)), extents=ext, watertight=watertight,
                      components=sizes, non_manifold_edges=n_nm, degenerate_faces=int(deg.sum()),
                      open_ends=ends, cap_faces=int(caps.sum()), signed_volume=vol,
                      inconsistent_edges=n_incons, findings=out, cap_mask=caps)
