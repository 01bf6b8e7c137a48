"""Kalman tip trackers (filterpy): constant-velocity model in the image (px) or on the
anatomy (mm), Mahalanobis gating of outliers, coasting through missed detections with a
growing covariance, a lost state after a configurable time, and an RTS smoother.

State x = [p (d,), v (d,)], F = [[I, dt I], [0, I]], H = [I 0], R = r^2 I,
Q = q^2 [[dt^4/4 I, dt^3/2 I], [dt^3/2 I, dt^2 I]] (white-noise acceleration q).
Statuses: "init" (no detection yet), "tracking" (detection accepted this step), "coasting"
(predicted only: miss or gated outlier), "lost" (no accepted detection for lost_after_s).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import KalmanFilter

# chi-square 99.9 % quantiles for the gate, by measurement dimension
CHI2_999 = {2: 13.816, 3: 16.266}


@dataclass(frozen=True)
class TrackState:
    """One tracker step. position/velocity in px (2D) or mm (3D), t in s."""

    t: float
    position: np.ndarray          # (d,) nan before the first detection
    velocity: np.ndarray          # (d,) per second
    covariance: np.ndarray        # (d, d) position covariance
    status: str                   # init | tracking | coasting | lost
    accepted: bool                # this step's detection was used
    mahalanobis2: float           # squared Mahalanobis distance of the detection (nan: none)


@dataclass
class _Step:
    t: float
    x: np.ndarray
    P: np.ndarray
    F: np.ndarray
    Q: np.ndarray
    accepted: bool


@dataclass
class TipTracker:
    """Kalman tracker of the wire tip in `dim` dimensions (2: image px, 3: anatomy mm).

    meas_std: detection noise (px or mm); accel_std: process acceleration noise (unit/s^2);
    gate_chi2: squared Mahalanobis distance above which a detection is an outlier;
    lost_after_s: time without an accepted detection after which the track is lost (the next
    detection then restarts it); init_speed_std: prior velocity spread (unit/s).
    """

    dim: int = 2
    meas_std: float = 1.0
    accel_std: float = 200.0
    gate_chi2: float | None = None
    lost_after_s: float = 1.0
    init_speed_std: float = 50.0
    _kf: KalmanFilter | None = field(default=None, repr=False)
    _t: float | None = field(default=None, repr=False)
    _t_last_accept: float | None = field(default=None, repr=False)
    _lost: bool = field(default=False, repr=False)
    _segment_start: int = field(default=0, repr=False)
    history: list = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        if self.dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {self.dim}")
        if self.gate_chi2 is None:
            self.gate_chi2 = CHI2_999[self.dim]

    # --- model -----------------------------------------------------------------------
    def _FQ(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        d = self.dim
        eye = np.eye(d)
        F = np.block([[eye, dt * eye], [np.zeros((d, d)), eye]])
        q = self.accel_std ** 2
        Q = q * np.block([[dt ** 4 / 4 * eye, dt ** 3 / 2 * eye], [dt ** 3 / 2 * eye, dt ** 2 * eye]])
        return F, Q

    def _new_filter(self, z: np.ndarray) -> KalmanFilter:
        d = self.dim
        kf = KalmanFilter(dim_x=2 * d, dim_z=d)
        kf.x = np.concatenate([z, np.zeros(d)])
        kf.P = np.diag([self.meas_std ** 2] * d + [self.init_speed_std ** 2] * d)
        kf.H = np.hstack([np.eye(d), np.zeros((d, d))])
        kf.R = self.meas_std ** 2 * np.eye(d)
        return kf

    # --- public ----------------------------------------------------------------------
    @property
    def status(self) -> str:
        if self._kf is None:
            return "init"
        return "lost" if self._lost else ("tracking" if self.history and self.history[-1].accepted else "coasting")

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(position (d,), covariance (d, d)) expected at time t, without changing the state."""
        d = self.dim
        if self._kf is None:
            return np.full(d, np.nan), np.full((d, d), np.nan)
        F, Q = self._FQ(max(t - self._t, 0.0))
        x = F @ self._kf.x
        P = F @ self._kf.P @ F.T + Q
        return x[:d].copy(), P[:d, :d].copy()

    def update(self, t: float, z: np.ndarray | None, std: float | None = None) -> TrackState:
        """Advance to time t (s) and fuse detection z (d,) (None or nan: missed), of noise
        `std` (px or mm; None: meas_std)."""
        d = self.dim
        has_z = z is not None and np.all(np.isfinite(z))
        z = None if not has_z else np.asarray(z, dtype=np.float64).reshape(d)
        if self._kf is None or self._lost:
            if z is None:
                return self._state(t, False, float("nan"))
            self._kf = self._new_filter(z)
            self._t = self._t_last_accept = t
            self._lost = False
            self._segment_start = len(self.history)
            F, Q = self._FQ(0.0)
            self.history.append(_Step(t, self._kf.x.copy(), self._kf.P.copy(), F, Q, True))
            return self._state(t, True, 0.0)
        dt = max(t - self._t, 0.0)
        F, Q = self._FQ(dt)
        self._kf.F, self._kf.Q = F, Q
        self._kf.predict()
        self._t = t
        m2 = float("nan")
        accepted = False
        if z is not None:
            R = self._kf.R if std is None else std ** 2 * np.eye(d)
            y = z - self._kf.H @ self._kf.x
            S = self._kf.H @ self._kf.P @ self._kf.H.T + R
            m2 = float(y @ np.linalg.solve(S, y))          # squared Mahalanobis distance
            if m2 <= self.gate_chi2:
                self._kf.update(z, R=R)
                accepted = True
                self._t_last_accept = t
        if not accepted and t - self._t_last_accept > self.lost_after_s:
            self._lost = True
        self.history.append(_Step(t, self._kf.x.copy(), self._kf.P.copy(), F, Q, accepted))
        return self._state(t, accepted, m2)

    def maneuver(self, jump_std: float) -> None:
        """A commanded motion ended since the last update: the tip may have jumped (std
        jump_std, px or mm) and is at rest again. Widens the position covariance (so the
        gate lets the jump through) and zeroes the velocity; no-op before a track."""
        if self._kf is None or self._lost:
            return
        d = self.dim
        P = np.zeros_like(self._kf.P)
        P[:d, :d] = self._kf.P[:d, :d] + jump_std ** 2 * np.eye(d)
        P[d:, d:] = self.meas_std ** 2 * np.eye(d)
        self._kf.P = P
        self._kf.x[d:] = 0.0

    def _state(self, t: float, accepted: bool, m2: float) -> TrackState:
        d = self.dim
        if self._kf is None:
            nan = np.full(d, np.nan)
            return TrackState(t, nan, nan, np.full((d, d), np.nan), "init", False, m2)
        x, P = self._kf.x, self._kf.P
        return TrackState(t, x[:d].copy(), x[d:].copy(), P[:d, :d].copy(), self.status, accepted, m2)

    def smooth(self) -> tuple[np.ndarray, np.ndarray]:
        """(times (n,), positions (n, d)): RTS-smoothed positions of every step since the
        last (re)start of the track (offline analysis)."""
        steps = self.history[self._segment_start:]
        if not steps:
            return np.zeros(0), np.zeros((0, self.dim))
        Xs = np.array([s.x for s in steps])
        Ps = np.array([s.P for s in steps])
        Fs = np.array([s.F for s in steps])
        Qs = np.array([s.Q for s in steps])
        kf = KalmanFilter(dim_x=2 * self.dim, dim_z=self.dim)
        xs, _, _, _ = kf.rts_smoother(Xs, Ps, Fs, Qs)
        return np.array([s.t for s in steps]), xs[:, : self.dim]


def rts_smooth_track(times: np.ndarray, detections: np.ndarray, **tracker_kw) -> np.ndarray:
    """(n, d) RTS-smoothed positions of a detection sequence (rows of nan = missed)."""
    det = np.asarray(detections, dtype=np.float64)
    tr = TipTracker(dim=det.shape[1], **tracker_kw)
    for t, z in zip(times, det):
        tr.update(float(t), z)
    out = np.full(det.shape, np.nan)
    ts, sm = tr.smooth()
    idx = np.searchsorted(np.asarray(times, dtype=np.float64), ts)
    out[idx] = sm
    return out
