"""Twin parameters from `calibration/twin.toml`: tools, solver, and a named loss set.

`load_twin_params(name)` returns a frozen `TwinParams`; every value is checked and a bad
one raises InputError naming the file, line, field and the accepted range.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from navigator.errors import InputError
from navigator.paths import calibration_file

DEFAULT_PATH = calibration_file("twin.toml")
SETS = ("perfect", "realistic")


@dataclass(frozen=True)
class ToolParams:
    """One tool (mm, deg, N). The tip bend is a circular arc `tip_straight_mm` from the tip."""

    diameter_mm: float
    bending_stiffness_n_mm2: float
    axial_stiffness_n: float
    tip_soft_length_mm: float
    tip_stiffness_ratio: float
    tip_straight_mm: float
    tip_bend_radius_mm: float
    tip_bend_angle_deg: float
    weight_n_per_mm: float

    @property
    def radius_mm(self) -> float:
        return 0.5 * self.diameter_mm


@dataclass(frozen=True)
class SolverParams:
    segment_mm: float
    substep_mm: float
    max_iterations: int
    tolerance_mm: float
    max_step_mm: float
    contact_stiffness_n_per_mm: float
    contact_smoothing_mm: float
    wall_clearance_mm: float


@dataclass(frozen=True)
class LossParams:
    """Friction and transmission losses (all zero / unit gain in the perfect set)."""

    wall_friction: float
    insertion_slip: float
    insertion_stick_mm: float
    insertion_kinetic_mm: float
    rotation_backlash_deg: float
    rotation_windup_deg: float
    rotation_windup_kinetic_deg: float
    rotation_gain: float
    rotation_whip_deg: float
    capstan: bool


@dataclass(frozen=True)
class TwinParams:
    name: str
    guidewire: ToolParams
    catheter: ToolParams
    solver: SolverParams
    losses: LossParams
    gravity_direction: tuple[float, float, float]
    zero_bend_direction: tuple[float, float, float]
    source: str = ""


# field -> (low, high, low_inclusive); high inclusive
_RANGES = {
    "diameter_mm": (0.0, 10.0, False),
    "bending_stiffness_n_mm2": (0.0, 1e7, False),
    "axial_stiffness_n": (0.0, 1e9, False),
    "tip_soft_length_mm": (0.0, 500.0, True),
    "tip_stiffness_ratio": (0.0, 1.0, False),
    "tip_straight_mm": (0.0, 100.0, True),
    "tip_bend_radius_mm": (0.0, 1000.0, False),
    "tip_bend_angle_deg": (0.0, 180.0, True),
    "weight_n_per_mm": (0.0, 1.0, True),
    "segment_mm": (0.2, 10.0, True),
    "substep_mm": (0.05, 20.0, True),
    "max_iterations": (1, 10000, True),
    "tolerance_mm": (0.0, 1.0, False),
    "max_step_mm": (0.0, 10.0, False),
    "contact_stiffness_n_per_mm": (0.0, 1e8, False),
    "wall_clearance_mm": (0.0, 1.0, True),
    "contact_smoothing_mm": (0.0, 1.0, False),
    "wall_friction": (0.0, 2.0, True),
    "insertion_slip": (0.0, 0.9, True),
    "insertion_stick_mm": (0.0, 50.0, True),
    "insertion_kinetic_mm": (0.0, 50.0, True),
    "rotation_backlash_deg": (0.0, 90.0, True),
    "rotation_windup_deg": (0.0, 360.0, True),
    "rotation_windup_kinetic_deg": (0.0, 360.0, True),
    "rotation_gain": (0.0, 2.0, False),
    "rotation_whip_deg": (0.0, 45.0, True),
}


def _line_of(text: str, section: str, key: str) -> int:
    """1-based line of `key =` inside `[section]` (0 when not found)."""
    current = None
    for i, line in enumerate(text.splitlines(), 1):
        m = re.match(r"\s*\[([^\]]+)\]", line)
        if m:
            current = m.group(1).strip()
        elif current == section and re.match(rf"\s*{re.escape(key)}\s*=", line):
            return i
    return 0


class _Reader:
    def __init__(self, path: Path, text: str, data: dict):
        self.path, self.text, self.data = path, text, data

    def where(self, section: str, key: str) -> str:
        line = _line_of(self.text, section, key)
        return f"{self.path}:{line}" if line else f"{self.path}"

    def table(self, section: str) -> dict:
        node = self.data
        for part in section.split("."):
            node = node.get(part) if isinstance(node, dict) else None
            if not isinstance(node, dict):
                raise InputError(f"{self.path}: missing table [{section}]; restore it from the "
                                 f"shipped calibration/twin.toml")
        return node

    def value(self, section: str, key: str, kind: type):
        t = self.table(section)
        if key not in t:
            raise InputError(f"{self.path}: [{section}] lacks field {key!r}; add it "
                             f"(see the shipped calibration/twin.toml)")
        v = t[key]
        at = f"{self.where(section, key)}: [{section}] {key} = {v!r}"
        if kind is bool:
            if not isinstance(v, bool):
                raise InputError(f"{at}: expected true or false")
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise InputError(f"{at}: expected a finite number")
        if kind is int and int(v) != v:
            raise InputError(f"{at}: expected a whole number")
        lo, hi, lo_inc = _RANGES[key]
        if not ((v >= lo if lo_inc else v > lo) and v <= hi):
            raise InputError(f"{at}: must be in {'[' if lo_inc else '('}{lo}, {hi}]")
        return kind(v)

    def vector(self, section: str, key: str) -> tuple[float, float, float]:
        t = self.table(section)
        v = t.get(key)
        at = f"{self.where(section, key)}: [{section}] {key} = {v!r}"
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            a = np.zeros(0)
        if a.shape != (3,) or not np.isfinite(a).all() or np.linalg.norm(a) < 1e-9:
            raise InputError(f"{at}: expected a non-zero [x, y, z] vector")
        a = a / np.linalg.norm(a)
        return (float(a[0]), float(a[1]), float(a[2]))

    def build(self, cls, section: str):
        kinds = {"int": int, "bool": bool}
        vals = {f.name: self.value(section, f.name, kinds.get(str(f.type), float))
                for f in fields(cls)}
        return cls(**vals)


def load_twin_params(name: str = "realistic", path: str | Path | None = None) -> TwinParams:
    """The parameter set `name` ("perfect" | "realistic" | any [sets.NAME]) from the TOML."""
    p = Path(path) if path is not None else DEFAULT_PATH
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise InputError(f"{p}: cannot read the twin parameters ({e.strerror}); give an "
                         f"existing TOML file") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{p}: not valid TOML ({e}); fix the syntax") from None
    r = _Reader(p, text, data)
    sets = data.get("sets", {})
    if not isinstance(sets, dict) or name not in sets:
        raise InputError(f"{p}: no parameter set {name!r}; present: "
                         f"{sorted(sets) if isinstance(sets, dict) else []}")
    losses = r.build(LossParams, f"sets.{name}")
    if losses.insertion_kinetic_mm > losses.insertion_stick_mm:
        raise InputError(f"{r.where(f'sets.{name}', 'insertion_kinetic_mm')}: [sets.{name}] "
                         f"insertion_kinetic_mm must not exceed insertion_stick_mm")
    if losses.rotation_windup_kinetic_deg > losses.rotation_windup_deg:
        raise InputError(f"{r.where(f'sets.{name}', 'rotation_windup_kinetic_deg')}: "
                         f"[sets.{name}] rotation_windup_kinetic_deg must not exceed "
                         f"rotation_windup_deg")
    return TwinParams(
        name=name,
        guidewire=r.build(ToolParams, "tools.guidewire"),
        catheter=r.build(ToolParams, "tools.catheter"),
        solver=r.build(SolverParams, "solver"),
        losses=losses,
        gravity_direction=r.vector("rig", "gravity_direction"),
        zero_bend_direction=r.vector("rig", "zero_bend_direction"),
        source=str(p),
    )
