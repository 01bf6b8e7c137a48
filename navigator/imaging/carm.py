"""Projective C-arm model: world point (LPS mm) -> detector pixel, pixel -> ray.

Geometry: the source S sits SOD mm behind the isocentre along the beam axis e_d, the
detector SID mm from S. Pixels: column u along e_u, row v along e_v, the principal point
(cx, cy) on the central ray, focal length f = SID / pitch in pixels:
    u = cx + f (p - S).e_u / (p - S).e_d,   v = cy + f (p - S).e_v / (p - S).e_d.
A/P (primary = secondary = 0): e_d = -y (posterior source -> anterior detector),
e_u = +x (patient left to the image right: a viewer facing the patient), e_v = -z (feet down).
That basis is mirrored (left-handed); `opencv_camera` gives the equivalent right-handed
camera for OpenCV (column flipped about cx).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navigator.errors import InputError
from navigator.paths import calibration_file

DEFAULT_CARM_PATH = calibration_file("carm.toml")

_REQUIRED = ("sid_mm", "sod_mm", "detector_px", "pixel_pitch_mm")


@dataclass(frozen=True)
class CArm:
    """A C-arm pose and detector; mm and degrees. Hashable (used as a cache key)."""

    sid_mm: float
    sod_mm: float
    detector_px: tuple[int, int]          # (columns, rows)
    pixel_pitch_mm: float
    principal_px: tuple[float, float] | None = None   # (cx, cy); None -> detector centre
    primary_deg: float = 0.0              # LAO +, RAO -
    secondary_deg: float = 0.0            # cranial +, caudal -
    isocentre_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)   # table offset (world point)

    def __post_init__(self) -> None:
        if not (0 < self.sod_mm < self.sid_mm):
            raise InputError(f"C-arm needs 0 < sod_mm < sid_mm, got sod={self.sod_mm} sid={self.sid_mm}")
        if self.pixel_pitch_mm <= 0:
            raise InputError(f"C-arm pixel_pitch_mm must be > 0, got {self.pixel_pitch_mm}")
        object.__setattr__(self, "detector_px", tuple(int(v) for v in self.detector_px))
        if self.principal_px is None:
            w, h = self.detector_px
            object.__setattr__(self, "principal_px", ((w - 1) / 2.0, (h - 1) / 2.0))
        object.__setattr__(self, "principal_px", tuple(float(v) for v in self.principal_px))
        object.__setattr__(self, "isocentre_mm", tuple(float(v) for v in self.isocentre_mm))

    # --- derived geometry -------------------------------------------------------------
    @property
    def focal_px(self) -> float:
        """f = SID / pitch (px)."""
        return self.sid_mm / self.pixel_pitch_mm

    @property
    def mm_per_px_at_isocentre(self) -> float:
        """Pixel size back-projected to the isocentre plane (mm/px) = pitch * SOD / SID."""
        return self.pixel_pitch_mm * self.sod_mm / self.sid_mm

    @property
    def basis(self) -> np.ndarray:
        """(3, 3) rows e_u, e_v, e_d in world coordinates."""
        a = math.radians(self.primary_deg)
        b = math.radians(self.secondary_deg)
        rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0, 0, 1.0]])
        rx = np.array([[1.0, 0, 0], [0, math.cos(-b), -math.sin(-b)], [0, math.sin(-b), math.cos(-b)]])
        rot = rz @ rx  # LAO about +z (detector toward patient left), cranial tilts it toward +z
        e0 = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, -1.0, 0]])  # A/P e_u, e_v, e_d
        return (rot @ e0.T).T

    @property
    def source_mm(self) -> np.ndarray:
        """(3,) world position of the focal spot."""
        return np.asarray(self.isocentre_mm) - self.sod_mm * self.basis[2]

    # --- projection -------------------------------------------------------------------
    def depth_mm(self, points: np.ndarray) -> np.ndarray:
        """(N,) distance of points from the source along the beam axis (mm)."""
        rel = np.atleast_2d(np.asarray(points, dtype=np.float64)) - self.source_mm
        return rel @ self.basis[2]

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world mm -> (N, 2) pixel (col, row); points behind the source give nan."""
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        rel = pts - self.source_mm
        cam = rel @ self.basis.T
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.principal_px[0] + self.focal_px * cam[:, 0] / z
            v = self.principal_px[1] + self.focal_px * cam[:, 1] / z
        out = np.stack([u, v], axis=1)
        out[z <= 0] = np.nan
        return out

    def pixel_rays(self, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) pixels -> (origins (N, 3), unit directions (N, 3)) in world mm."""
        px = np.atleast_2d(np.asarray(px, dtype=np.float64))
        e = self.basis
        d = (self.focal_px * e[2][None, :] + (px[:, :1] - self.principal_px[0]) * e[0][None, :]
             + (px[:, 1:2] - self.principal_px[1]) * e[1][None, :])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.repeat(self.source_mm[None, :], len(px), axis=0), d

    def pixel_ray(self, px) -> tuple[np.ndarray, np.ndarray]:
        """(2,) pixel -> (origin (3,), unit direction (3,)) world mm."""
        o, d = self.pixel_rays(np.asarray(px, dtype=np.float64).reshape(1, 2))
        return o[0], d[0]

    def mm_per_px_at(self, points: np.ndarray) -> np.ndarray:
        """(N,) in-plane pixel size (mm/px) at the depth of each point."""
        return self.pixel_pitch_mm * self.depth_mm(points) / self.sid_mm

    # --- OpenCV view ------------------------------------------------------------------
    def opencv_camera(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(K (3,3), R (3,3), t (3,)): a right-handed pinhole camera x_cam = R p + t whose
        pixel u' = 2 cx - u (see `flip_u`); rows of R are -e_u, e_v, e_d."""
        e = self.basis
        rot = np.stack([-e[0], e[1], e[2]])
        t = -rot @ self.source_mm
        f = self.focal_px
        cx, cy = self.principal_px
        k = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        return k, rot, t

    def flip_u(self, px: np.ndarray) -> np.ndarray:
        """Display pixels <-> OpenCV camera pixels (the mirror about the principal column)."""
        px = np.array(px, dtype=np.float64, copy=True)
        px[..., 0] = 2.0 * self.principal_px[0] - px[..., 0]
        return px

    # --- rig changes --------------------------------------------------------------------
    def centred_on(self, points: np.ndarray) -> "CArm":
        """This rig with the table moved so the bounding-box centre of `points` (N,3 mm)
        sits at the isocentre."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
        return dataclasses.replace(self, isocentre_mm=tuple(float(c) for c in centre))

    def with_view(self, primary_deg: float, secondary_deg: float = 0.0) -> "CArm":
        """This rig rotated to another view (LAO/RAO, cranial/caudal, degrees)."""
        return dataclasses.replace(self, primary_deg=float(primary_deg), secondary_deg=float(secondary_deg))

    def scaled(self, factor: float) -> "CArm":
        """The same geometry on a detector binned by `factor` (e.g. 0.25 -> 256 px wide)."""
        w, h = self.detector_px
        cx, cy = self.principal_px
        nw, nh = max(1, round(w * factor)), max(1, round(h * factor))
        sx, sy = nw / w, nh / h
        return dataclasses.replace(self, detector_px=(nw, nh), pixel_pitch_mm=self.pixel_pitch_mm / sx,
                                   principal_px=((cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5))

    def to_dict(self) -> dict:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}


def load_carm(path: str | Path | None = None) -> CArm:
    """The rig in a calibration TOML's [carm] table (default `calibration/carm.toml`)."""
    data = _read_toml(path)
    table = data.get("carm")
    if not isinstance(table, dict):
        raise InputError(f"{path or DEFAULT_CARM_PATH}: no [carm] table; add one with {', '.join(_REQUIRED)}")
    missing = [k for k in _REQUIRED if k not in table]
    if missing:
        raise InputError(f"{path or DEFAULT_CARM_PATH}: [carm] lacks {', '.join(missing)}")
    known = {f.name for f in dataclasses.fields(CArm)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise InputError(f"{path or DEFAULT_CARM_PATH}: [carm] has unknown field(s) {unknown}; known: {sorted(known)}")
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in table.items()}
    return CArm(**kw)


def load_render_params(path: str | Path | None = None) -> dict:
    """The [render] table of the calibration TOML (attenuations, blur, dose levels)."""
    data = _read_toml(path)
    table = data.get("render")
    if not isinstance(table, dict):
        raise InputError(f"{path or DEFAULT_CARM_PATH}: no [render] table")
    return table


def _read_toml(path: str | Path | None) -> dict:
    p = Path(path) if path is not None else DEFAULT_CARM_PATH
    try:
        with open(p, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise InputError(f"C-arm calibration file {p} not found; pass --carm PATH or restore "
                         "calibration/carm.toml") from None
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{p}: not valid TOML ({err}); fix the file") from None
