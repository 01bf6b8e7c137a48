"""`Plan`: the planner's output, written to and read from JSON (format in CONTRACTS.md).

JSON keys (one object): anatomy, target, success, reason, iterations, time_s, tree_size,
catheter, theta_deg, backend, seed, params, start_point, start_direction, path_length_mm,
primitives (counts along the path), nodes [{point, normal, face, primitive[, tip]}],
steps [{index, primitive, absolute: AXES, relative: AXES[, ...]}] with AXES the four robot
axes in mm / deg. Absolute axes are measured from the start configuration.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from navigator.errors import InputError

AXES = ("guidewire_insertion_mm", "guidewire_rotation_deg",
        "catheter_insertion_mm", "catheter_rotation_deg")
PRIMITIVES = ("start", "glide", "rebound", "launch")


@dataclass(frozen=True)
class PlanNode:
    """One surface-contact node of the path: point and normal (mm, unit), face, primitive.

    `tip` is the virtual catheter tip q_tip (mm) for a launch node, else None.
    """

    point: tuple[float, float, float]
    normal: tuple[float, float, float]
    face: int
    primitive: str
    tip: tuple[float, float, float] | None = None

    def to_dict(self) -> dict:
        d = {"point": list(self.point), "normal": list(self.normal), "face": int(self.face),
             "primitive": self.primitive}
        if self.tip is not None:
            d["tip"] = list(self.tip)
        return d


@dataclass(frozen=True)
class Plan:
    """A planned path from the start node to the goal region, plus its robot steps."""

    anatomy: str
    target: str
    success: bool
    iterations: int
    time_s: float
    tree_size: int
    catheter: str | None
    theta_deg: float
    nodes: tuple[PlanNode, ...] = ()
    steps: tuple[dict, ...] = ()
    reason: str = ""
    backend: str = "fast"
    seed: int = 0
    params: dict = field(default_factory=dict)
    start_point: tuple[float, float, float] | None = None
    start_direction: tuple[float, float, float] | None = None
    stats: dict = field(default_factory=dict)
    # the grown tree, in memory only (not in JSON): points (N,3), parent (N,), primitive (N,)
    tree: object | None = field(default=None, compare=False, repr=False)

    @property
    def points(self) -> np.ndarray:
        """(K, 3) mm: the path's node points."""
        return np.array([n.point for n in self.nodes], dtype=np.float64).reshape(-1, 3)

    @property
    def path_length_mm(self) -> float:
        """Length of the wire path (through q_tip for launches), mm."""
        total = 0.0
        for a, b in zip(self.nodes[:-1], self.nodes[1:]):
            pa, pb = np.asarray(a.point), np.asarray(b.point)
            if b.tip is not None:
                t = np.asarray(b.tip)
                total += float(np.linalg.norm(t - pa) + np.linalg.norm(pb - t))
            else:
                total += float(np.linalg.norm(pb - pa))
        return total

    @property
    def primitive_counts(self) -> dict[str, int]:
        """Edges of the path by primitive (the start node not counted)."""
        counts = {p: 0 for p in PRIMITIVES[1:]}
        for n in self.nodes[1:]:
            counts[n.primitive] = counts.get(n.primitive, 0) + 1
        return counts

    def summary(self) -> dict:
        """The fields the CLI prints (also the `--json` object without nodes/steps)."""
        return {"anatomy": self.anatomy, "target": self.target, "success": self.success,
                "reason": self.reason, "iterations": self.iterations,
                "time_s": round(self.time_s, 6), "tree_size": self.tree_size,
                "path_length_mm": round(self.path_length_mm, 3),
                "path_nodes": len(self.nodes), "primitives": self.primitive_counts,
                "catheter": self.catheter, "theta_deg": self.theta_deg,
                "backend": self.backend, "seed": self.seed}

    def to_dict(self) -> dict:
        d = self.summary()
        d.update({"params": self.params, "stats": self.stats,
                  "start_point": None if self.start_point is None else list(self.start_point),
                  "start_direction": (None if self.start_direction is None
                                      else list(self.start_direction)),
                  "nodes": [n.to_dict() for n in self.nodes],
                  "steps": [{k: v.copy() if isinstance(v, (dict, list)) else v
                             for k, v in s.items()} for s in self.steps]})  # a copy to change
        return d

    def to_json(self, path: str | Path | None = None) -> str:
        """The plan as a JSON string; also written to `path` when given."""
        text = json.dumps(self.to_dict(), indent=1)
        if path is not None:
            Path(path).write_text(text + "\n")
        return text

    @classmethod
    def from_dict(cls, d: dict, where: str = "plan") -> "Plan":
        try:
            nodes = tuple(
                PlanNode(point=tuple(float(x) for x in n["point"]),
                         normal=tuple(float(x) for x in n["normal"]), face=int(n["face"]),
                         primitive=str(n["primitive"]),
                         tip=None if n.get("tip") is None else tuple(float(x) for x in n["tip"]))
                for n in d["nodes"])
            for i, s in enumerate(d.get("steps", [])):
                for key in ("absolute", "relative"):
                    missing = [a for a in AXES if a not in s[key]]
                    if missing:
                        raise KeyError(f"steps[{i}].{key}.{missing[0]}")
            sp, sd = d.get("start_point"), d.get("start_direction")
            return cls(anatomy=str(d["anatomy"]), target=str(d["target"]),
                       success=bool(d["success"]), iterations=int(d["iterations"]),
                       time_s=float(d["time_s"]), tree_size=int(d["tree_size"]),
                       catheter=d.get("catheter"), theta_deg=float(d.get("theta_deg", 30.0)),
                       nodes=nodes, steps=tuple(d.get("steps", [])),
                       reason=str(d.get("reason", "")), backend=str(d.get("backend", "fast")),
                       seed=int(d.get("seed", 0)), params=dict(d.get("params", {})),
                       start_point=None if sp is None else tuple(sp),
                       start_direction=None if sd is None else tuple(sd),
                       stats=dict(d.get("stats", {})))
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"{where}: not a plan file, missing or bad field {err}; "
                             "write one with `navigator plan ... -o plan.json`") from None

    @classmethod
    def from_json(cls, path_or_text: str | Path) -> "Plan":
        """Read a plan from a JSON file path (or a JSON string)."""
        p = Path(path_or_text) if not str(path_or_text).lstrip().startswith("{") else None
        if p is not None:
            if not p.exists():
                raise InputError(f"plan file {p} does not exist")
            text, where = p.read_text(), str(p)
        else:
            text, where = str(path_or_text), "plan JSON"
        try:
            d = json.loads(text)
        except json.JSONDecodeError as err:
            raise InputError(f"{where}, line {err.lineno}: invalid JSON ({err.msg})") from None
        return cls.from_dict(d, where)
