"""Tool inventory (calibration/tools.toml), branch takeoffs and the catheter failure bound.

Failure bound (paper, failure analysis, eq. catheter_failure): a catheter with tip angle
theta and bent-tip length L launched into a branch of radius R taking off at alpha fails
when the lateral deviation d_dev = L sin|alpha - theta| exceeds R:  R < L sin|alpha - theta|.
The catheter chosen for a route is the one with the fewest predicted failures over the
branches on the way to the target, then the smallest worst misalignment |alpha - theta|.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from navigator.errors import InputError
from navigator.paths import calibration_file

DEFAULT_INVENTORY = calibration_file("tools.toml")


@dataclass(frozen=True)
class Catheter:
    name: str
    theta_deg: float       # tip bend angle from the shaft axis
    tip_length_mm: float   # L: bend vertex to distal tip
    description: str = ""


@dataclass(frozen=True)
class Guidewire:
    name: str
    tip_angle_deg: float
    radius_mm: float       # radius of curvature of the bent tip
    description: str = ""


@dataclass(frozen=True)
class Inventory:
    catheters: tuple[Catheter, ...]
    guidewires: tuple[Guidewire, ...]
    default_catheter: str
    default_guidewire: str
    source: str = ""

    def catheter(self, name: str) -> Catheter:
        for c in self.catheters:
            if c.name.lower() == name.strip().lower():
                return c
        raise InputError(f"{self.source}: no catheter {name!r}; known: "
                         f"{', '.join(c.name for c in self.catheters)}")


def _num(table: dict, key: str, where: str, lo: float, hi: float) -> float:
    if key not in table:
        raise InputError(f"{where}: missing field {key!r}")
    v = table[key]
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not lo < float(v) <= hi:
        raise InputError(f"{where}: field {key!r} = {v!r} must be a number in ({lo}, {hi}]")
    return float(v)


def load_inventory(path: str | Path | None = None) -> Inventory:
    """Read a tool inventory TOML (default calibration/tools.toml); InputError naming the field."""
    p = Path(path) if path is not None else DEFAULT_INVENTORY
    if not p.exists():
        raise InputError(f"tool inventory {p} does not exist; pass --inventory FILE "
                         f"(template: {DEFAULT_INVENTORY})")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{p}: invalid TOML ({err})") from None
    cats, wires = [], []
    for i, t in enumerate(data.get("catheter", [])):
        where = f"{p} [[catheter]] #{i + 1}"
        if not isinstance(t.get("name"), str) or not t["name"].strip():
            raise InputError(f"{where}: missing field 'name'")
        cats.append(Catheter(t["name"], _num(t, "theta_deg", where, 0, 180),
                             _num(t, "tip_length_mm", where, 0, 500), str(t.get("description", ""))))
    for i, t in enumerate(data.get("guidewire", [])):
        where = f"{p} [[guidewire]] #{i + 1}"
        if not isinstance(t.get("name"), str) or not t["name"].strip():
            raise InputError(f"{where}: missing field 'name'")
        wires.append(Guidewire(t["name"], _num(t, "tip_angle_deg", where, 0, 180),
                               _num(t, "radius_mm", where, 0, 500), str(t.get("description", ""))))
    if not cats:
        raise InputError(f"{p}: no [[catheter]] entries")
    names = [c.name.lower() for c in cats]
    if len(set(names)) != len(names):
        raise InputError(f"{p}: catheter names must be unique")
    inv = Inventory(tuple(cats), tuple(wires), str(data.get("default_catheter", cats[0].name)),
                    str(data.get("default_guidewire", wires[0].name if wires else "")), str(p))
    inv.catheter(inv.default_catheter)  # must exist
    return inv


# ------------------------------------------------------------------- failure bound
def lateral_deviation_mm(L_mm: float, alpha_deg: float, theta_deg: float) -> float:
    """d_dev = L sin|alpha - theta| (paper, failure analysis)."""
    return L_mm * math.sin(math.radians(abs(alpha_deg - theta_deg)))


def launch_fails(R_mm: float, L_mm: float, alpha_deg: float, theta_deg: float) -> bool:
    """Failure condition R < L sin|alpha - theta| (eq. catheter_failure)."""
    return R_mm < lateral_deviation_mm(L_mm, alpha_deg, theta_deg)


@dataclass(frozen=True)
class Takeoff:
    """A branch on the route: takeoff angle alpha from its parent (deg) and radius R (mm)."""

    branch: str
    alpha_deg: float
    radius_mm: float
    source: str  # "phantom" (the builder's centerlines) or "landmarks" (estimated here)


def _as_takeoff(branch: str, v) -> Takeoff:
    if isinstance(v, dict):
        a = v.get("alpha_deg", v.get("alpha"))
        r = v.get("radius_mm", v.get("radius", v.get("R")))
    elif hasattr(v, "alpha_deg"):
        a, r = v.alpha_deg, getattr(v, "radius_mm", getattr(v, "radius", None))
    else:
        a, r = v[0], v[1]
    return Takeoff(branch, float(a), float(r), "phantom")


def _axis_at(anatomy, point: np.ndarray, radius: float, away_from: np.ndarray) -> np.ndarray:
    """Unit vessel axis at `point` (from the nearby wall normals), oriented away from `away_from`."""
    from navigator.planning.start import vessel_axis

    ax = vessel_axis(anatomy, point, radius)
    if np.dot(ax, point - away_from) < 0:
        ax = -ax
    return ax / np.linalg.norm(ax)


def _polyline_direction(P: np.ndarray, from_start: bool, length_mm: float = 20.0) -> np.ndarray:
    """Unit direction of the first (or last) ~length_mm of a polyline, along its order."""
    Q = P if from_start else P[::-1]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Q, axis=0), axis=1))])
    k = int(np.searchsorted(s, length_mm))
    k = min(max(k, 1), len(Q) - 1)
    d = Q[k] - Q[0] if from_start else Q[0] - Q[k]
    return d / np.linalg.norm(d)


def takeoffs_from_landmarks(anatomy, target: str) -> list[Takeoff]:
    """Estimate alpha and R of each branch on the way to `target` from the landmarks.

    R: local vessel radius at the branch label's first point. Branch axis: the direction of
    the first ~20 mm of the label's polyline when it has several points (ordered from the
    ostium), else the axis of the wall around the point (`start.vessel_axis`), oriented
    away from the arch. Parent direction: the catheter's direction of travel in the parent
    at the ostium: across the arch for a branch of the
    aorta (descending_aorta -> ascending_aorta landmarks, else +z), the direction of the
    last ~20 mm of the parent branch's polyline for a sub-branch (BCA for RCCA). alpha is the angle between the two, in [0, 180].
    """
    from navigator.anatomy.regions import ON_THE_WAY, local_radius

    route = (*ON_THE_WAY[target], target)
    marks = anatomy.landmarks
    arch_pts = [marks[k][0] for k in ("ascending_aorta", "descending_aorta") if k in marks]
    arch_c = np.mean(arch_pts, axis=0) if arch_pts else anatomy.vertices.mean(axis=0)
    out: list[Takeoff] = []
    prev_end_axis = None
    for b in route:
        if b not in marks:
            continue
        P = marks[b]
        R = float(local_radius(anatomy, P[0]))
        if len(P) >= 2:
            axis = _polyline_direction(P, from_start=True)
        else:
            axis = _axis_at(anatomy, P[0], R, arch_c)
        if prev_end_axis is not None:
            parent = prev_end_axis
        elif "ascending_aorta" in marks and "descending_aorta" in marks:
            parent = marks["ascending_aorta"][0] - marks["descending_aorta"][0]
            parent = parent / np.linalg.norm(parent)
        else:
            parent = np.array([0.0, 0.0, 1.0])
        alpha = math.degrees(math.acos(float(np.clip(np.dot(axis, parent), -1, 1))))
        out.append(Takeoff(b, alpha, R, "landmarks"))
        prev_end_axis = _polyline_direction(P, from_start=False) if len(P) >= 2 else axis
    return out


def route_takeoffs(anatomy, target: str) -> list[Takeoff]:
    """alpha, R of each branch on the way to the target: the phantom builder's values for a
    built-in phantom (phantoms.branch_takeoff), else estimated from the landmarks."""
    from navigator.anatomy.model import canonical_label
    from navigator.anatomy.regions import ON_THE_WAY

    tgt = canonical_label(target) or target
    route = (*ON_THE_WAY.get(tgt, ()), tgt)
    kind = (anatomy.name or "").lower()
    if kind in ("classic", "bovine", "vertebral"):
        try:
            from navigator.anatomy.phantoms import branch_takeoff

            table = branch_takeoff(kind)
            got = [_as_takeoff(b, table[b]) for b in route if b in table]
            if got:
                return got
        except ImportError:
            pass
    return takeoffs_from_landmarks(anatomy, tgt)


@dataclass(frozen=True)
class Check:
    """Failure-bound evaluation of one catheter on one branch."""

    catheter: str
    theta_deg: float
    tip_length_mm: float
    branch: str
    alpha_deg: float
    radius_mm: float
    misalignment_deg: float
    deviation_mm: float
    fails: bool

    def to_dict(self) -> dict:
        return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def evaluate(inventory: Inventory, takeoffs: list[Takeoff]) -> list[Check]:
    """Every catheter against every branch of the route."""
    out = []
    for c in inventory.catheters:
        for t in takeoffs:
            out.append(Check(c.name, c.theta_deg, c.tip_length_mm, t.branch, t.alpha_deg,
                             t.radius_mm, abs(t.alpha_deg - c.theta_deg),
                             lateral_deviation_mm(c.tip_length_mm, t.alpha_deg, c.theta_deg),
                             launch_fails(t.radius_mm, c.tip_length_mm, t.alpha_deg, c.theta_deg)))
    return out


def choose_catheter(inventory: Inventory, takeoffs: list[Takeoff]) -> tuple[Catheter, list[Check]]:
    """The catheter with the fewest predicted failures, then the least worst misalignment."""
    checks = evaluate(inventory, takeoffs)
    if not takeoffs:
        return inventory.catheter(inventory.default_catheter), checks

    def score(c: Catheter):
        mine = [k for k in checks if k.catheter == c.name]
        return (sum(k.fails for k in mine), max(k.misalignment_deg for k in mine),
                max(k.deviation_mm for k in mine))

    best = min(inventory.catheters, key=score)
    return best, checks
