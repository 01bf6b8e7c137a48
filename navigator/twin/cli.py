"""`navigator bench twin`: time per update of the twin's wire mechanics."""

from __future__ import annotations

import json

import typer

from navigator.errors import InputError

ANATOMIES = ("classic", "bovine", "vertebral", "tube", "bend")


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add this stage's commands to the root app and the bench group."""
    bench.command("twin")(bench_twin_cmd)


def bench_twin_cmd(
    anatomy: str = typer.Option("classic", "--anatomy",
                                help="classic | bovine | vertebral | tube | bend"),
    steps: int = typer.Option(60, "--steps", help="number of updates"),
    step_mm: float = typer.Option(5.0, "--step-mm", help="guidewire insertion per update"),
    faces: int = typer.Option(1000, "--faces", help="mesh resolution"),
    as_json: bool = typer.Option(False, "--json", help="machine-readable output"),
) -> None:
    """Push the tools through an anatomy with both parameter sets; print ms per update."""
    from navigator.twin.bench import format_table, run_bench

    if anatomy not in ANATOMIES:
        raise InputError(f"--anatomy {anatomy!r}: choose one of {', '.join(ANATOMIES)}")
    if steps < 1 or not (0.0 < step_mm <= 50.0) or faces < 100:
        raise InputError("need --steps >= 1, 0 < --step-mm <= 50 and --faces >= 100, "
                         f"got {steps}, {step_mm}, {faces}")
    res = run_bench(anatomy, steps, step_mm, faces)
    typer.echo(json.dumps(res, indent=2) if as_json else format_table(res))
