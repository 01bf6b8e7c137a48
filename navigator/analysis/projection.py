"""Project 3D anatomy points (mm) to image pixels through a recording's calibration.

Kept apart from the error math so the analysis works with the perception stage's
`navigator.imaging.carm.CArm` when it can be built from the session's "calibration" dict,
and with a plain pinhole otherwise.

Session fields used:
- "calibration": the C-arm. Either a dict `CArm` accepts (`CArm.from_dict(d)` or
  `CArm(**d)`), optionally under the key "carm", or a pinhole
  `{"K": 3x3, "R": 3x3, "t": [3] (mm), "mm_per_px_at_isocentre": f}` (x_cam = R x + t,
  px = (K x_cam)[:2] / (K x_cam)[2]), or `{"P": 3x4, "mm_per_px_at_isocentre": f}`.
- "registration": the map from anatomy (plan) coordinates to the C-arm's world frame:
  `{"R" | "rotation": 3x3, "t" | "t_mm" | "translation_mm": [3], "scale": s}` (x_carm = s R x + t)
  or `{"matrix": 4x4}`; absent or null means identity. `"direction": "carm_to_anatomy"`
  inverts it.
- "plan_px" (optional, user folders without calibration): the plan nodes already in pixels
  plus "mm_per_px_at_isocentre" at the top level of the session.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from navigator.errors import InputError


class Projector(Protocol):
    mm_per_px_at_isocentre: float

    def project(self, points: np.ndarray) -> np.ndarray:  # (N,3) mm -> (N,2) px
        ...


@dataclass(frozen=True)
class PinholeProjector:
    """x_cam = R x + t (mm); px = (K x_cam)[:2] / (K x_cam)[2]."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    mm_per_px_at_isocentre: float

    def project(self, points: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(points, dtype=np.float64)) @ self.R.T + self.t
        h = x @ self.K.T
        return h[:, :2] / h[:, 2:3]


@dataclass(frozen=True)
class MatrixProjector:
    """px ~ P [x, 1] with a 3x4 projection matrix P."""

    P: np.ndarray
    mm_per_px_at_isocentre: float

    def project(self, points: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(points, dtype=np.float64))
        h = np.c_[x, np.ones(len(x))] @ self.P.T
        return h[:, :2] / h[:, 2:3]


@dataclass(frozen=True)
class RegisteredProjector:
    """Apply the anatomy -> C-arm registration, then the C-arm projection."""

    carm: Any
    scale: float
    R: np.ndarray
    t: np.ndarray

    @property
    def mm_per_px_at_isocentre(self) -> float:
        return float(self.carm.mm_per_px_at_isocentre)

    def to_carm(self, points: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(points, dtype=np.float64))
        return self.scale * x @ self.R.T + self.t

    def project(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(self.carm.project(self.to_carm(points)), dtype=np.float64)


def _arr(d: dict, keys: tuple[str, ...], shape: tuple[int, ...], where: str) -> np.ndarray | None:
    for k in keys:
        if k in d and d[k] is not None:
            a = np.asarray(d[k], dtype=np.float64)
            if a.shape != shape:
                raise InputError(f"session.json: {where}.{k} has shape {a.shape}, expected {shape}")
            return a
    return None


def registration_transform(reg: dict | None) -> tuple[float, np.ndarray, np.ndarray]:
    """(scale, R (3,3), t (3,) mm) with x_carm = scale * R x + t; identity for None."""
    if not reg:
        return 1.0, np.eye(3), np.zeros(3)
    if not isinstance(reg, dict):
        raise InputError("session.json: 'registration' must be an object")
    m = _arr(reg, ("matrix", "T"), (4, 4), "registration")
    if m is not None:
        a = m[:3, :3]
        s = float(np.cbrt(np.linalg.det(a)))
        R, t = a / s, m[:3, 3]
    else:
        R = _arr(reg, ("R", "rotation"), (3, 3), "registration")
        t = _arr(reg, ("t", "t_mm", "translation_mm", "translation"), (3,), "registration")
        R = np.eye(3) if R is None else R
        t = np.zeros(3) if t is None else t
        s = float(reg.get("scale", 1.0) or 1.0)
    if reg.get("direction") == "carm_to_anatomy":
        R = R.T
        t = -(R @ t) / s
        s = 1.0 / s
    return s, R, t


def carm_from_calibration(cal: dict) -> Any:
    """A projector for the C-arm dict (navigator's CArm when it accepts it, else pinhole)."""
    if not isinstance(cal, dict):
        raise InputError("session.json: 'calibration' must be an object describing the C-arm")
    d = cal.get("carm", cal)
    if isinstance(d, dict) and ("K" in d or "P" in d):
        mpp = d.get("mm_per_px_at_isocentre")
        if mpp is None:
            raise InputError("session.json: calibration needs 'mm_per_px_at_isocentre' (mm per "
                             "pixel at the isocentre) with a pinhole 'K'/'R'/'t' or 'P'")
        if "P" in d:
            return MatrixProjector(_arr(d, ("P",), (3, 4), "calibration"), float(mpp))
        K = _arr(d, ("K",), (3, 3), "calibration")
        R = _arr(d, ("R",), (3, 3), "calibration")
        t = _arr(d, ("t",), (3,), "calibration")
        return PinholeProjector(K, np.eye(3) if R is None else R,
                                np.zeros(3) if t is None else t, float(mpp))
    try:
        from navigator.imaging.carm import CArm  # type: ignore
    except Exception as err:
        raise InputError(f"session.json: calibration is not a pinhole (K/R/t or P) and "
                         f"navigator.imaging.carm is unavailable ({err})") from None
    errors = []
    for build in (getattr(CArm, "from_dict", None), lambda x: CArm(**x)):
        if build is None:
            continue
        try:
            return build(d)
        except Exception as err:  # try the next way
            errors.append(str(err))
    raise InputError(f"session.json: 'calibration' is not a C-arm navigator can build "
                     f"({'; '.join(errors)}); give the CArm fields or a pinhole K/R/t")


def projector_from_session(session: dict) -> Projector:
    """The projector for the session: calibration after registration."""
    cal = session.get("calibration")
    if cal is None:
        raise InputError("session.json has no 'calibration' (the C-arm); add it, or give the "
                         "plan in pixels as 'plan_px' with 'mm_per_px_at_isocentre'")
    s, R, t = registration_transform(session.get("registration"))
    return RegisteredProjector(carm_from_calibration(cal), s, R, t)
