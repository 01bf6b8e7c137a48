"""Load and validate `calibration/robot.toml` (link, timeouts, motion, the four axes)."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

from navigator.errors import InputError
from navigator.paths import calibration_file
from navigator.robot.base import AXES

DEFAULT_PATH = calibration_file("robot.toml")


@dataclass(frozen=True)
class AxisConfig:
    """One degree of freedom: controller letter, units per step, rates (units/min),
    acceleration (units/s^2), travel limits and largest single step (units)."""

    name: str
    letter: str
    rotary: bool
    steps_per_unit: float
    max_rate_per_min: float
    acceleration_per_s2: float
    min: float
    max: float
    max_step: float

    @property
    def unit(self) -> str:
        return "deg" if self.name.endswith("_deg") else "mm"


@dataclass(frozen=True)
class RobotConfig:
    path: str
    port: str
    baud: int
    rx_buffer_bytes: int
    max_line_chars: int
    connect_s: float
    command_s: float
    ack_s: float
    status_poll_s: float
    status_stale_s: float
    homing_s: float
    jog_cancel_s: float
    idle_margin_s: float
    feed_mode: str
    rate_fraction: float
    jog_rate_fraction: float
    position_tolerance_mm: float
    position_tolerance_deg: float
    decimals: int
    axes: tuple[AxisConfig, ...]
    sim_speedup: float
    sim_axes: str
    sim_planner_blocks: int
    sim_rx_buffer_bytes: int

    def axis(self, name: str) -> AxisConfig:
        for a in self.axes:
            if a.name == name:
                return a
        raise KeyError(name)

    def tolerance(self, name: str) -> float:
        return self.position_tolerance_deg if name.endswith("_deg") else self.position_tolerance_mm

    def with_(self, **kw) -> "RobotConfig":
        """A copy with some fields changed (tests, CLI overrides)."""
        return replace(self, **kw)


class _Reader:
    def __init__(self, data: dict, path: str):
        self.data, self.path = data, path

    def table(self, *keys: str) -> dict:
        node = self.data
        for i, k in enumerate(keys):
            node = node.get(k) if isinstance(node, dict) else None
            if not isinstance(node, dict):
                raise InputError(f"{self.path}: missing table [{'.'.join(keys[:i + 1])}]")
        return node

    def get(self, table: tuple[str, ...], key: str, kind, *, positive=False, nonneg=False,
            default=None, choices=None):
        t = self.table(*table)
        where = f"{self.path}: [{'.'.join(table)}] {key}"
        if key not in t:
            if default is not None:
                return default
            raise InputError(f"{where} is missing")
        v = t[key]
        if kind is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"{where} = {v!r}: expected a finite number")
            v = float(v)
        elif kind is int:
            if isinstance(v, bool) or not isinstance(v, int):
                raise InputError(f"{where} = {v!r}: expected an integer")
        elif not isinstance(v, kind):
            raise InputError(f"{where} = {v!r}: expected {kind.__name__}")
        if positive and not v > 0:
            raise InputError(f"{where} = {v!r}: must be > 0")
        if nonneg and v < 0:
            raise InputError(f"{where} = {v!r}: must be >= 0")
        if choices and v not in choices:
            raise InputError(f"{where} = {v!r}: must be one of {', '.join(choices)}")
        return v


def load_config(path: str | Path | None = None) -> RobotConfig:
    """Read and validate a robot TOML file (default `calibration/robot.toml`)."""
    p = Path(path) if path else DEFAULT_PATH
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(f"robot config {p} not found; pass --config FILE") from None
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"robot config {p}: {err}") from None
    r = _Reader(data, str(p))
    L, T, M, S = ("link",), ("timeouts",), ("motion",), ("simulator",)
    axes = []
    table = r.table("axes")
    unknown = set(table) - set(AXES)
    if unknown:
        raise InputError(f"{p}: unknown axis table(s) {sorted(unknown)}; allowed: {', '.join(AXES)}")
    for name in AXES:
        if name not in table:
            raise InputError(f"{p}: missing table [axes.{name}]")
        A = ("axes", name)
        letter = r.get(A, "letter", str)
        if len(letter) != 1 or letter.upper() not in "XYZABCUVW":
            raise InputError(f"{p}: [axes.{name}] letter = {letter!r}: one of X Y Z A B C U V W")
        ax = AxisConfig(
            name=name, letter=letter.upper(), rotary=r.get(A, "rotary", bool),
            steps_per_unit=r.get(A, "steps_per_unit", float, positive=True),
            max_rate_per_min=r.get(A, "max_rate_per_min", float, positive=True),
            acceleration_per_s2=r.get(A, "acceleration_per_s2", float, positive=True),
            min=r.get(A, "min", float), max=r.get(A, "max", float),
            max_step=r.get(A, "max_step", float, positive=True))
        if not ax.min < ax.max:
            raise InputError(f"{p}: [axes.{name}] min = {ax.min} must be below max = {ax.max}")
        if ax.rotary != name.endswith("_deg"):
            raise InputError(f"{p}: [axes.{name}] rotary = {ax.rotary}: an axis in "
                             f"{'degrees' if name.endswith('_deg') else 'mm'} must have rotary = "
                             f"{'true' if name.endswith('_deg') else 'false'}")
        axes.append(ax)
    letters = [a.letter for a in axes]
    if len(set(letters)) != len(letters):
        raise InputError(f"{p}: two axes share a controller letter: {letters}")
    cfg = RobotConfig(
        path=str(p), port=r.get(L, "port", str), baud=r.get(L, "baud", int, positive=True),
        rx_buffer_bytes=r.get(L, "rx_buffer_bytes", int, positive=True),
        max_line_chars=r.get(L, "max_line_chars", int, positive=True),
        connect_s=r.get(T, "connect_s", float, positive=True),
        command_s=r.get(T, "command_s", float, positive=True),
        ack_s=r.get(T, "ack_s", float, positive=True),
        status_poll_s=r.get(T, "status_poll_s", float, positive=True),
        status_stale_s=r.get(T, "status_stale_s", float, positive=True),
        homing_s=r.get(T, "homing_s", float, positive=True),
        jog_cancel_s=r.get(T, "jog_cancel_s", float, positive=True),
        idle_margin_s=r.get(T, "idle_margin_s", float, positive=True),
        feed_mode=r.get(M, "feed_mode", str, choices=("vector", "inverse_time")),
        rate_fraction=r.get(M, "rate_fraction", float, positive=True),
        jog_rate_fraction=r.get(M, "jog_rate_fraction", float, positive=True),
        position_tolerance_mm=r.get(M, "position_tolerance_mm", float, positive=True),
        position_tolerance_deg=r.get(M, "position_tolerance_deg", float, positive=True),
        decimals=r.get(M, "decimals", int, positive=True),
        axes=tuple(axes),
        sim_speedup=r.get(S, "speedup", float, positive=True, default=1.0),
        sim_axes=r.get(S, "axes", str, default="XYZAB").upper(),
        sim_planner_blocks=r.get(S, "planner_blocks", int, positive=True, default=35),
        sim_rx_buffer_bytes=r.get(S, "rx_buffer_bytes", int, positive=True, default=1024),
    )
    for key in ("rate_fraction", "jog_rate_fraction"):
        if getattr(cfg, key) > 1:
            raise InputError(f"{p}: [motion] {key} = {getattr(cfg, key)}: must be in (0, 1]")
    if cfg.status_stale_s <= 2 * cfg.status_poll_s:
        raise InputError(f"{p}: [timeouts] status_stale_s = {cfg.status_stale_s} must exceed "
                         f"twice status_poll_s = {cfg.status_poll_s} (a '?' may go unanswered)")
    return cfg
