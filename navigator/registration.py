"""Landmark 2D/3D registration of the anatomy (mesh frame) to the C-arm, and back-projection.

A Registration maps anatomy points p (mm) into the C-arm's world frame: w = R p + t.
- 2 landmarks (e.g. the ascending and descending aorta endpoints, as in the paper) and a
  known view: a rotation about the beam axis through the isocentre plus a 3D translation
  (4 unknowns, 4 equations): the 3D form of an in-plane similarity (the image scale change
  is a depth shift).
- >= 4 landmarks: the full 6-dof pose by cv2.solvePnP (SQPnP and iterative LM from the
  nominal pose; the better one is kept).
Residuals are reprojection errors in px and in mm at each landmark's depth.
Back-projection: pixel -> ray -> every wall crossing of the mesh along it; the tip is the
crossing most consistent with a prediction (Mahalanobis with its covariance, else
Euclidean), or without one the first wall crossing from the source (the posterior wall in
the A/P view, where gravity rests the wire).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from navigator.anatomy.model import Anatomy, canonical_label
from navigator.errors import InputError
from navigator.imaging.carm import CArm


@dataclass(frozen=True)
class Registration:
    """anatomy -> C-arm world: w = R p + t (mm)."""

    R: np.ndarray                      # (3, 3)
    t: np.ndarray                      # (3,)
    method: str = "identity"           # identity | similarity2d | pnp
    labels: tuple[str, ...] = ()
    residuals_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    residuals_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @staticmethod
    def identity() -> "Registration":
        return Registration(np.eye(3), np.zeros(3))

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) anatomy mm -> (N, 3) world mm."""
        return np.atleast_2d(points) @ self.R.T + self.t

    def to_anatomy(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world mm -> (N, 3) anatomy mm."""
        return (np.atleast_2d(points) - self.t) @ self.R

    def project(self, carm: CArm, points: np.ndarray) -> np.ndarray:
        """(N, 3) anatomy mm -> (N, 2) px."""
        return carm.project(self.to_world(points))

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_mm ** 2))) if len(self.residuals_mm) else float("nan")

    def to_dict(self) -> dict:
        rot = self.R
        return {"method": self.method, "R": rot.round(9).tolist(), "t_mm": self.t.round(6).tolist(),
                "rotation_deg": round(math.degrees(math.acos(np.clip((np.trace(rot) - 1) / 2, -1, 1))), 4),
                "landmarks": [{"label": lab, "residual_px": round(float(rp), 4), "residual_mm": round(float(rm), 4)}
                              for lab, rp, rm in zip(self.labels, self.residuals_px, self.residuals_mm)],
                "rms_mm": round(self.rms_mm, 4)}


def _rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def _residuals(carm: CArm, reg: Registration, pts: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    proj = reg.project(carm, pts)
    rp = np.linalg.norm(proj - px, axis=1)
    rm = rp * carm.mm_per_px_at(reg.to_world(pts))
    return rp, rm


def register_similarity(carm: CArm, points_mm: np.ndarray, pixels: np.ndarray,
                        labels: tuple[str, ...] = ()) -> Registration:
    """2+ landmarks, known view: rotation about the beam axis + 3D translation (least squares)."""
    from scipy.optimize import least_squares

    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 2:
        raise InputError("a similarity registration needs at least 2 landmarks")
    e = carm.basis
    iso = np.asarray(carm.isocentre_mm)

    def make(x):
        rot = _rot_axis(e[2], x[0])
        return Registration(rot, iso - rot @ iso + x[1:4], "similarity2d", labels)

    def fun(x):
        return (make(x).project(carm, pts) - px).ravel()

    # start: in-plane angle, shift and scale from the 2D similarity of the first two points
    p0 = carm.project(pts)
    a0 = math.atan2(*(p0[1] - p0[0])[::-1])
    a1 = math.atan2(*(px[1] - px[0])[::-1])
    s = np.linalg.norm(px[1] - px[0]) / max(np.linalg.norm(p0[1] - p0[0]), 1e-9)
    depth = float(np.mean(carm.depth_mm(pts)))
    shift = (px.mean(0) - p0.mean(0)) * carm.pixel_pitch_mm * depth / carm.sid_mm
    best = None
    for sign in (1.0, -1.0):
        x0 = np.concatenate([[sign * (a1 - a0)], shift[0] * e[0] + shift[1] * e[1] + depth * (1 / s - 1) * e[2]])
        sol = least_squares(fun, x0, method="lm" if len(pts) >= 2 else "trf", xtol=1e-12, ftol=1e-12)
        if best is None or sol.cost < best.cost:
            best = sol
    reg = make(best.x)
    rp, rm = _residuals(carm, reg, pts, px)
    return Registration(reg.R, reg.t, "similarity2d", labels, rp, rm)


def register_pnp(carm: CArm, points_mm: np.ndarray, pixels: np.ndarray,
                 labels: tuple[str, ...] = ()) -> Registration:
    """>= 4 landmarks: full pose by cv2.solvePnP (SQPnP, and LM from the nominal pose)."""
    import cv2

    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 4:
        raise InputError(f"a full-pose (PnP) registration needs at least 4 landmarks, got {len(pts)}")
    k, r_c, t_c = carm.opencv_camera()
    img = carm.flip_u(px)
    cands = []
    rv0, _ = cv2.Rodrigues(r_c)
    ok, rv, tv = cv2.solvePnP(pts, img, k, None, rv0.copy(), t_c.reshape(3, 1).copy(), True,
                              cv2.SOLVEPNP_ITERATIVE)
    if ok:
        cands.append((rv, tv))
    try:
        ok, rv, tv = cv2.solvePnP(pts, img, k, None, flags=cv2.SOLVEPNP_SQPNP)
        if ok:
            rv, tv = cv2.solvePnPRefineLM(pts, img, k, None, rv, tv)
            cands.append((rv, tv))
    except cv2.error:
        pass
    if not cands:
        raise InputError("solvePnP found no pose for these landmarks; check that the pixels match the labels")
    best = None
    for rv, tv in cands:
        r_p, _ = cv2.Rodrigues(rv)
        reg = Registration(r_c.T @ r_p, r_c.T @ (tv.ravel() - t_c), "pnp", labels)
        rp, rm = _residuals(carm, reg, pts, px)
        if best is None or rp.sum() < best[1].sum():
            best = (reg, rp, rm)
    reg, rp, rm = best
    return Registration(reg.R, reg.t, "pnp", labels, rp, rm)


def register_landmarks(carm: CArm, points_mm: np.ndarray, pixels: np.ndarray,
                       labels: tuple[str, ...] = (), method: str = "auto") -> Registration:
    """2-3 landmarks -> similarity (known view); >= 4 -> PnP. method: auto | similarity | pnp."""
    n = len(np.atleast_2d(points_mm))
    if len(np.atleast_2d(pixels)) != n:
        raise InputError(f"{n} landmark points but {len(np.atleast_2d(pixels))} pixels")
    if method == "similarity" or (method == "auto" and n < 4):
        return register_similarity(carm, points_mm, pixels, labels)
    if method in ("pnp", "auto"):
        return register_pnp(carm, points_mm, pixels, labels)
    raise InputError(f"unknown registration method {method!r}; use auto, similarity or pnp")


def register_biplane(carm_a: CArm, carm_b: CArm, points_mm: np.ndarray, pixels_a: np.ndarray,
                     pixels_b: np.ndarray, labels: tuple[str, ...] = (),
                     pick_sd_mm: float = 1.5, rotation_sd_deg: float = 2.0) -> Registration:
    """2+ landmarks (N,3) mm seen in both planes of a biplane, (N,2) px each: the pose
    most likely given their pixels, picked `pick_sd_mm` off (sd), and a turn of the
    anatomy's axes from the patient's of `rotation_sd_deg` (sd; the mesh in LPS, the
    patient supine; inf: any turn). One plane leaves the depth along its beam to the
    landmarks' spread (at the phantoms' carotid goals 7-9 mm off, median), two fix it
    (1.1-1.2 mm; `navigator bench registration`). Residuals: plane A's, then plane B's."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    px = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in (pixels_a, pixels_b)]
    if len(pts) < 2 or any(len(p) != len(pts) for p in px):
        raise InputError(f"a biplane registration needs 2+ landmarks with a pixel in each "
                         f"plane; got {len(pts)} points, {len(px[0])} and {len(px[1])} pixels")
    centre = pts.mean(0)  # turned about the landmarks' centre: the turn and the shift decouple
    sd_px = pick_sd_mm / carm_a.mm_per_px_at_isocentre
    sd_rot = math.radians(rotation_sd_deg)

    def make(x) -> Registration:
        rot = Rotation.from_rotvec(x[3:]).as_matrix()
        return Registration(rot, centre + x[:3] - rot @ centre, "biplane", labels)

    def fun(x):
        reg = make(x)
        return np.concatenate([(reg.project(c, pts) - p).ravel() / sd_px
                               for c, p in zip((carm_a, carm_b), px)] + [x[3:] / sd_rot])

    reg = make(least_squares(fun, np.zeros(6), xtol=1e-12, ftol=1e-12).x)
    res = [_residuals(c, reg, pts, p) for c, p in zip((carm_a, carm_b), px)]
    return Registration(reg.R, reg.t, "biplane", labels, np.concatenate([r[0] for r in res]),
                        np.concatenate([r[1] for r in res]))


def landmark_point(anatomy: Anatomy, spec: str) -> np.ndarray:
    """(3,) mm of a landmark spec 'label' (its first point) or 'label#k' (point k, -1 = last)."""
    label, _, idx = spec.partition("#")
    key = canonical_label(label) or label
    if key not in anatomy.landmarks:
        raise InputError(f"landmark {label!r} not in the anatomy; present: {sorted(anatomy.landmarks)}")
    pts = anatomy.landmarks[key]
    try:
        k = int(idx) if idx else 0
        return pts[k]
    except (ValueError, IndexError):
        raise InputError(f"landmark {spec!r}: index {idx!r} invalid for {len(pts)} point(s)") from None


def read_landmark_pixels(path: str | Path) -> dict[str, np.ndarray]:
    """Landmark pixels from JSON: {"label": [u, v], ...} or {"landmarks": {...}} or
    {"landmarks": [{"label": .., "px": [u, v]}, ...]}."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(f"landmark file {p} not found") from None
    except json.JSONDecodeError as err:
        raise InputError(f"{p}: not valid JSON (line {err.lineno}: {err.msg})") from None
    marks = data.get("landmarks", data) if isinstance(data, dict) else data
    out = {}
    items = marks.items() if isinstance(marks, dict) else [(m.get("label"), m.get("px")) for m in marks]
    for label, px in items:
        try:
            arr = np.asarray(px, dtype=np.float64).reshape(2)
        except (TypeError, ValueError):
            raise InputError(f"{p}: landmark {label!r} needs a pixel [u, v], got {px!r}") from None
        out[str(label)] = arr
    if not out:
        raise InputError(f"{p}: no landmarks found")
    return out


def parse_landmark_arg(text: str) -> tuple[str, np.ndarray]:
    """'label=u,v' -> (label, (2,))."""
    label, sep, rest = text.partition("=")
    try:
        u, v = (float(x) for x in rest.split(","))
    except ValueError:
        raise InputError(f"--px {text!r}: expected label=u,v (e.g. ascending_aorta=412.5,630)") from None
    if not sep or not label:
        raise InputError(f"--px {text!r}: expected label=u,v")
    return label, np.array([u, v])


def register_from_pixels(carm: CArm, anatomy: Anatomy, pixels: dict[str, np.ndarray],
                         method: str = "auto") -> Registration:
    """Registration from {landmark spec: pixel (2,)} against the anatomy's landmarks."""
    labels = tuple(pixels)
    pts = np.array([landmark_point(anatomy, lab) for lab in labels])
    px = np.array([pixels[lab] for lab in labels])
    return register_landmarks(carm, pts, px, labels, method)


BIPLANE_MAX_RMS_MM = 5.0  # a biplane fit this far off its landmark pixels (RMS, mm at the
                         # isocentre) has a plane's calibration or picks wrong (picks 1.5 mm
                         # off fit to 1-2 mm)


def register_biplane_from_pixels(carm_a: CArm, carm_b: CArm, anatomy: Anatomy,
                                 pixels_a: dict[str, np.ndarray],
                                 pixels_b: dict[str, np.ndarray]) -> Registration:
    """`register_biplane` from {landmark spec: pixel (2,)} of each plane, on the landmarks
    picked in both (2+ needed)."""
    labels = tuple(lab for lab in pixels_a if lab in pixels_b)
    if len(labels) < 2:
        only_a, only_b = sorted(set(pixels_a) - set(pixels_b)), sorted(set(pixels_b) - set(pixels_a))
        raise InputError(f"a biplane registration needs 2+ landmarks picked in both planes; "
                         f"both have {list(labels)}, only plane A {only_a}, only plane B {only_b}")
    pts = np.array([landmark_point(anatomy, lab) for lab in labels])
    reg = register_biplane(carm_a, carm_b, pts, np.array([pixels_a[lab] for lab in labels]),
                           np.array([pixels_b[lab] for lab in labels]), labels=labels)
    if not reg.rms_mm <= BIPLANE_MAX_RMS_MM:
        worst = labels[int(np.argmax(reg.residuals_mm)) % len(labels)]  # A's, then B's
        raise InputError(f"the planes' landmark pixels disagree: RMS residual {reg.rms_mm:.1f} mm "
                         f"(limit {BIPLANE_MAX_RMS_MM:g} mm; worst {worst!r}): check plane B's "
                         "calibration (its view angles, isocentre) and both planes' picks")
    return reg


# ---------------------------------------------------------------------------------------
class WallRayCaster:
    """All wall crossings of rays with an anatomy's mesh (trimesh, embree when present)."""

    def __init__(self, anatomy: Anatomy):
        import trimesh

        self.anatomy = anatomy
        self.mesh = trimesh.Trimesh(anatomy.vertices, anatomy.faces, process=False)
        self.wall = anatomy.wall_faces
        self.last_ms = 0.0

    def hits(self, origin: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(t (K,) sorted mm along the ray, points (K, 3)) of wall-face crossings."""
        t0 = time.perf_counter()
        loc, _, tri = self.mesh.ray.intersects_location(np.atleast_2d(origin), np.atleast_2d(direction),
                                                        multiple_hits=True)
        keep = self.wall[tri] if len(tri) else np.zeros(0, bool)
        loc = loc[keep]
        t = (loc - origin) @ direction
        order = np.argsort(t)
        self.last_ms = (time.perf_counter() - t0) * 1e3
        return t[order], loc[order]


MAX_DEPTH_JUMP_MM = 40.0  # a crossing this much deeper or shallower along the ray than the
                         # prediction is another vessel's: the ray missed the tip's (its
                         # image on the wall, the registration 1-2 mm off; stEVE RCCA 0 on
                         # the twin: a tip 24 mm before the RCCA's goal read in the LCCA,
                         # 68 mm away, for an unchanged pixel). A tip moves at most one
                         # step (<= 20 mm) plus a lumen (25 mm) between frames.


def back_project(tip_px: np.ndarray, carm: CArm, registration: Registration, anatomy: Anatomy | None = None,
                 prediction_mm: np.ndarray | None = None, prediction_cov: np.ndarray | None = None,
                 caster: WallRayCaster | None = None,
                 max_depth_jump_mm: float = MAX_DEPTH_JUMP_MM) -> np.ndarray:
    """(3,) anatomy mm of the tip seen at `tip_px`: the wall crossing along the pixel's ray
    closest to the prediction (Mahalanobis if prediction_cov (3,3) given), else the first
    crossing from the source. No crossing, or none within max_depth_jump_mm of the
    prediction's depth along the ray: the ray point nearest the prediction (nan: none)."""
    if caster is None:
        if anatomy is None:
            raise ValueError("back_project needs the anatomy or a WallRayCaster")
        caster = WallRayCaster(anatomy)
    o_w, d_w = carm.pixel_ray(np.asarray(tip_px, dtype=np.float64))
    o = registration.to_anatomy(o_w)[0]
    d = d_w @ registration.R                  # R^T d
    d /= np.linalg.norm(d)
    t, pts = caster.hits(o, d)
    pred = None if prediction_mm is None else np.asarray(prediction_mm, dtype=np.float64)
    if pred is not None and not np.all(np.isfinite(pred)):
        pred = None
    if pred is None:
        return pts[0] if len(pts) else np.full(3, np.nan)
    t_pred = max(float((pred - o) @ d), 0.0)
    near = np.abs(t - t_pred) <= max_depth_jump_mm
    if not near.any():
        return o + t_pred * d
    pts = pts[near]
    diff = pts - pred
    if prediction_cov is not None and np.all(np.isfinite(prediction_cov)):
        cost = np.einsum("ij,ij->i", diff, np.linalg.solve(np.asarray(prediction_cov), diff.T).T)
    else:
        cost = (diff ** 2).sum(1)
    return pts[int(np.argmin(cost))]


def triangulate(px_a, carm_a: CArm, px_b, carm_b: CArm,
                registration: Registration) -> tuple[np.ndarray, float]:
    """((3,) anatomy mm, mm): the point one pixel (2,) of each of two calibrated views
    shows (a biplane's planes, one registration), the midpoint of the two rays' closest
    approach, and how far apart the rays pass there (nan, inf: parallel rays)."""
    o1, d1 = carm_a.pixel_ray(np.asarray(px_a, float))
    o2, d2 = carm_b.pixel_ray(np.asarray(px_b, float))
    w0, b = o1 - o2, float(d1 @ d2)
    denom = 1.0 - b * b
    if denom < 1e-9:
        return np.full(3, np.nan), math.inf
    s = (b * float(d2 @ w0) - float(d1 @ w0)) / denom
    t = (float(d2 @ w0) - b * float(d1 @ w0)) / denom
    p1, p2 = o1 + s * d1, o2 + t * d2
    return registration.to_anatomy(0.5 * (p1 + p2))[0], float(np.linalg.norm(p1 - p2))


def triangulate_direction(px_a, dir_a, carm_a: CArm, px_b, dir_b, carm_b: CArm,
                          registration: Registration, reach_px: float = 10.0) -> np.ndarray:
    """(3,) anatomy unit vector: the 3D direction of a line (the wire's tip) seen through
    pixel `px_a` along image direction `dir_a` (2,) in view A and `px_b` along `dir_b` in
    view B (a biplane's planes, one registration): the two planes each view's image line
    spans with its source meet in it; signed as the views see it. nan where the planes
    are (nearly) one."""
    normals, image_dirs = [], []
    for px, d, carm in ((px_a, dir_a, carm_a), (px_b, dir_b, carm_b)):
        px = np.asarray(px, float)
        _, r1 = carm.pixel_ray(px)
        _, r2 = carm.pixel_ray(px + reach_px * np.asarray(d, float))
        normals.append(np.cross(r1, r2))
        image_dirs.append(r2 - r1)  # world: the image direction, at unit depth
    u = np.cross(*normals)
    norm = float(np.linalg.norm(u))
    scale = float(np.linalg.norm(normals[0]) * np.linalg.norm(normals[1]))
    if not norm > 1e-6 * scale:
        return np.full(3, np.nan)
    u /= norm
    s = max((float(u @ w) for w in image_dirs), key=abs)  # the view that sees it longer
    return (np.sign(s) or 1.0) * u @ registration.R

