"""Commands of the closed loop: `run`, `demo`, `replay` and `bench loop`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from navigator.errors import InputError
from navigator.warmup import precompile


def _echo_summary(title: str, s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title, show_header=False)
    for k, v in s.items():
        if v is not None and k != "stage_ms":
            table.add_row(k, str(v))
    for k, v in (s.get("stage_ms") or {}).items():
        table.add_row(f"median {k}", f"{v:.2f}")
    Console().print(table)


def run_cmd(
    anatomy: str = typer.Argument(..., help="Built-in phantom (classic, bovine, vertebral) or mesh path."),
    target: str = typer.Option(..., "--target", help="lcca or rcca."),
    source: str = typer.Option("sim", "--source", help="camera:N | video:PATH | images:DIR | dicom:PATH | sim"),
    robot: str = typer.Option("sim", "--robot", help="serial:PORT | sim | none"),
    record: Optional[Path] = typer.Option(None, "--record", help="Write a recording directory."),
    rrd: Optional[Path] = typer.Option(None, "--rrd", help="rerun recording file (default: DIR/run.rrd with --record)."),
    connect: Optional[str] = typer.Option(None, "--connect", help="Stream to a running rerun viewer (host:port)."),
    landmarks: Optional[Path] = typer.Option(None, "--landmarks", help="Landmark pixels JSON for a live registration."),
    faces: Optional[int] = typer.Option(None, "--faces", help="Phantom resolution."),
    seed: int = typer.Option(0, "--seed"),
    twin: str = typer.Option("realistic", "--twin", help="Twin losses: realistic or perfect."),
    open_loop: bool = typer.Option(False, "--open-loop", help="Execute the plan without feedback (the paper's way)."),
    rotation: str = typer.Option("steered", "--rotation", help="steered (catheter backs the wire, roll searched by observation) or paper (the faithful IK of eq. wire_rotation)."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="Hold after this many commands."),
    one_plane: bool = typer.Option(False, "--one-plane", help="The twin without its biplane's second plane (RAO 45), which otherwise confirms a goal and looks when the steps run out."),
    source_b: Optional[str] = typer.Option(None, "--source-b", help="A live biplane's second plane (a --source SPEC): it confirms a goal, looks when the steps run out, and steers the last millimetres."),
    calibration_b: Optional[Path] = typer.Option(None, "--calibration-b", help="Plane B's C-arm calibration TOML ([carm], in plane A's world)."),
    landmarks_b: Optional[Path] = typer.Option(None, "--landmarks-b", help="Landmark pixels JSON of plane B's first frame (2+ also in --landmarks)."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Navigate to a target: plan, register, then command, observe and correct until the goal."""
    from dataclasses import replace

    from navigator.app import RunConfig, run_navigation
    from navigator.twin.rig import TwinSettings

    if rrd is not None and connect is not None:
        raise InputError("give either --rrd FILE or --connect ADDR, not both")
    cfg = RunConfig(anatomy=anatomy, faces=faces, target=target, source=source, robot=robot,
                    record=record, rrd=rrd, connect=connect, landmarks=landmarks, seed=seed,
                    twin=TwinSettings(losses=twin), closed_loop=not open_loop, rotation=rotation,
                    source_b=source_b, calibration_b=calibration_b, landmarks_b=landmarks_b)
    if one_plane:
        cfg = replace(cfg, twin_plane_b_deg=None)
    if max_steps is not None:
        cfg = replace(cfg, limits=replace(cfg.limits, max_steps=max_steps))
    cfg.check()
    precompile(say=None if as_json else typer.echo)
    res = run_navigation(cfg, progress=None if as_json else typer.echo)
    s = res.summary()
    if as_json:
        typer.echo(json.dumps(s))
    else:
        _echo_summary(f"{anatomy} -> {target.upper()}", s)
    if not res.outcome.success:
        raise typer.Exit(1)


def demo_cmd(
    out: Path = typer.Option(Path("navigator-demo"), "--out", help="Directory for the recording, .rrd and analysis."),
    target: str = typer.Option("rcca", "--target"),
    anatomy: str = typer.Option("classic", "--anatomy"),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """The whole loop on the classic phantom to the RCCA with the simulated C-arm and robot
    (realistic losses): writes a recording, its .rrd and the analysis, prints the numbers."""
    import time

    from navigator.analysis.cli import run_analysis
    from navigator.app import RunConfig, run_navigation

    stamp = time.strftime("%Y%m%d-%H%M%S")
    rec = out / f"{anatomy}-{target.lower()}-{stamp}"
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    precompile(say=typer.echo)
    res = run_navigation(RunConfig(anatomy=anatomy, target=target, record=rec, seed=seed),
                         progress=typer.echo)
    analysis = run_analysis([rec], out=rec / "analysis")
    s = res.summary()
    pooled = analysis.summary["pooled"]
    _echo_summary("navigator demo", s)
    typer.echo(f"recording:  {rec}")
    typer.echo(f"rerun log:  {res.rrd}   (open with: rerun {res.rrd})")
    typer.echo(f"analysis:   {analysis.json_path}  figure: {analysis.figure_path}")
    typer.echo("tracking error, paper's metric (mm at the isocentre; paper max 0.64): "
               f"{json.dumps(pooled['tracking_error_mm'])}")
    typer.echo("  each node against the frame that came nearest (a lower bound): "
               f"{json.dumps(pooled['tracking_error_nearest_mm'])}")
    typer.echo(f"true 3D error vs the twin's wire (mm): {json.dumps(pooled['true_error_3d_mm'])}")
    typer.echo(f"wall time {time.monotonic() - t0:.1f} s")
    if not res.outcome.success:
        raise typer.Exit(1)


def replay_cmd(
    recording: Path = typer.Argument(..., help="A recording directory."),
    realtime: bool = typer.Option(False, "--realtime", help="Pace frames at their recorded rate."),
    rrd: Optional[Path] = typer.Option(None, "--rrd", help="Write a rerun log of the replay."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Re-run perception, tracking and the loop's decisions on recorded frames (robot none)
    and report where the decisions differ from the recorded ones."""
    from navigator.replay import replay

    rep = replay(recording, realtime=realtime, rrd=rrd)
    if as_json:
        typer.echo(json.dumps(rep))
    else:
        typer.echo(f"{rep['decisions']} decisions replayed, {rep['agree']} agree, "
                   f"{len(rep['differences'])} differ")
        for d in rep["differences"]:
            typer.echo(f"  frame {d['frame_index']} step {d['step']}: recorded {d['recorded']} "
                       f"({d['recorded_reason']}) -> replayed {d['replayed']} ({d['replayed_reason']})")
        b = rep["second_plane"]
        if b["looks"]:
            typer.echo(f"second plane: {b['looks']} looks, {b['rederived']} re-derived from "
                       f"its recorded frames, {b['agree']} agree, {len(b['differences'])} differ")
        for d in b["differences"]:
            moved = "" if d["tip_moved_mm"] is None else f", tip moved {d['tip_moved_mm']:.2f} mm"
            typer.echo(f"  frame {d['frame_index']} ({d['why']}, plane B frame "
                       f"{d['plane_b_frame']}): recorded {d['recorded']} -> replayed "
                       f"{d['replayed']}{moved}")
        for msg in b["unread"]:
            typer.echo(f"  warning: {msg}")
    if rep["differences"] or rep["second_plane"]["differences"]:
        raise typer.Exit(1)


def bench_loop_cmd(
    seeds: int = typer.Option(2, "--seeds", help="Seeds per anatomy-target pair."),
    first_seed: int = typer.Option(0, "--first-seed", min=0,
                                   help="The first seed (0-5 tuned, 6-227 used; "
                                        "held out: 228 on)."),
    anatomies: str = typer.Option("classic,bovine,vertebral", "--anatomies",
                                  help="Comma-separated phantoms or mesh paths (a mesh "
                                       "takes MESH.mrk.json beside it)."),
    targets: str = typer.Option("lcca,rcca", "--targets"),
    jobs: int = typer.Option(2, "--jobs"),
    out: Optional[Path] = typer.Option(None, "--out", help="Keep the recordings here."),
    as_json: bool = typer.Option(False, "--json"),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", min=1,
                                            help="Stop each run after this many commands."),
    modes: str = typer.Option("closed,open-paper", "--modes",
                              help="Comma-separated: closed, closed-no-align (the closed "
                                   "loop without turning onto the planned wall), "
                                   "closed-wire-led (wire-led retries once a roll search "
                                   "is spent), closed-probe-early / closed-probe "
                                   "(ostium probes from the first retry / after a "
                                   "replan), closed-pull-back-only (a retry's "
                                   "pull-back never advances a tool), "
                                   "closed-park-slack (a parked wire pulled back out "
                                   "of its buckle at a further stall), "
                                   "closed-no-aim (no roll aimed with the second "
                                   "plane before a shared ostium), "
                                   "closed-no-ostium-probe (no ostium probes before "
                                   "a shared ostium), "
                                   "closed-one-plane (the twin without its "
                                   "biplane's second plane), closed-biplane (every tip "
                                   "triangulated from both planes), open-steered, "
                                   "open-paper."),
) -> None:
    """Closed loop vs open loop (the paper's way) on the digital twin with realistic losses
    and a 1-2 mm registration error: success, time, tracking error, corrections, latency."""
    from navigator.loop_bench import MODES, print_table, run_bench

    chosen = tuple(m for m in modes.split(",") if m)
    bad = [m for m in chosen if m not in MODES]
    if bad or not chosen:
        raise typer.BadParameter(f"unknown mode(s) {bad}; choose from {', '.join(MODES)}",
                                 param_hint="--modes")
    precompile(say=None if as_json else typer.echo)
    res = run_bench(seeds, [a for a in anatomies.split(",") if a],
                    [t for t in targets.split(",") if t], jobs, out, modes=chosen,
                    max_steps=max_steps, first_seed=first_seed)
    if as_json:
        typer.echo(json.dumps(res))
    else:
        print_table(res)


def _bench_rows(path: Path) -> list[dict]:
    """The runs of a `bench loop --json` result file."""
    try:
        rows = json.loads(path.read_text())["rows"]
        if not all({"anatomy", "target", "seed", "mode"} <= set(r) for r in rows):
            raise KeyError("a run without its anatomy, target, seed or mode")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file (write one with: navigator bench loop --json "
                         f"> {path.name})") from None
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(f"{path}: not a `navigator bench loop --json` result "
                         f"({type(e).__name__}: {e})") from None
    return rows


def bench_compare_cmd(
    before: Path = typer.Argument(..., help="`bench loop --json` output of the code before."),
    after: Path = typer.Argument(..., help="... and of the change, on the same seeds."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Two `bench loop` results run for run: runs gained and lost with McNemar's exact p,
    the paired change in the paper's tracking error (Wilcoxon p), commands."""
    from navigator.loop_bench import paired_comparison, print_comparison

    cmp = paired_comparison(_bench_rows(before), _bench_rows(after), by_mode=True)
    if as_json:
        typer.echo(json.dumps(cmp))
    else:
        print_comparison(cmp, before.name, after.name)


def bench_registration_cmd(
    seeds: int = typer.Option(20, "--seeds", min=1, help="Landmark picks per anatomy."),
    anatomies: str = typer.Option("classic,bovine,vertebral", "--anatomies",
                                  help="Phantoms or mesh paths with LCCA/RCCA landmarks."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """The registration's 3D error at the carotid goals, landmarks picked 1.5 mm off: one
    C-arm plane vs the twin's biplane (the second plane's triangulation rests on it)."""
    from navigator.loop_bench import registration_bench

    res = registration_bench([a for a in anatomies.split(",") if a], seeds)
    if as_json:
        typer.echo(json.dumps(res))
        return
    typer.echo(f"3D registration error at the LCCA and RCCA goals, mm ({seeds} picks each)")
    for name, r in res.items():
        typer.echo(f"  {name:12s} one plane: median {r['one_plane']['median']:5.2f}  p90 "
                   f"{r['one_plane']['p90']:5.2f}  max {r['one_plane']['max']:5.2f}   "
                   f"biplane: median {r['biplane']['median']:5.2f}  p90 "
                   f"{r['biplane']['p90']:5.2f}  max {r['biplane']['max']:5.2f}")


def bench_warmup_cmd(
    jobs: Optional[int] = typer.Option(None, "--jobs", min=1, help="Cores (default: all)."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """A new install's first-run compile on an empty numba cache: the kernels compiled one
    after another (a run without precompile) vs precompiled one group per core."""
    from navigator.warmup import bench_warmup

    r = bench_warmup(jobs=jobs)
    if as_json:
        typer.echo(json.dumps(r))
        return
    typer.echo(f"groups {', '.join(r['groups'])} on {r['jobs']} core(s), empty numba cache")
    typer.echo(f"  one after another (no precompile): {r['serial_cold_s']:6.1f} s")
    typer.echo(f"  precompile:                        {r['precompile_s']:6.1f} s")
    typer.echo(f"  then the same work from the cache: {r['run_after_precompile_s']:6.1f} s")
    typer.echo(f"  first run saved:                   {r['first_run_saved_s']:6.1f} s")


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add run, demo, replay, bench loop, bench compare, bench warmup and bench
    registration."""
    app.command("run")(run_cmd)
    app.command("demo")(demo_cmd)
    app.command("replay")(replay_cmd)
    bench.command("loop")(bench_loop_cmd)
    bench.command("compare")(bench_compare_cmd)
    bench.command("warmup")(bench_warmup_cmd)
    bench.command("registration")(bench_registration_cmd)
