"""Scripted tool shapes for rendering: wire and catheter polylines along a vessel centerline.

Used by the benchmark, the `sim:` source and the tests. A guidewire follows the centerline
offset toward the outer wall and ends in a pre-bent tip; the catheter follows the same
path and ends `gap_mm` behind the wire tip. Also a small swept-tube anatomy for tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from navigator.anatomy.model import Anatomy


@dataclass(frozen=True)
class ToolPose:
    """World polylines (mm), base to tip."""

    guidewire: np.ndarray   # (N, 3)
    catheter: np.ndarray    # (M, 3)


def resample(poly: np.ndarray, step_mm: float = 1.0) -> np.ndarray:
    """(K,3) polyline -> (N,3) points every `step_mm` of arc length (ends kept)."""
    poly = np.asarray(poly, dtype=np.float64)
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(np.ceil(s[-1] / step_mm)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, poly[:, k]) for k in range(3)], axis=1)


def arc_length(poly: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum())


def _smooth(poly: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or len(poly) < 3:
        return poly
    k = np.ones(window) / window
    pad = np.pad(poly, ((window // 2, window // 2), (0, 0)), mode="edge")
    return np.stack([np.convolve(pad[:, j], k, mode="valid")[: len(poly)] for j in range(3)], axis=1)


def wall_offset_path(centerline: np.ndarray, radius_mm: np.ndarray | float, fraction: float = 0.5,
                     step_mm: float = 1.0) -> np.ndarray:
    """(N,3): the centerline pushed `fraction` of the local radius toward the outer wall of
    each bend (away from the centre of curvature), as a wire rides the outer curve."""
    c = resample(centerline, step_mm)
    r = np.broadcast_to(np.asarray(radius_mm, dtype=np.float64), (len(c),)) if np.ndim(radius_mm) == 0 \
        else np.interp(np.linspace(0, 1, len(c)), np.linspace(0, 1, len(radius_mm)), radius_mm)
    cs = _smooth(c, 9)
    acc = np.gradient(np.gradient(cs, axis=0), axis=0)       # points toward the centre of curvature
    tang = np.gradient(cs, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-12)
    acc -= (acc * tang).sum(1, keepdims=True) * tang
    acc = _smooth(acc, 15)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    outward = -np.divide(acc, norm, out=np.zeros_like(acc), where=norm > 1e-6)
    # fade the offset in where the path is straight (curvature small)
    kappa = norm[:, 0] / step_mm ** 2
    weight = np.clip(kappa * 40.0, 0.0, 1.0)
    ramp = np.clip(np.minimum(np.arange(len(c)), np.arange(len(c))[::-1]) / (10.0 / step_mm), 0.0, 1.0)
    weight = weight * ramp                                    # no offset artefacts at the ends
    return c + (fraction * r * weight)[:, None] * outward


def bent_tip(path: np.ndarray, tip_length_mm: float, bend_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """Replace the last `tip_length_mm` of `path` with a circular pre-bent tip (angle `bend_deg`)."""
    path = np.asarray(path, dtype=np.float64)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    if s[-1] <= tip_length_mm + 1e-6 or bend_deg == 0:
        return path
    k0 = int(np.searchsorted(s, s[-1] - tip_length_mm))
    base = path[: k0 + 1]
    t = path[k0] - path[max(k0 - 3, 0)]
    t /= max(np.linalg.norm(t), 1e-12)
    ref = np.array([0.0, 1.0, 0.0]) if abs(t[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n1 = np.cross(t, ref)
    n1 /= np.linalg.norm(n1)
    n2 = np.cross(t, n1)
    a = np.radians(roll_deg)
    n = np.cos(a) * n1 + np.sin(a) * n2
    theta = np.radians(bend_deg)
    rad = tip_length_mm / theta
    m = max(4, int(np.ceil(tip_length_mm / 0.5)))
    phi = np.linspace(0.0, theta, m + 1)[1:]
    arc = base[-1] + rad * (np.sin(phi)[:, None] * t + (1 - np.cos(phi))[:, None] * n)
    return np.concatenate([base, arc])


def tool_pose(path: np.ndarray, insertion_mm: float, gap_mm: float = 25.0, tip_length_mm: float = 12.0,
              bend_deg: float = 35.0, roll_deg: float = 0.0) -> ToolPose:
    """Wire inserted `insertion_mm` along `path` (1 mm samples), pre-bent tip; catheter ends
    `gap_mm` behind the wire tip (gap <= 0: catheter tip at or beyond the wire tip, wire hidden).
    Only the part of the tip outside the catheter is bent (the catheter straightens the rest)."""
    n = int(np.clip(round(insertion_mm), 2, len(path)))
    free = float(np.clip(gap_mm, 0.0, tip_length_mm))
    wire = path[:n] if free <= 0.5 else bent_tip(path[:n], free, bend_deg * free / tip_length_mm, roll_deg)
    m = int(np.clip(round(insertion_mm - gap_mm), 2, len(path)))
    cath = path[:m]
    return ToolPose(guidewire=wire, catheter=cath)


def tube_anatomy(centerline: np.ndarray, radius_mm: float, sides: int = 24, step_mm: float = 3.0,
                 name: str = "tube") -> Anatomy:
    """A closed tube swept along a polyline (caps marked), normals out of the lumen."""
    c = resample(centerline, step_mm)
    tang = np.gradient(c, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    ref = np.array([0.0, 1.0, 0.3])
    # rotation-minimising frames
    n1 = np.cross(tang[0], ref)
    n1 /= np.linalg.norm(n1)
    frames = []
    for t in tang:
        n1 = n1 - (n1 @ t) * t
        n1 /= np.linalg.norm(n1)
        frames.append((n1, np.cross(t, n1)))
    ang = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    verts = []
    for p, (a, b) in zip(c, frames):
        verts.append(p + radius_mm * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b))
    v = np.concatenate(verts + [c[:1], c[-1:]])
    nr = len(c)
    faces = []
    for i in range(nr - 1):
        for j in range(sides):
            a0, a1 = i * sides + j, i * sides + (j + 1) % sides
            b0, b1 = a0 + sides, a1 + sides
            faces += [[a0, b0, a1], [a1, b0, b1]]
    nwall = len(faces)
    c0, c1 = len(v) - 2, len(v) - 1
    for j in range(sides):
        faces.append([c0, (j + 1) % sides, j])
        last = (nr - 1) * sides
        faces.append([c1, last + j, last + (j + 1) % sides])
    f = np.array(faces, dtype=np.int64)
    import trimesh

    mesh = trimesh.Trimesh(v, f, process=False)
    trimesh.repair.fix_winding(mesh)        # flips faces in place, order kept
    f = np.asarray(mesh.faces, dtype=np.int64)
    caps = np.zeros(len(f), dtype=bool)
    caps[nwall:] = True
    anat = Anatomy(vertices=v, faces=f, cap_faces=caps, name=name, source="imaging.scenes.tube_anatomy",
                   landmarks={"descending_aorta": c[:1], "ascending_aorta": c[-1:]})
    if anat.signed_volume < 0:
        anat = Anatomy(vertices=v, faces=f[:, ::-1].copy(), cap_faces=caps, name=name, source=anat.source,
                       landmarks=anat.landmarks)
    return anat


def demo_arch_centerline() -> np.ndarray:
    """An arch-like path (LPS mm): up the descending aorta, over the arch, up a carotid."""
    t = np.linspace(0, 0.6 * np.pi, 40)
    arch = np.stack([30 * np.cos(t), 10 * np.sin(t), 40 * np.sin(t)], axis=1)   # left (+x) over the top
    down = np.stack([np.full(20, 30.0), np.zeros(20), np.linspace(-80, 0, 20, endpoint=False)], axis=1)
    e = arch[-1]
    up = e + np.linspace(0, 1, 25)[1:, None] * (np.array([-15.0, 5.0, 110.0]) - e)
    return np.concatenate([down, arch, up])


def phantom_wire_path(kind: str, target: str, wall_fraction: float = 0.5,
                      step_mm: float = 1.0) -> np.ndarray:
    """(N, 3) mm: a wire route through phantom `kind` from the descending aorta's distal end
    over the arch into `target` ('LCCA' or 'RCCA', via the BCA), offset toward the outer wall."""
    from navigator.anatomy.phantoms import phantom_centerlines

    cl = phantom_centerlines(kind)
    ao, aor = cl["aorta"]                      # root -> descending end
    tgt = target.upper()
    if tgt == "LCCA":
        chain = [cl["LCCA"]]
    elif tgt == "RCCA":
        chain = [cl["BCA"], cl["RCCA"]]
    else:
        raise ValueError(f"target {target!r}: use LCCA or RCCA")
    j = int(np.argmin(np.linalg.norm(ao - chain[0][0][0], axis=1)))
    pts = [ao[::-1][: len(ao) - j]]
    rad = [aor[::-1][: len(ao) - j]]
    for p, r in chain:
        pts.append(p)
        rad.append(r)
    cen = np.concatenate(pts)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(cen, axis=0), axis=1) > 1e-6])
    return wall_offset_path(cen[keep], np.concatenate(rad)[keep], wall_fraction, step_mm)


def view_points(anatomy: Anatomy) -> np.ndarray:
    """(K, 3) mm: the vertices at or above the aortic root (the arch and its branches),
    whose bounding-box centre is where the default view puts the isocentre."""
    v = anatomy.vertices
    if "ascending_aorta" in anatomy.landmarks:
        z0 = anatomy.landmarks["ascending_aorta"][0, 2]
        sel = v[v[:, 2] >= z0 - 5.0]
        if len(sel) >= 4:
            return sel
    return v
