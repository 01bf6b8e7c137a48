"""Wire mechanics of the digital twin: four axis positions -> 3D shapes of the two tools.

The guidewire and the catheter are concentric elastic rods fed from `entry_point` along
`entry_direction`. Where both are, they bend as one rod with the summed stiffness and the
stiffness-weighted natural shape, so the stiffer catheter dominates; beyond the shorter
one the longer is alone. Each tool's natural shape is straight except its pre-bent tip
(guidewire 5 mm radius, catheter 30 deg), in the bending plane given by the rotation that
reached the tip. The rod rests in frictional contact with the lumen wall (`_rod`), and the
drive train loses motion on the way to the tip (`_losses`). Quasi-static and history
dependent: each update starts from the previous state. Units: mm and degrees.
This model shares nothing with the planner's motion primitives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from navigator.errors import InputError
from navigator.twin import _rod
from navigator.twin._losses import InsertionTransmission, RotationTransmission
from navigator.twin.params import ToolParams, TwinParams

AXES = ("guidewire_insertion_mm", "guidewire_rotation_deg",
        "catheter_insertion_mm", "catheter_rotation_deg")
MAX_SUBSTEP_ROT_DEG = 30.0  # larger commanded changes are applied in sub-steps


@dataclass(frozen=True, eq=False)
class ToolShapes:
    """Ground truth of one update. Polylines run from the entry point to the tip (mm)."""

    guidewire: np.ndarray  # (N, 3) mm
    catheter: np.ndarray  # (M, 3) mm
    guidewire_tip: np.ndarray  # (3,) mm
    catheter_tip: np.ndarray  # (3,) mm
    guidewire_tip_direction: np.ndarray  # (3,) unit
    catheter_tip_direction: np.ndarray  # (3,) unit
    tip_axes: dict  # AXES -> what reached the tips (insertion slid in, bend-plane rotation)
    contacts: int  # rod nodes touching the wall
    iterations: int  # solver iterations of the last sub-step
    converged: bool


def _tool_profile(tool: ToolParams, sigma: np.ndarray, h: float):
    """(EI N*mm^2, kappa 1/mm) at material distances `sigma` (mm) from the tool's tip.

    kappa is the natural curvature averaged over each node's interval [sigma +- h/2], so
    the discrete tip turns by exactly `tip_bend_angle_deg`.
    """
    ei = np.where(sigma < tool.tip_soft_length_mm,
                  tool.bending_stiffness_n_mm2 * tool.tip_stiffness_ratio,
                  tool.bending_stiffness_n_mm2)
    a = tool.tip_straight_mm
    b = a + tool.tip_bend_radius_mm * math.radians(tool.tip_bend_angle_deg)
    overlap = np.clip(np.minimum(sigma + h / 2, b) - np.maximum(sigma - h / 2, a), 0.0, None)
    return ei, overlap / (h * tool.tip_bend_radius_mm)


def _unit(v, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise InputError(f"WireMechanics: {what} must be 3 finite numbers (mm), got {v!r}")
    return v


class WireMechanics:
    """Quasi-static guidewire + catheter in `anatomy`; call `update(axes)` per robot move."""

    def __init__(self, anatomy, params: TwinParams, entry_point, entry_direction, *,
                 surface=None):
        from navigator.geometry.surface import build_surface

        self.params = params
        self.entry = _unit(entry_point, "entry_point")
        d = _unit(entry_direction, "entry_direction")
        if np.linalg.norm(d) < 1e-9:
            raise InputError("WireMechanics: entry_direction must be non-zero")
        self.direction = d / np.linalg.norm(d)
        self.surface = surface if surface is not None else build_surface(anatomy)
        ref = np.asarray(params.zero_bend_direction)
        u0 = ref - ref.dot(self.direction) * self.direction
        if np.linalg.norm(u0) < 1e-6:  # reference along the entry: take the least aligned axis
            axis = np.eye(3)[np.argmin(np.abs(self.direction))]
            u0 = axis - axis.dot(self.direction) * self.direction
        self.u0 = u0 / np.linalg.norm(u0)
        lo = params.losses
        self._ins = {t: InsertionTransmission(lo.insertion_slip, lo.insertion_stick_mm,
                                              lo.insertion_kinetic_mm) for t in ("g", "c")}
        self._rot = {t: RotationTransmission(lo.rotation_backlash_deg, lo.rotation_windup_deg,
                                             lo.rotation_windup_kinetic_deg, lo.rotation_gain,
                                             lo.rotation_whip_deg) for t in ("g", "c")}
        self._tip = np.zeros(4)  # transmitted L_g, phi_g, L_c, phi_c (mm, deg)
        self._X = np.zeros((0, 3))  # nodes, tip first
        self._s = np.zeros(0)  # their arc lengths from the entry (mm), descending
        self._A = np.zeros((0, 3))
        self._anch = np.zeros(0, dtype=bool)
        self._fn = np.zeros(0)
        self._lens = (0.0, 0.0)  # Lg, Lc of the current state (mm)
        self._last = (0, True, 0)

    # ---------------------------------------------------------------- public
    def update(self, axes) -> ToolShapes:
        """Move to `axes` (an AxisPositions or anything with the four AXES attributes)."""
        cmd = []
        for name in AXES:
            v = getattr(axes, name, None)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) \
                    or not np.isfinite(v):
                raise InputError(f"WireMechanics.update: axes.{name} = {v!r} is not a finite "
                                 f"number; give mm for insertions and degrees for rotations")
            cmd.append(float(v))
        lo = self.params.losses
        wrap_g, wrap_c = self._wrap("g"), self._wrap("c")
        fs_g = math.exp(lo.wall_friction * wrap_g) if lo.capstan else 1.0
        fs_c = math.exp(lo.wall_friction * wrap_c) if lo.capstan else 1.0
        target = np.array([
            max(self._ins["g"].update(cmd[0], fs_g), 0.0),
            self._rot["g"].update(cmd[1], fs_g, min(1.0, wrap_g / math.pi)),
            max(self._ins["c"].update(cmd[2], fs_c), 0.0),
            self._rot["c"].update(cmd[3], fs_c, min(1.0, wrap_c / math.pi)),
        ])
        start = self._tip.copy()
        d_ins = max(abs(target[0] - start[0]), abs(target[2] - start[2]))
        d_rot = max(abs(target[1] - start[1]), abs(target[3] - start[3]))
        n_sub = max(1, math.ceil(d_ins / self.params.solver.substep_mm),
                    math.ceil(d_rot / MAX_SUBSTEP_ROT_DEG))
        for k in range(1, n_sub + 1):
            self._solve(start + (target - start) * (k / n_sub))
        self._tip = target
        return self._shapes()

    # ---------------------------------------------------------------- state
    def _path(self, s: np.ndarray) -> np.ndarray:
        """Points (len(s), 3) mm at arc lengths s of the current rod (entry line for s <= 0,
        straight on from the tip beyond it)."""
        s = np.asarray(s, dtype=np.float64)
        out = self.entry + s[:, None] * self.direction
        if len(self._X) < 2:
            return out
        sa, Xa = self._s[::-1], self._X[::-1]  # ascending
        inside = (s > 0) & (s <= sa[-1])
        if inside.any():
            out[inside] = np.stack([np.interp(s[inside], sa, Xa[:, a]) for a in range(3)], 1)
        beyond = s > sa[-1]
        if beyond.any():
            t = Xa[-1] - Xa[-2]
            t = t / np.linalg.norm(t)
            out[beyond] = Xa[-1] + (s[beyond] - sa[-1])[:, None] * t
        return out

    def _guess(self, s: np.ndarray, delta: float) -> np.ndarray:
        """Start of the next solve: the shaft slides along the previous shape (follow the
        leader); the distal nodes, whose natural shape matters, keep their shape and move
        with the path there (material node k is k segments from the tip in both states)."""
        X = self._path(s)
        n_old = len(self._X)
        if n_old == 0 or abs(delta) < 1e-12:
            return X
        p = self.params
        reach = max(t.tip_straight_mm + t.tip_bend_radius_mm * math.radians(t.tip_bend_angle_deg)
                    for t in (p.guidewire, p.catheter)) + p.solver.segment_mm
        k = np.arange(len(s))
        keep = (k < n_old - _rod.N_FIX) & (s - delta > 0) & (k * p.solver.segment_mm < reach)
        if keep.any():  # translate the distal shape as the shaft behind it slides
            s_ref = max(self._s[0] - reach, 0.0)
            a, b = self._path(np.array([s_ref, s_ref + delta]))
            X[keep] = self._X[k[keep]] + (b - a)
        return X

    def _carry(self, s: np.ndarray, nf: int, X: np.ndarray, Lg: float, Lc: float):
        """Friction state (anchors, anchored, normal force) at the new nodes `s`.

        The wall touches the catheter wherever it is, else the guidewire. Each friction
        anchor belongs to that tool's material point, which was `delta` (the tool's own
        insertion change) further back on the previous shape: so the wire slides inside a
        resting catheter freely, and a tool sliding along the wall meets kinetic friction.
        """
        n = len(s)
        A, anch, fn = X.copy(), np.zeros(n, dtype=bool), np.zeros(n)
        if len(self._s) < 2 or nf == 0:
            return A, anch, fn
        Lg0, Lc0 = self._lens
        src = s[:nf] - np.where(s[:nf] <= Lc, Lc - Lc0, Lg - Lg0)
        s_old = self._s[::-1]
        ok = (src > 0.0) & (src <= s_old[-1])
        if not ok.any():
            return A, anch, fn
        A_old, an_old, fn_old = self._A[::-1], self._anch[::-1], self._fn[::-1]
        idx = np.clip(np.searchsorted(s_old, src[ok]), 1, len(s_old) - 1)
        near = np.where(src[ok] - s_old[idx - 1] < s_old[idx] - src[ok], idx - 1, idx)
        rows = np.nonzero(ok)[0]
        A[rows] = np.stack([np.interp(src[ok], s_old, A_old[:, a]) for a in range(3)], 1)
        anch[rows] = an_old[near]
        fn[rows] = fn_old[near]
        return A, anch, fn

    def _solve(self, tip: np.ndarray) -> None:
        p = self.params
        h = p.solver.segment_mm
        Lg, phig, Lc, phic = tip[0], math.radians(tip[1]), tip[2], math.radians(tip[3])
        L = max(Lg, Lc)
        if L <= 1e-9:
            self._X, self._s = np.zeros((0, 3)), np.zeros(0)
            self._A, self._anch, self._fn = np.zeros((0, 3)), np.zeros(0, dtype=bool), np.zeros(0)
            return
        nf = math.ceil(L / h - 1e-9)
        n = nf + _rod.N_FIX
        s = L - h * np.arange(n)
        L_old = self._s[0] if len(self._s) else 0.0
        X = self._guess(s, L - L_old)
        X[nf:] = self.entry + s[nf:, None] * self.direction
        _rod._inextensible(X, nf, h)
        A, anch, fn = self._carry(s, nf, X, Lg, Lc)
        g, c = p.guidewire, p.catheter
        on_g, on_c = s <= Lg + 1e-9, s <= Lc + 1e-9
        ei_g, kap_g = _tool_profile(g, Lg - s, h)
        ei_c, kap_c = _tool_profile(c, Lc - s, h)
        wg, wc = np.where(on_g, ei_g, 0.0), np.where(on_c, ei_c, 0.0)
        kap_g, kap_c = np.where(on_g, kap_g, 0.0), np.where(on_c, kap_c, 0.0)
        kb = (wg + wc) / h**3  # E_bend = EI/(2 h^3) |second difference|^2 per node
        mid = s - 0.5 * h
        ks = (np.where(mid <= Lg, g.axial_stiffness_n, 0.0)
              + np.where(mid <= Lc, c.axial_stiffness_n, 0.0)) / h
        ks = np.maximum(ks, g.axial_stiffness_n / h)
        rad = np.maximum(np.where(on_g, g.radius_mm, 0.0), np.where(on_c, c.radius_mm, 0.0))
        rad = np.maximum(rad, g.radius_mm) + p.solver.wall_clearance_mm
        wgt = ((np.where(on_g, g.weight_n_per_mm, 0.0) + np.where(on_c, c.weight_n_per_mm, 0.0))
               * h)[:, None] * np.asarray(p.gravity_direction)[None, :]
        it, last, nc = _rod.solve_rod(
            self.surface, X, kb, ks, h, rad, wgt, self.u0, wg, kap_g, phig, wc, kap_c, phic,
            A, anch, fn, p.losses.wall_friction, p.solver.contact_stiffness_n_per_mm,
            p.solver.contact_smoothing_mm,
            p.solver.max_iterations, p.solver.tolerance_mm, p.solver.max_step_mm)
        self._X, self._s, self._A, self._anch, self._fn = X, s, A, anch, fn
        self._lens = (Lg, Lc)
        self._last = (int(it), bool(last < p.solver.tolerance_mm), int(nc))

    def _wrap(self, tool: str) -> float:
        """Total turning angle (rad) of a tool's shaft inside the anatomy (tip bend excluded)."""
        tp = self.params.guidewire if tool == "g" else self.params.catheter
        L = self._tip[0] if tool == "g" else self._tip[2]
        end = L - tp.tip_straight_mm - tp.tip_bend_radius_mm * math.radians(tp.tip_bend_angle_deg)
        h = self.params.solver.segment_mm
        if end <= 2 * h or len(self._X) < 3:
            return 0.0
        P = self._path(np.arange(0.0, end + 1e-9, h))
        e = np.diff(P, axis=0)
        e /= np.linalg.norm(e, axis=1, keepdims=True)
        return float(np.arccos(np.clip((e[1:] * e[:-1]).sum(1), -1.0, 1.0)).sum())

    def _polyline(self, L: float) -> np.ndarray:
        if L <= 1e-9 or len(self._s) == 0:
            return np.stack([self.entry, self.entry])
        inner = self._s[(self._s > 1e-9) & (self._s < L - 1e-9)][::-1]
        return self._path(np.concatenate([[0.0], inner, [L]]))

    def _direction(self, L: float) -> np.ndarray:
        h = self.params.solver.segment_mm
        if L <= 1e-9 or len(self._s) == 0:
            return self.direction.copy()
        a, b = self._path(np.array([L - h, L]))
        d = b - a
        return d / np.linalg.norm(d)

    def _shapes(self) -> ToolShapes:
        Lg, Lc = self._tip[0], self._tip[2]
        gw, ca = self._polyline(Lg), self._polyline(Lc)
        it, conv, nc = self._last
        return ToolShapes(
            guidewire=gw, catheter=ca, guidewire_tip=gw[-1].copy(), catheter_tip=ca[-1].copy(),
            guidewire_tip_direction=self._direction(Lg), catheter_tip_direction=self._direction(Lc),
            tip_axes=dict(zip(AXES, (float(v) for v in self._tip))),
            contacts=nc, iterations=it, converged=conv)
