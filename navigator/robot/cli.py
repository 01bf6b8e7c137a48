"""`navigator robot ...`: status, home, unlock, hold, resume, jog, move, execute, sim.

--port takes `serial:PORT` (or a bare device path / pyserial URL), `sim` (a simulated
controller started in-process for this one command: handy for demos, its state does not
outlive the command; use `navigator robot sim` for a persistent one) or `none`.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional

import typer

from navigator.errors import InputError, RobotError

robot_app = typer.Typer(help="The 4-DOF robot over serial (grblHAL G-code).",
                        no_args_is_help=True)

PortOpt = typer.Option(None, "--port", help="serial:PORT | sim | none (default: [link] port "
                       "of the config)")
ConfigOpt = typer.Option(None, "--config", help="robot TOML (default calibration/robot.toml)")
JsonOpt = typer.Option(False, "--json", help="machine-readable output")
DryOpt = typer.Option(False, "--dry-run", help="print the G-code, send nothing")
AXIS_OPTS = {
    "guidewire_insertion_mm": ("--guidewire-insertion", "MM"),
    "guidewire_rotation_deg": ("--guidewire-rotation", "DEG"),
    "catheter_insertion_mm": ("--catheter-insertion", "MM"),
    "catheter_rotation_deg": ("--catheter-rotation", "DEG"),
}


def _spec(port: str | None, config: Path | None) -> str:
    if port:
        return port
    from navigator.robot.config import load_config

    return f"serial:{load_config(config).port}"


def _open(port: str | None, config: Path | None):
    from navigator.robot.base import open_robot

    robot = open_robot(_spec(port, config), config)
    robot.connect()
    return robot


def _num(x):
    return None if isinstance(x, float) and not math.isfinite(x) else x


def _print_status(st, as_json: bool) -> None:
    if as_json:
        d = st.as_dict()
        d = {k: _num(v) for k, v in d.items()}
        typer.echo(json.dumps(d, indent=2))
        return
    sub = f":{st.substate}" if st.substate is not None else ""
    typer.echo(f"state: {st.state}{sub}" + (f"   HELD: {st.fault}" if st.fault else ""))
    for name, value in st.positions.as_dict().items():
        unit = "deg" if name.endswith("_deg") else "mm"
        label = name.rsplit("_", 1)[0]
        typer.echo(f"  {label:<20} "
                   f"{value:10.3f} {unit}")


def _events(robot) -> None:
    for ev in robot.events():
        if ev.kind in ("alarm", "fault", "warning", "message"):
            typer.secho(f"[{ev.kind}] {ev.message}", err=True,
                        fg=typer.colors.YELLOW if ev.kind != "fault" else typer.colors.RED)


def _run(port, config, fn):
    """Open, run fn(robot), always close; Ctrl-C holds the robot first."""
    robot = _open(port, config)
    try:
        return fn(robot)
    except KeyboardInterrupt:
        robot.hold()
        typer.secho("interrupted: feed hold sent, robot held", err=True, fg=typer.colors.RED)
        raise  # the root CLI turns it into "aborted", exit 130
    finally:
        _events(robot)
        robot.close()


def _act_then_status(port, config, as_json: bool, action: str) -> None:
    """Call robot.<action>() and print the status it leaves."""
    def go(r):
        getattr(r, action)()
        _print_status(r.status(), as_json)
    _run(port, config, go)


@robot_app.command("status")
def status_cmd(port: Optional[str] = PortOpt, config: Optional[Path] = ConfigOpt,
               as_json: bool = JsonOpt) -> None:
    """Print the controller state and the four positions (mm, deg)."""
    _run(port, config, lambda r: _print_status(r.status(), as_json))


@robot_app.command("home")
def home_cmd(port: Optional[str] = PortOpt, config: Optional[Path] = ConfigOpt,
             as_json: bool = JsonOpt) -> None:
    """Run the homing cycle ($H) and wait until it completes."""
    _act_then_status(port, config, as_json, "home")


@robot_app.command("unlock")
def unlock_cmd(port: Optional[str] = PortOpt, config: Optional[Path] = ConfigOpt,
               as_json: bool = JsonOpt) -> None:
    """Clear an alarm lock ($X). Re-home if the position may have been lost."""
    _act_then_status(port, config, as_json, "unlock")


@robot_app.command("hold")
def hold_cmd(port: Optional[str] = PortOpt, config: Optional[Path] = ConfigOpt,
             as_json: bool = JsonOpt) -> None:
    """Feed hold ('!'): decelerate and stop."""
    _act_then_status(port, config, as_json, "hold")


@robot_app.command("resume")
def resume_cmd(port: Optional[str] = PortOpt, config: Optional[Path] = ConfigOpt,
               as_json: bool = JsonOpt) -> None:
    """Cycle start ('~') after a hold."""
    robot = _open(port, config)
    try:
        robot.resume()
        _print_status(robot.status(), as_json)
    finally:
        from navigator.robot.driver import GrblHalRobot

        if isinstance(robot, GrblHalRobot):
            robot.close(hold_if_moving=False)  # the user asked it to move on
        else:
            robot.close()


def _axes_from_opts(values: dict, base) -> "AxisPositions":  # noqa: F821
    from navigator.robot.base import AxisPositions

    given = {k: v for k, v in values.items() if v is not None}
    if not given:
        raise InputError("give at least one of " + ", ".join(o for o, _ in AXIS_OPTS.values()))
    return AxisPositions(**{**base.as_dict(), **given})


@robot_app.command("move")
def move_cmd(
    guidewire_insertion: Optional[float] = typer.Option(None, "--guidewire-insertion", metavar="MM"),
    guidewire_rotation: Optional[float] = typer.Option(None, "--guidewire-rotation", metavar="DEG"),
    catheter_insertion: Optional[float] = typer.Option(None, "--catheter-insertion", metavar="MM"),
    catheter_rotation: Optional[float] = typer.Option(None, "--catheter-rotation", metavar="DEG"),
    port: Optional[str] = PortOpt, config: Optional[Path] = ConfigOpt,
    dry_run: bool = DryOpt, as_json: bool = JsonOpt,
) -> None:
    """Move to absolute targets (unnamed axes stay) and return when idle there."""
    import uuid

    from navigator.robot.driver import plan_gcode

    values = {"guidewire_insertion_mm": guidewire_insertion,
              "guidewire_rotation_deg": guidewire_rotation,
              "catheter_insertion_mm": catheter_insertion,
              "catheter_rotation_deg": catheter_rotation}

    def go(r):
        start = r.status().positions
        target = _axes_from_opts(values, start)
        if dry_run:
            line, _ = plan_gcode(r.config, start, target) if hasattr(r, "config") else (None, 0)
            typer.echo(line or "(no motion)")
            return
        r.move(target, move_id=f"cli-move-{uuid.uuid4().hex[:8]}")
        st = r.wait_idle(getattr(r, "last_move_s", 0.0) * 2 + r.config.idle_margin_s)
        _print_status(st, as_json)
    _run(port, config, go)


@robot_app.command("jog")
def jog_cmd(
    guidewire_insertion: Optional[float] = typer.Option(None, "--guidewire-insertion", metavar="MM"),
    guidewire_rotation: Optional[float] = typer.Option(None, "--guidewire-rotation", metavar="DEG"),
    catheter_insertion: Optional[float] = typer.Option(None, "--catheter-insertion", metavar="MM"),
    catheter_rotation: Optional[float] = typer.Option(None, "--catheter-rotation", metavar="DEG"),
    feed: Optional[float] = typer.Option(None, "--feed", help="units/min over the vector"),
    port: Optional[str] = PortOpt, config: Optional[Path] = ConfigOpt,
    dry_run: bool = DryOpt, as_json: bool = JsonOpt,
) -> None:
    """Jog by relative amounts ($J=G91 ...); Ctrl-C cancels the jog."""
    from navigator.robot import protocol as P
    from navigator.robot.base import AxisPositions
    from navigator.robot.config import load_config

    values = {"guidewire_insertion_mm": guidewire_insertion,
              "guidewire_rotation_deg": guidewire_rotation,
              "catheter_insertion_mm": catheter_insertion,
              "catheter_rotation_deg": catheter_rotation}
    delta = _axes_from_opts(values, AxisPositions())
    if dry_run:
        cfg = load_config(config)
        d = {a.letter: getattr(delta, a.name) for a in cfg.axes if getattr(delta, a.name)}
        f, _ = P.feed_for_move(d, {a.letter: a.max_rate_per_min for a in cfg.axes},
                               cfg.jog_rate_fraction)
        typer.echo(P.format_jog(d, feed or f, cfg.decimals))
        return

    def go(r):
        r.jog(delta, feed)
        try:
            st = r.wait_idle(r.last_move_s * 2 + r.config.idle_margin_s)
        except KeyboardInterrupt:
            r.jog_cancel()
            raise
        _print_status(st, as_json)
    _run(port, config, go)


def _load_plan(path: Path):
    from navigator.robot.base import AXES, AxisPositions

    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"plan {path} not found") from None
    except json.JSONDecodeError as err:
        raise InputError(f"plan {path}: not JSON ({err})") from None
    steps = data.get("steps") if isinstance(data, dict) else None
    if not isinstance(steps, list) or not steps:
        raise InputError(f"plan {path}: needs a non-empty \"steps\" list (Plan.to_json)")
    out = []
    for i, step in enumerate(steps):
        where = f"{path}: steps[{i}].absolute"
        if not isinstance(step, dict) or "absolute" not in step:
            raise InputError(f"{where} is missing")
        absolute = step["absolute"]
        missing = [k for k in AXES if not isinstance(absolute, dict) or k not in absolute]
        if missing:
            raise InputError(f"{where} lacks {', '.join(missing)} (every step gives all four)")
        out.append((step.get("index", i), step.get("primitive", "?"),
                    AxisPositions.from_dict(absolute, where)))
    return out


@robot_app.command("execute")
def execute_cmd(
    plan: Path = typer.Argument(..., help="plan JSON (steps[i].absolute, mm/deg from the start)"),
    port: Optional[str] = PortOpt, config: Optional[Path] = ConfigOpt,
    dry_run: bool = DryOpt, as_json: bool = JsonOpt,
    zero_here: bool = typer.Option(False, "--zero-here",
                                   help="make the current position the plan's start (G10 L20)"),
) -> None:
    """Run a plan's IK steps in order, one move at a time, holding on any fault."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from navigator.robot.base import AxisPositions
    from navigator.robot.config import load_config
    from navigator.robot.driver import plan_gcode

    steps = _load_plan(plan)
    cfg = load_config(config)
    if dry_run:
        pos, n = AxisPositions(), 0
        for _index, _, target in steps:
            for sub in split_move(cfg, pos, target):
                n += 1
                line, _ = plan_gcode(cfg, pos, sub, n)
                typer.echo(line or f"(step {n}: no motion)")
                pos = sub
        return

    def go(r):
        st = r.status()
        if zero_here:
            r.set_origin_here()
            st = r.status()
        off = [n for n, v in st.positions.as_dict().items() if abs(v) > cfg.tolerance(n)]
        if off:
            raise RobotError(f"the robot is not at the plan's start (all axes 0): {off} differ "
                             f"({st.positions}); move there first or pass --zero-here")
        done = []
        console = Console(stderr=True)
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                      TextColumn("{task.fields[pos]}"), console=console) as bar:
            task = bar.add_task("executing", total=len(steps), pos="")
            start = st.positions
            for index, primitive, target in steps:
                bar.update(task, description=f"step {index} {primitive}")
                parts = split_move(cfg, start, target)
                try:
                    for k, sub in enumerate(parts, start=1):
                        mid = f"{plan.name}:{index}" + (f".{k}" if len(parts) > 1 else "")
                        r.move(sub, move_id=mid)
                        st = r.wait_idle(r.last_move_s * 2 + cfg.idle_margin_s)
                except RobotError as err:
                    raise RobotError(f"{plan.name} step {index} ({primitive}): {err}") from None
                start = target
                done.append(index)
                p = st.positions
                bar.update(task, advance=1, pos=(
                    f"gw {p.guidewire_insertion_mm:7.2f} mm {p.guidewire_rotation_deg:7.1f} deg"
                    f" | cath {p.catheter_insertion_mm:7.2f} mm {p.catheter_rotation_deg:7.1f} deg"))
        if as_json:
            typer.echo(json.dumps({"plan": str(plan), "steps_done": done,
                                   "final": st.positions.as_dict()}, indent=2))
        else:
            typer.echo(f"done: {len(done)} steps, robot idle at {st.positions}")
    _run(port, config, go)


def split_move(cfg, start, target) -> list:
    """Targets (AxisPositions) from start to target, each move within every axis' max_step
    (a plan step can be longer: a catheter catching up over the wire)."""
    from navigator.robot.base import AxisPositions

    a, b = start.as_dict(), target.as_dict()
    n = max([1] + [math.ceil(abs(b[ax.name] - a[ax.name]) / ax.max_step) for ax in cfg.axes])
    return [AxisPositions(**{k: a[k] + (b[k] - a[k]) * i / n for k in a}) for i in range(1, n + 1)]


@robot_app.command("sim")
def sim_cmd(config: Optional[Path] = ConfigOpt,
            speedup: Optional[float] = typer.Option(None, "--speedup",
                                                    help="simulated s per wall s"),
            link: Optional[Path] = typer.Option(None, "--link",
                                                help="also make a symlink to the pty here")) -> None:
    """Run the simulated grblHAL controller in the foreground; prints its pty path."""
    import time

    from navigator.robot.config import load_config
    from navigator.robot.simulator import SimulatedController

    sim = SimulatedController(load_config(config), speedup=speedup)
    path = sim.start()
    if link:
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(path)
    import signal

    def _terminate(*_):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _terminate)  # clean up the link on kill, too
    typer.echo(path, nl=True)
    typer.secho(f"simulated grblHAL controller on {path}"
                + (f" (link {link})" if link else "")
                + f"; connect with --port serial:{link or path}. Ctrl-C stops.", err=True)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        sim.stop()
        if link and link.is_symlink():
            link.unlink()


def bench_robot_cmd(moves: int = typer.Option(200, "--moves", help="moves to stream"),
                    speedup: float = typer.Option(1000.0, "--speedup"),
                    rx_buffer: int = typer.Option(1024, "--rx-buffer",
                                                  help="simulated RX bytes (GRBL: 128)")) -> None:
    """Link throughput against the simulator: character counting vs send-response."""
    from navigator.robot.bench import run_bench

    for line in run_bench(moves=moves, speedup=speedup, rx_buffer=rx_buffer):
        typer.echo(line)


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add the `robot` group and `bench robot`."""
    app.add_typer(robot_app, name="robot")
    bench.command("robot")(bench_robot_cmd)
