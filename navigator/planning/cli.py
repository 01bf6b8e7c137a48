"""Commands of the planning stage: `navigator plan`, `navigator tools check`,
`navigator bench planner`."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

from navigator.errors import InputError


def _load(spec: str, faces: Optional[int], annotations: Optional[Path] = None):
    from navigator.anatomy import load

    return load(spec, annotations=None if annotations is None else str(annotations),
                faces=faces)


def _pick_catheter(anatomy, target: str, name: Optional[str], inventory: Optional[Path]):
    from navigator.planning.inventory import choose_catheter, load_inventory, route_takeoffs

    inv = load_inventory(inventory)
    if name:
        return inv.catheter(name), None
    cat, checks = choose_catheter(inv, route_takeoffs(anatomy, target))
    return cat, checks


def plan_cmd(
    anatomy: str = typer.Argument(..., help="built-in phantom (classic, bovine, vertebral) or mesh path"),
    target: str = typer.Option(..., "--target", "-t", help="lcca or rcca"),
    seed: int = typer.Option(0, "--seed", help="random seed (deterministic per seed)"),
    max_iterations: int = typer.Option(60_000, "--max-iterations", help="iteration budget"),
    catheter: Optional[str] = typer.Option(None, "--catheter",
                                           help="catheter name from the inventory (default: the "
                                                "one the failure bound picks)"),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="write the plan JSON here"),
    rrd: Optional[Path] = typer.Option(None, "--rrd", help="write a rerun recording here"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
    faces: Optional[int] = typer.Option(None, "--faces", help="phantom resolution (faces)"),
    annotations: Optional[Path] = typer.Option(None, "--annotations",
                                               help="landmarks .mrk.json for a mesh path"),
    inventory: Optional[Path] = typer.Option(None, "--inventory", help="tool inventory TOML"),
    delta_mm: float = typer.Option(3.0, "--delta", help="glide step, mm"),
    tau_bend_deg: float = typer.Option(60.0, "--tau-bend", help="largest turn per step, deg"),
    kappa: str = typer.Option("fold", "--kappa", help="concavity test: fold or printed"),
    backend: str = typer.Option("fast", "--backend", help="fast or reference"),
) -> None:
    """Plan a contact-aware path from the descending aorta to a carotid target."""
    from navigator.planning.planner import PlannerParams, context, plan

    an = _load(anatomy, faces, annotations)
    cat, _checks = _pick_catheter(an, target, catheter, inventory)
    params = PlannerParams(delta_mm=delta_mm, tau_bend_deg=tau_bend_deg, theta_deg=cat.theta_deg,
                           max_iterations=max_iterations, seed=seed, kappa=kappa).validate()
    p = plan(an, target, params=params, backend=backend, catheter=cat.name)
    if output is not None:
        p.to_json(output)
    if rrd is not None:
        from navigator.planning.record import write_rrd

        goal, avoid = context(an).masks_for(an, p.target, params.goal_radius_mm)
        write_rrd(rrd, an, p, goal.nonzero()[0], avoid.nonzero()[0])
    s = p.summary()
    if as_json:
        typer.echo(json.dumps(s))
    else:
        typer.echo(f"{'success' if p.success else 'FAILED'}: {s['anatomy']} -> {s['target']}  "
                   f"catheter {cat.name} (theta {cat.theta_deg:g} deg)")
        typer.echo(f"  iterations {s['iterations']}, time {1e3 * p.time_s:.2f} ms "
                   f"({p.stats['us_per_iteration']:.2f} us/iteration), tree {s['tree_size']} nodes")
        if p.success:
            pr = s["primitives"]
            typer.echo(f"  path {s['path_nodes']} nodes, {s['path_length_mm']:.1f} mm; glide "
                       f"{pr['glide']}, rebound {pr['rebound']}, launch {pr['launch']}; "
                       f"{len(p.steps)} robot steps")
        for f, what in ((output, "plan"), (rrd, "recording")):
            if f is not None:
                typer.echo(f"  {what}: {f}")
    if not p.success:
        typer.secho(f"no path: {p.reason}", err=True, fg=typer.colors.RED)
        sys.exit(1)  # (typer.Exit's code is dropped by the root app's standalone_mode=False)


def tools_check_cmd(
    anatomy: str = typer.Argument(..., help="built-in phantom or mesh path"),
    target: str = typer.Option(..., "--target", "-t", help="lcca or rcca"),
    inventory: Optional[Path] = typer.Option(None, "--inventory", help="tool inventory TOML"),
    faces: Optional[int] = typer.Option(None, "--faces", help="phantom resolution (faces)"),
    annotations: Optional[Path] = typer.Option(None, "--annotations",
                                               help="landmarks .mrk.json for a mesh path"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
) -> None:
    """Predict catheter launch failures R < L sin|alpha - theta| on the route to a target."""
    from navigator.anatomy.model import TARGETS, canonical_label
    from navigator.planning.inventory import choose_catheter, load_inventory, route_takeoffs

    tgt = canonical_label(target)
    if tgt not in TARGETS:
        raise InputError(f"--target {target!r}: use lcca or rcca")
    an = _load(anatomy, faces, annotations)
    inv = load_inventory(inventory)
    takeoffs = route_takeoffs(an, tgt)
    if not takeoffs:
        raise InputError(f"{anatomy}: no landmark of the branches on the way to {tgt}")
    best, checks = choose_catheter(inv, takeoffs)
    result = {"anatomy": an.name or anatomy, "target": tgt,
              "branches": [t.__dict__ for t in takeoffs], "chosen": best.name,
              "chosen_theta_deg": best.theta_deg,
              "chosen_predicted_failures": [c.branch for c in checks
                                            if c.catheter == best.name and c.fails],
              "checks": [c.to_dict() for c in checks]}
    if as_json:
        typer.echo(json.dumps(result))
        return
    from rich.console import Console
    from rich.table import Table

    con = Console()
    for t in takeoffs:
        con.print(f"{t.branch}: takeoff alpha {t.alpha_deg:.1f} deg, radius R {t.radius_mm:.2f} mm "
                  f"({t.source})")
    tab = Table(title=f"failure bound R < L sin|alpha - theta| on the way to {tgt}")
    for col in ("catheter", "theta", "L mm", "branch", "|a-t| deg", "L sin mm", "R mm", "predicted"):
        tab.add_column(col)
    for c in checks:
        tab.add_row(c.catheter + (" *" if c.catheter == best.name else ""), f"{c.theta_deg:g}",
                    f"{c.tip_length_mm:g}", c.branch, f"{c.misalignment_deg:.1f}",
                    f"{c.deviation_mm:.2f}", f"{c.radius_mm:.2f}",
                    "[red]fails[/red]" if c.fails else "[green]ok[/green]")
    con.print(tab)
    fails = result["chosen_predicted_failures"]
    con.print(f"chosen: {best.name} (theta {best.theta_deg:g} deg) -> "
              + ("predicted to enter every branch" if not fails
                 else f"[red]predicted to fail at {', '.join(fails)}[/red]"))


def bench_planner_cmd(
    trials: int = typer.Option(100, "--trials", help="random start points per anatomy"),
    iterations: int = typer.Option(60_000, "--iterations", help="iteration budget per run"),
    anatomies: str = typer.Option("classic,bovine,vertebral", "--anatomies"),
    targets: str = typer.Option("lcca,rcca", "--targets"),
    jobs: Optional[int] = typer.Option(None, "--jobs", help="parallel processes (default: cores)"),
    faces: Optional[int] = typer.Option(None, "--faces", help="phantom resolution (faces)"),
    out: Path = typer.Option(Path("/tmp/navigator_bench_planner"), "--out", help="output folder"),
    reference_trials: Optional[int] = typer.Option(None, "--reference-trials",
                                                   help="trials also run on the reference backend"),
    catheter: str = typer.Option("paper", "--catheter",
                                 help="paper (30 deg), auto (failure-bound choice) or a name"),
    fixed_iterations: int = typer.Option(10_000, "--fixed-iterations",
                                         help="goal-less run per anatomy on both backends"),
    as_json: bool = typer.Option(False, "--json", help="print the JSON summary"),
) -> None:
    """Success rate vs iterations over random starts (paper, section V-A), fast vs reference."""
    from navigator.planning.bench import PAPER, run_bench

    an = tuple(a.strip() for a in anatomies.split(",") if a.strip())
    tg = tuple(t.strip().lower() for t in targets.split(",") if t.strip())
    bad = [t for t in tg if t not in ("lcca", "rcca")]
    if bad or not tg:
        raise InputError(f"--targets {targets!r}: use lcca, rcca or both (comma separated)")
    if trials < 1 or iterations < 1:
        raise InputError("--trials and --iterations must be >= 1")
    s = run_bench(trials, iterations, an, tg, jobs, faces, out, reference_trials,
                  progress=sys.stderr.isatty() and not as_json,
                  fixed_iterations=fixed_iterations, catheter=catheter)
    if as_json:
        typer.echo(json.dumps(s, default=float))
        return
    from rich.console import Console
    from rich.table import Table

    con = Console(width=max(Console().width, 120))
    tab = Table(title=f"planner: {trials} trials x {iterations} iterations "
                      f"(paper: {PAPER['ms_per_iteration']} ms/iteration, 100% within "
                      f"{PAPER['iterations_to_100pct_worst']} it / {PAPER['seconds_to_100pct_worst']} s)")
    for col in ("anatomy/target", "catheter", "success", "it to 100%", "s to 100%", "median it",
                "us/it fast", "cpu us/it fast", "us/it ref", "ref/fast"):
        tab.add_column(col)

    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    for k, p in s["pairs"].items():
        tool = s["tools"].get(k, {})
        tab.add_row(k, f"{tool.get('catheter')} ({tool.get('theta_deg', 0):g})",
                    f"{100 * p['success_rate']:.0f}%", f(p["iterations_to_100pct"], "d"),
                    f(p["seconds_to_100pct"], ".3f"), f(p["median_iterations"], ".0f"),
                    f(p["mean_us_per_iteration_fast"], ".2f"),
                    f(p["mean_cpu_us_per_iteration_fast"], ".2f"),
                    f(p.get("mean_us_per_iteration_reference"), ".1f"),
                    f(p.get("speedup_reference_over_fast"), ".1f"))
    con.print(tab)
    if s["fixed_budget"]:
        fb = Table(title="fixed budget, no goal: per-iteration time, same tree on both backends")
        for col in ("anatomy", "iterations", "tree", "us/it fast", "us/it ref", "ref/fast",
                    "cpu us/it fast", "cpu us/it ref"):
            fb.add_column(col)
        for a, v in s["fixed_budget"].items():
            fb.add_row(a, str(v["iterations"]), str(v["tree_size"]),
                       f"{v['us_per_iteration_fast']:.2f}", f"{v['us_per_iteration_reference']:.1f}",
                       f"{v['speedup_reference_over_fast']:.1f}",
                       f"{v['cpu_us_per_iteration_fast']:.2f}",
                       f"{v['cpu_us_per_iteration_reference']:.1f}")
        con.print(fb)
    o = s["overall"]
    con.print(f"all pairs at 100%: {o['all_pairs_100pct']}; worst time to 100%: "
              f"{f(o['worst_seconds_to_100pct'], '.3f')} s (paper {PAPER['seconds_to_100pct_worst']} s); "
              f"fast {f(o['mean_us_per_iteration_fast'], '.2f')} us/it vs paper "
              f"{1e3 * PAPER['ms_per_iteration']:.0f} us/it "
              f"({f(o['speedup_over_paper_ms'], '.0f')}x); reference/fast "
              f"{f(o['speedup_reference_over_fast'], '.1f')}x")
    for k, v in s["files"].items():
        con.print(f"{k}: {v}")


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add `plan`, the `tools` group and `bench planner`."""
    app.command("plan")(plan_cmd)
    tools = typer.Typer(help="Tool inventory and catheter failure bound.", no_args_is_help=True)
    tools.command("check")(tools_check_cmd)
    app.add_typer(tools, name="tools")
    bench.command("planner")(bench_planner_cmd)
