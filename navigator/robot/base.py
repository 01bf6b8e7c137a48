"""The robot interface every stage talks to, and `open_robot(spec)` to get one.

Four degrees of freedom, millimetres and degrees, named as in the plan JSON `AXES`.
"""

from __future__ import annotations

import abc
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from navigator.errors import InputError, RobotError

AXES = ("guidewire_insertion_mm", "guidewire_rotation_deg",
        "catheter_insertion_mm", "catheter_rotation_deg")


@dataclass(frozen=True)
class AxisPositions:
    """Positions of the four axes: insertions in mm, rotations in degrees."""

    guidewire_insertion_mm: float = 0.0
    guidewire_rotation_deg: float = 0.0
    catheter_insertion_mm: float = 0.0
    catheter_rotation_deg: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict, where: str = "axes") -> "AxisPositions":
        """Build from a dict with (a subset of) the AXES keys; unknown keys are an error."""
        if not isinstance(data, dict):
            raise InputError(f"{where}: expected an object with {', '.join(AXES)}, got {data!r}")
        unknown = set(data) - set(AXES)
        if unknown:
            raise InputError(f"{where}: unknown axis name(s) {sorted(unknown)}; "
                             f"allowed: {', '.join(AXES)}")
        vals = {}
        for k, v in data.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"{where}.{k}: expected a finite number, got {v!r}")
            vals[k] = float(v)
        return cls(**vals)

    def replace(self, **kw: float) -> "AxisPositions":
        return AxisPositions(**{**self.as_dict(), **kw})


@dataclass(frozen=True)
class Event:
    """Something the controller or the driver reported: kind in
    alarm | message | fault | warning | reset | info."""

    timestamp: float
    kind: str
    message: str


@dataclass(frozen=True)
class RobotStatus:
    """A snapshot: controller state (Idle, Run, Hold, Jog, Alarm, Door, Check, Home, Sleep,
    Tool, or Offline / Unknown), work and machine positions (mm, deg), and the driver's view.

    `held`: the driver latched a fault and refuses motion until `recover()`.
    `age_s`: seconds since the controller's last status report (stale if large).
    """

    state: str
    positions: AxisPositions
    machine: AxisPositions
    substate: int | None = None
    feed: float | None = None
    buffer_blocks: int | None = None
    buffer_bytes: int | None = None
    line_number: int | None = None
    pins: str = ""
    alarm: int | None = None
    held: bool = False
    fault: str | None = None
    age_s: float = 0.0
    fields: dict[str, str] = field(default_factory=dict)

    @property
    def idle(self) -> bool:
        return self.state == "Idle"

    def as_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["positions"] = self.positions.as_dict()
        d["machine"] = self.machine.as_dict()
        return d


class MotionRefused(RobotError):
    """A motion was refused before anything was sent (limits, step size, latched fault)."""


class Robot(abc.ABC):
    """connect / status / move / hold / resume / reset / close; wait_idle; recover."""

    @abc.abstractmethod
    def connect(self) -> None: ...

    @abc.abstractmethod
    def status(self) -> RobotStatus: ...

    @abc.abstractmethod
    def move(self, target: AxisPositions, move_id: str) -> None:
        """Queue one straight move to absolute `target` (mm, deg); sent exactly once."""

    @abc.abstractmethod
    def wait_idle(self, timeout_s: float) -> RobotStatus: ...

    @abc.abstractmethod
    def hold(self) -> None: ...

    @abc.abstractmethod
    def resume(self) -> None: ...

    @abc.abstractmethod
    def reset(self) -> None: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    def recover(self) -> RobotStatus:
        """Clear a latched fault so motion is accepted again."""
        return self.status()

    def home(self) -> None:
        raise MotionRefused(f"{type(self).__name__} cannot home")

    def unlock(self) -> None:
        raise MotionRefused(f"{type(self).__name__} cannot unlock")

    def jog(self, delta: AxisPositions, feed: float | None = None) -> None:
        raise MotionRefused(f"{type(self).__name__} cannot jog")

    def jog_cancel(self) -> None:
        return None

    def events(self) -> list[Event]:
        """Events since the last call (alarms, [MSG:], faults, warnings)."""
        return []

    def __enter__(self) -> "Robot":
        self.connect()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is KeyboardInterrupt:
            self.hold()
        self.close()


class NullRobot(Robot):
    """`none`: replay / offline. Reports status, accepts nothing that moves."""

    def __init__(self, positions: AxisPositions | None = None):
        self._positions = positions or AxisPositions()

    def connect(self) -> None:
        return None

    def status(self) -> RobotStatus:
        return RobotStatus(state="Offline", positions=self._positions, machine=self._positions)

    def _refuse(self, what: str) -> None:
        raise MotionRefused(f"robot 'none' (replay/offline) refuses {what}: no robot is "
                            "attached; use sim or serial:PORT to move")

    def move(self, target: AxisPositions, move_id: str) -> None:
        self._refuse(f"move {move_id!r}")

    def jog(self, delta: AxisPositions, feed: float | None = None) -> None:
        self._refuse("jog")

    def home(self) -> None:
        self._refuse("homing")

    def unlock(self) -> None:
        return None

    def resume(self) -> None:
        self._refuse("resume")

    def wait_idle(self, timeout_s: float) -> RobotStatus:
        return self.status()

    def hold(self) -> None:
        return None

    def reset(self) -> None:
        return None

    def close(self) -> None:
        return None


class DryRunRobot(NullRobot):
    """`run --robot none`: nothing is attached, so nothing moves; every move the loop decides
    is accepted and kept in `moves` (the commands are logged as in a real run), and the
    status reports the last target. For following a recorded or live feed without a robot."""

    def __init__(self, positions: AxisPositions | None = None):
        super().__init__(positions)
        self.moves: list[tuple[str, AxisPositions]] = []

    def status(self) -> RobotStatus:
        return RobotStatus(state="Idle", positions=self._positions, machine=self._positions)

    def move(self, target: AxisPositions, move_id: str) -> None:
        self.moves.append((move_id, target))
        self._positions = target


def open_robot(spec: str, config_path: str | Path | None = None, *,
               speedup: float | None = None) -> Robot:
    """A robot from a spec string (not yet connected: call `connect()` or use `with`).

    `serial:PORT` (a device path or any pyserial URL: `loop://`, `socket://host:port`), a bare
    device path, `sim` (in-repo simulated controller on a pty, same serial driver; `speedup`
    overrides the configured time factor), or `none` (offline: refuses motion).
    """
    from navigator.robot.config import load_config

    spec = (spec or "").strip()
    if spec == "none":
        return NullRobot()
    config = load_config(config_path)
    from navigator.robot.driver import GrblHalRobot

    if spec == "sim":
        from navigator.robot.simulator import SimulatedController

        sim = SimulatedController(config, speedup=speedup)
        port = sim.start()
        robot = GrblHalRobot(config, port, simulator=sim)
        return robot
    if spec.startswith("serial:"):
        port = spec[len("serial:"):]
    elif spec.startswith(("/", "loop://", "socket://", "rfc2217://", "COM")):
        port = spec
    else:
        raise InputError(f"robot spec {spec!r} not understood: use serial:PORT, sim or none")
    if not port:
        raise InputError("robot spec 'serial:' needs a port, e.g. serial:/dev/ttyACM0")
    return GrblHalRobot(config, port)
