"""Built-in aortic arch phantoms (mm, LPS world frame), the paper's three variants.

The paper pairs the variants with arch types I, II, III; so do the takeoff angles here
(its failure analysis: Type I 65-90 deg ... Type III 25-45 deg; Type II in between).

- `classic` (Type I): BCA, LCCA, LSA separate from the top of the arch; arch-branch
  takeoff angles 65-90 deg.
- `bovine` (Type II): BCA and LCCA share one ostium, then part; 45-65 deg.
- `vertebral` (Type III, a taller ascending aorta): BCA and LCCA arise from the upward-
  curving part of the arch, the left vertebral artery directly from the arch between LCCA
  and LSA; all lean downstream, 25-45 deg.
In all three the BCA (6 mm radius, tapering to 4.5) splits into the RCCA (3.5 mm, 28 deg off
the BCA) and the RSA (4.5 mm, 72 deg); LCCA 3.5, LSA 5, vertebral 2 mm radius; ascending
aorta 15 mm, arch tapering to 12.5, descending 12.5 -> 11.5 mm over about 200 mm.

Geometry: each vessel is a centerline made of straight runs and circular turns (tangent
continuous) with a radius profile. The aorta lies in the arch plane spanned by +z and
u = (cos 40, sin 40, 0) (from anterior-right to posterior-left); the centre of the arch's
curvature is the world origin. The surface is the zero level of smoothly blended
(smooth-min) tube distance fields, flat-capped at every vessel end, meshed by marching
cubes and decimated to `faces` (see `_implicit.py`).

Takeoff angle alpha (deg): the angle between the parent's centerline tangent at the
branch origin, pointing downstream (aortic root -> descending aorta; along the BCA for
RCCA/RSA), and the branch's initial direction (its straight first run, which crosses the
parent wall and continues one branch diameter). 90 = perpendicular; small = the branch
leans downstream (Type III).

Landmarks: `ascending_aorta` (root cap centre), `descending_aorta` (distal cap centre, the
access), `start` (descending centerline one diameter above its distal end), `LCCA`/`RCCA`
(one centerline point one radius before the distal cap), and `BCA`, `LSA`, `RSA`,
`vertebral` as points every ~5 mm along the centerline from one branch diameter past the
ostium to one radius before the tip.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from navigator.anatomy.model import Anatomy
from navigator.errors import InputError

PHANTOMS = ("classic", "bovine", "vertebral")

_PHI = np.radians(40.0)
_U = np.array([np.cos(_PHI), np.sin(_PHI), 0.0])  # arch plane horizontal: ascending -> descending
_Z = np.array([0.0, 0.0, 1.0])
_X = np.array([1.0, 0.0, 0.0])  # patient left
_Y = np.array([0.0, 1.0, 0.0])  # posterior


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _path(p0, d0, moves, step: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(points (N,3), tangents (N,3)) of a tangent-continuous centerline, samples ~`step` mm.

    `moves`: ("line", length_mm) or ("turn", target_direction (3,), radius_mm): a circular
    arc turning the current direction toward the target direction.
    """
    p, d = np.asarray(p0, float), _unit(d0)
    pts, tans = [p.copy()], [d.copy()]
    for mv in moves:
        if mv[0] == "line":
            n = max(1, int(np.ceil(mv[1] / step)))
            for i in range(1, n + 1):
                pts.append(p + d * mv[1] * i / n)
                tans.append(d.copy())
            p = p + d * mv[1]
        else:
            target, rho = _unit(mv[1]), float(mv[2])
            ang = float(np.arccos(np.clip(d @ target, -1, 1)))
            if ang < 1e-9:
                continue
            side = _unit(target - (target @ d) * d)  # a x d0 in the derivation below
            n = max(2, int(np.ceil(rho * ang / step)))
            for i in range(1, n + 1):
                t = ang * i / n
                # p(t) = p0 + rho (d0 sin t + side (1 - cos t)), d(t) = d0 cos t + side sin t
                pts.append(p + rho * (d * np.sin(t) + side * (1 - np.cos(t))))
                tans.append(d * np.cos(t) + side * np.sin(t))
            p = pts[-1].copy()
            d = _unit(tans[-1])
    return np.array(pts), np.array([_unit(t) for t in tans])


def _arclength(pts: np.ndarray) -> np.ndarray:
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]


@dataclass(frozen=True)
class Vessel:
    """A centerline (N,3) mm with tangents, radii (N,) mm, its parent's name and caps."""

    name: str
    points: np.ndarray
    tangents: np.ndarray
    radii: np.ndarray
    parent: str | None
    cap_start: bool
    cap_end: bool
    blend_mm: float
    head: int = 0  # leading points buried in the parent, used for meshing only


def _aorta(asc_mm: float, tilt_deg: float, rho: float, desc_mm: float):
    """Aorta centerline: ascending run, arch turn of radius rho, descending run (mm)."""
    t = np.radians(tilt_deg)
    d0 = np.cos(t) * _Z + np.sin(t) * _U  # ascending leans toward the descending side
    moves = [("line", asc_mm), ("turn", -_Z, rho), ("line", desc_mm)]
    pts, tans = _path(np.zeros(3), d0, moves)
    # arch centre of curvature at the origin: it lies rho from the arch start along +u-ish
    start_arch = asc_mm * d0
    centre = start_arch + rho * (np.cos(t) * _U - np.sin(t) * _Z)  # the turn's side vector
    pts = pts - centre
    s = _arclength(pts)
    arch_end = asc_mm + rho * (np.pi - t)
    knots_s = [0.0, asc_mm, arch_end, s[-1]]
    knots_r = [15.0, 15.0, 12.5, 11.5]  # ascending 30 mm diameter, descending 25 -> 23 mm
    return pts, tans, np.interp(s, knots_s, knots_r)


def _branch_start(parent_pts, parent_tans, parent_r, i, alpha_deg, gamma_deg,
                  r_branch, blend_mm):
    """(p0, d): start point inside the parent and initial direction of a branch.

    The direction makes exactly `alpha_deg` with the parent's tangent at index `i`;
    `gamma_deg` swings it out of the arch plane around the tangent.
    """
    c, tan, R = parent_pts[i], parent_tans[i], parent_r[i]
    up = _Z - (_Z @ tan) * tan
    if np.linalg.norm(up) < 1e-6:
        up = _U - (_U @ tan) * tan
    up = _unit(up)
    side = np.cross(tan, up)
    g = np.radians(gamma_deg)
    n_hat = np.cos(g) * up + np.sin(g) * side
    a = np.radians(alpha_deg)
    d = np.cos(a) * tan + np.sin(a) * n_hat
    # start deep enough that the tube's rounded start stays out of the wall's fillet
    p0 = c + max(R - r_branch - 1.5 * blend_mm, 0.0) * n_hat
    return p0, d, R


def _first_run(p0, d, parent_center, R, r_branch, alpha_deg) -> float:
    """Length of the straight first run: to the parent wall, then one branch diameter."""
    off = float(np.linalg.norm(p0 - parent_center))
    to_wall = (R - off) / max(np.sin(np.radians(alpha_deg)), 0.2) + r_branch
    return to_wall + 2 * r_branch


def _index_at_angle(tans: np.ndarray, beta_deg: float) -> int:
    """Index on the aorta where the tangent has turned `beta_deg` from the ascending run."""
    turned = np.degrees(np.arccos(np.clip(tans @ tans[0], -1, 1)))
    return int(np.argmin(np.abs(turned - beta_deg) + 1e3 * (np.arange(len(tans)) < 2)))


# Per variant: aorta shape and, per arch branch, (origin: degrees turned along the arch,
# alpha_deg, gamma_deg). Radii in mm. Directions of later runs are world vectors.
_RIGHT, _LEFT, _UP = -_X, _X, _Z
_DESIGN = {
    "classic": dict(aorta=(45.0, 6.0, 32.0, 200.0),
                    BCA=(62.0, 80.0, 12.0), LCCA=(80.0, 86.0, -6.0), LSA=(98.0, 74.0, -12.0)),
    "bovine": dict(aorta=(45.0, 6.0, 32.0, 200.0),
                   BCA=(58.0, 62.0, 25.0), LCCA=(58.0, 48.0, -25.0), LSA=(92.0, 56.0, -12.0),
                   shared_origin=True),
    "vertebral": dict(aorta=(60.0, 2.0, 30.0, 190.0),
                      BCA=(25.0, 35.0, 15.0), LCCA=(58.0, 42.0, -15.0),
                      vertebral=(80.0, 42.0, 20.0), LSA=(100.0, 38.0, -10.0)),
}
_R = dict(BCA=6.0, RCCA=3.5, RSA=4.5, LCCA=3.5, LSA=5.0, vertebral=2.0)


def _ostium_blend(name: str, alpha_deg: float) -> float:
    """mm: fillet width where an arch branch meets the aorta (a funnel-shaped ostium),
    wider for acute takeoffs whose downstream crotch is narrow."""
    return max(_R[name], 4.0) * (1.0 + np.cos(np.radians(alpha_deg)))


def _vessels(kind: str) -> list[Vessel]:
    if kind not in _DESIGN:
        raise InputError(f"unknown phantom {kind!r}; choose one of {', '.join(PHANTOMS)}")
    des = _DESIGN[kind]
    ap, at, ar = _aorta(*des["aorta"])
    out = [Vessel("aorta", ap, at, ar, None, True, True, 0.0)]

    def arch_branch(name, later, origin=None):
        beta, alpha, gamma = des[name]
        r = _R[name]
        i = _index_at_angle(at, beta)
        p0, d, R = _branch_start(ap, at, ar, i, alpha, gamma, r, _ostium_blend(name, alpha))
        p0 = p0 if origin is None else origin
        run = _first_run(p0, d, ap[i], R, r, alpha)
        pts, tans = _path(p0, d, [("line", run)] + later)
        return pts, tans, i

    # BCA: first run, a turn up-right, to the bifurcation; tapered at its end
    bca_later = [("turn", _unit(_UP + 0.35 * _RIGHT), 20.0), ("line", 20.0)]
    bp, bt, _ = arch_branch("BCA", bca_later)
    s = _arclength(bp)
    br = np.interp(s, [0, 0.7 * s[-1], s[-1]], [_R["BCA"], _R["BCA"], _R["RSA"]])
    out.append(Vessel("BCA", bp, bt, br, "aorta", False, False, _ostium_blend("BCA", des["BCA"][1])))
    # RCCA and RSA from the BCA's end
    end, tan_end = bp[-1], bt[-1]
    up = _unit(_UP - (_UP @ tan_end) * tan_end)
    for name, alpha, later in (
        ("RCCA", 28.0, [("turn", _unit(_UP + 0.08 * _RIGHT), 40.0), ("line", 70.0)]),
        ("RSA", 72.0, [("turn", _unit(_RIGHT + 0.15 * _UP), 25.0), ("line", 25.0)]),
    ):
        r = _R[name]
        toward = _unit(_RIGHT - (_RIGHT @ tan_end) * tan_end) if name == "RSA" else up
        if name == "RCCA":  # the carotid leans the other way from the subclavian
            toward = _unit(-(_RIGHT - (_RIGHT @ tan_end) * tan_end) * 0.5 + up)
        d = np.cos(np.radians(alpha)) * tan_end + np.sin(np.radians(alpha)) * toward
        pts, tans = _path(end, d, [("line", 3 * r)] + later)
        # begin inside the BCA (kink buried in the BCA's rounded end) so that the child's
        # rounded start stays out of the fillet
        back = end - tan_end * (r + 0.8 * r)
        pts, tans = np.vstack([back, pts]), np.vstack([tan_end, tans])
        out.append(Vessel(name, pts, tans, np.full(len(pts), r), "BCA", False, True, 0.8 * r,
                          head=1))
    # LCCA: up, a little left
    shared = bp[0] if des.get("shared_origin") else None  # bovine: one ostium with the BCA
    lp, lt, _ = arch_branch("LCCA", [("turn", _unit(_UP + 0.2 * _LEFT), 40.0), ("line", 85.0)],
                            origin=shared)
    out.append(Vessel("LCCA", lp, lt, np.full(len(lp), _R["LCCA"]), "aorta", False, True,
                      0.8 * _R["LCCA"]))
    if "vertebral" in des:
        vp, vt, _ = arch_branch("vertebral", [("turn", _unit(_UP + 0.35 * _Y), 40.0), ("line", 70.0)])
        out.append(Vessel("vertebral", vp, vt, np.full(len(vp), _R["vertebral"]), "aorta",
                          False, True, _ostium_blend("vertebral", des["vertebral"][1])))
    # LSA: up-left, then turning out laterally to the left arm
    sp, st, _ = arch_branch("LSA", [("turn", _unit(_UP + 0.3 * _LEFT), 30.0), ("line", 15.0),
                                    ("turn", _unit(_LEFT + 0.25 * _UP), 30.0), ("line", 20.0)])
    out.append(Vessel("LSA", sp, st, np.full(len(sp), _R["LSA"]), "aorta", False, True,
                      0.8 * _R["LSA"]))
    return out


@lru_cache(maxsize=8)
def _vessels_cached(kind: str) -> tuple[Vessel, ...]:
    return tuple(_vessels(kind))


def phantom_centerlines(kind: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (points (N,3) mm, radii (N,) mm) of every vessel of a phantom, ~1 mm apart.

    Names: 'aorta' (aortic root -> distal descending end), 'BCA', 'RCCA', 'RSA', 'LCCA',
    'LSA' and, for 'vertebral', 'vertebral'; each branch from its origin (arch branches
    start inside the aortic lumen, RCCA and RSA at the BCA's end) to its distal end.
    """
    if kind not in PHANTOMS:
        raise InputError(f"unknown phantom {kind!r}; choose one of {', '.join(PHANTOMS)}")
    return {v.name: (v.points[v.head:].copy(), v.radii[v.head:].copy())
            for v in _vessels_cached(kind)}


def _ostium_index(v: Vessel, parent: Vessel) -> int:
    """First centerline index of `v` outside its parent's lumen (the wall crossing)."""
    for i, p in enumerate(v.points):
        d = np.linalg.norm(parent.points - p, axis=1)
        j = int(np.argmin(d))
        if d[j] > parent.radii[j]:
            return i
    return len(v.points) - 1


@lru_cache(maxsize=8)
def _beyond_ostia(kind: str) -> tuple[tuple[str, np.ndarray, np.ndarray, np.ndarray], ...]:
    """(name, points, radii, arc length from the ostium) per vessel, each branch from its
    ostium on."""
    vs = {v.name: v for v in _vessels_cached(kind)}
    out = []
    for v in vs.values():
        i0 = 0 if v.parent is None else _ostium_index(v, vs[v.parent])
        out.append((v.name, v.points[i0:], v.radii[i0:], _arclength(v.points[i0:])))
    return tuple(out)


def vessel_at(kind: str, point) -> tuple[str, float]:
    """(vessel, depth_mm): the phantom vessel whose centerline is nearest `point` (3,) mm
    relative to its radius, and the arc length from its ostium (its wall crossing) to the
    nearest centerline point there (the aorta: from the root). A branch counts only from
    its ostium on: its centerline starts inside the parent's lumen, where a tip beside the
    ostium would otherwise read as inside the branch."""
    if kind not in PHANTOMS:
        raise InputError(f"unknown phantom {kind!r}; choose one of {', '.join(PHANTOMS)}")
    p = np.asarray(point, float).reshape(3)
    best = (np.inf, "", 0.0)
    for name, pts, radii, arc in _beyond_ostia(kind):
        d = np.linalg.norm(pts - p, axis=1)
        i = int(np.argmin(d))
        if d[i] / radii[i] < best[0]:
            best = (d[i] / radii[i], name, float(arc[i]))
    return best[1], best[2]


SHARED_OSTIUM_MM = 2.0  # arch branches whose centerlines start this close share an ostium


def shared_ostium(kind: str, target: str, near_mm: float = 3.0, far_mm: float = 15.0):
    """(point (3,), target_dir (3,), other_dirs (K, 3)) mm / unit: where the arch branch on
    the way to `target` ("LCCA" or "RCCA") leaves the aorta through one ostium with K >= 1
    other arch branches (bovine: the BCA and the LCCA), and each branch's initial direction
    (its centerline from near_mm to far_mm); None where no other branch shares it."""
    vs = {v.name: v for v in _vessels_cached(kind)}
    name = target.upper()
    while vs[name].parent not in (None, "aorta"):
        name = vs[name].parent

    def start(v):
        return v.points[v.head]

    def direction(v):
        p = v.points[v.head:]
        s = _arclength(p)
        d = p[np.searchsorted(s, far_mm)] - p[np.searchsorted(s, near_mm)]
        return d / np.linalg.norm(d)

    mine = vs[name]
    others = [v for v in vs.values() if v.parent == "aorta" and v.name != name
              and np.linalg.norm(start(v) - start(mine)) <= SHARED_OSTIUM_MM]
    if not others:
        return None
    return start(mine).copy(), direction(mine), np.array([direction(v) for v in others])


def branch_takeoff(kind: str) -> dict[str, tuple[float, float]]:
    """branch -> (alpha_deg, radius_mm): takeoff angle (module docstring) and branch radius."""
    vs = {v.name: v for v in _vessels_cached(kind)}
    out = {}
    for v in vs.values():
        if v.parent is None:
            continue
        par = vs[v.parent]
        j = int(np.argmin(np.linalg.norm(par.points - v.points[0], axis=1)))
        tan = par.tangents[j]
        i0 = _ostium_index(v, par)
        s = _arclength(v.points)
        i1 = int(np.searchsorted(s, s[i0] + 2 * v.radii[i0]))
        i1 = min(i1, len(s) - 1)
        d = _unit(v.points[i1] - v.points[i0])
        alpha = float(np.degrees(np.arccos(np.clip(d @ tan, -1, 1))))
        out[v.name] = (alpha, float(v.radii[i0]))
    return out


def _landmarks(vs: dict[str, Vessel]) -> dict[str, np.ndarray]:
    ao = vs["aorta"]
    s = _arclength(ao.points)
    d_end = 2 * ao.radii[-1]
    i_start = int(np.searchsorted(s, s[-1] - d_end))
    marks = {
        "ascending_aorta": ao.points[:1],
        "descending_aorta": ao.points[-1:],
        "start": ao.points[i_start:i_start + 1],
    }
    for name, v in vs.items():
        if v.parent is None:
            continue
        sv = _arclength(v.points)
        r_end = v.radii[-1]
        tip = np.array([np.interp(sv[-1] - r_end, sv, v.points[:, k]) for k in range(3)])
        if name in ("LCCA", "RCCA"):
            marks[name] = tip[None]
            continue
        par = vs[v.parent]
        i0 = _ostium_index(v, par)
        s0 = sv[i0] + 2 * v.radii[i0]
        s1 = sv[-1] - (r_end if v.cap_end else 0.0)
        n = max(3, int(np.ceil((s1 - s0) / 5.0)) + 1)
        ss = np.linspace(s0, s1, n)
        marks[name] = np.stack([np.interp(ss, sv, v.points[:, k]) for k in range(3)], axis=1)
    return marks


def _tubes(vs: tuple[Vessel, ...]):
    from navigator.anatomy._implicit import Tube

    return [Tube(v.points, v.radii, v.cap_start, v.cap_end, v.blend_mm) for v in vs]


@lru_cache(maxsize=32)
def build_phantom(kind: str, faces: int = 1000) -> Anatomy:
    """The `kind` phantom (one of PHANTOMS) with about `faces` faces (+-10%), annotated.

    Watertight, one component, outward normals, caps marked; deterministic. Cached per
    process on (kind, faces): the same frozen object comes back.
    """
    from navigator.anatomy._implicit import mesh_tubes

    if kind not in PHANTOMS:
        raise InputError(f"unknown phantom {kind!r}; choose one of {', '.join(PHANTOMS)}")
    faces = int(faces)
    if not 200 <= faces <= 2_000_000:
        raise InputError(f"--faces {faces} is out of range: use 200 .. 2000000 "
                         f"(default 1000)")
    vs = _vessels_cached(kind)
    r_min = min(float(v.radii.min()) for v in vs)
    # grid fine enough for the thinnest vessel (coarser when the result is coarse anyway)
    h_max = min(1.2, (0.6 if faces <= 5000 else 0.45) * r_min)
    v, f, caps, _ = mesh_tubes(_tubes(vs), faces, h_max=h_max)
    marks = _landmarks({x.name: x for x in vs})
    return Anatomy(v, f, marks, caps, name=kind, source=f"phantom:{kind}:faces={faces}")
