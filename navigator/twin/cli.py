"""`navigator bench twin`: time per update of the twin's wire mechanics."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from navigator.errors import InputError

ANATOMIES = ("classic", "bovine", "vertebral", "tube", "bend")


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add this stage's commands to the root app and the bench group."""
    bench.command("twin")(bench_twin_cmd)
    app.command("whatif")(whatif_cmd)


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


def _numbers(text: str, what: str) -> list[float]:
    """"20,25" or "0:330:30" (start:stop:step, stop included) -> floats."""
    try:
        if ":" in text:
            a, b, c = (float(x) for x in text.split(":"))
            if c <= 0 or b < a:
                raise ValueError
            return [a + i * c for i in range(int((b - a) // c) + 1)]
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise InputError(f"{what} {text!r}: give numbers like 20,25 or start:stop:step "
                         "like 0:330:30") from None


def whatif_cmd(
    recording: Path = typer.Argument(..., help="A recording of a twin run (run/demo/bench --out)."),
    at: str = typer.Option(..., "--at", help="The move_id (or its start) of the command to branch off before, e.g. plan0-retry1-back."),
    back: str = typer.Option("20,25", "--back", help="Pull-backs of both tools, mm."),
    rolls: str = typer.Option("0:330:30", "--rolls", help="Turns of both tools, deg (from their rolls then)."),
    advance: float = typer.Option(50.0, "--advance", help="Then the wire advanced this far, mm."),
    with_catheter: bool = typer.Option(False, "--with-catheter", help="Advance the catheter with the wire (default: parked)."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """What a retry would do: from a recorded state of the twin, each pull-back x turn,
    then the wire advanced; prints where the true tip ends (vessel and mm into it, * in the
    goal ball)."""
    from navigator.twin.whatif import retry_grid

    res = retry_grid(recording, at, _numbers(back, "--back"), _numbers(rolls, "--rolls"),
                     advance_mm=advance, catheter_follows=with_catheter)
    if as_json:
        typer.echo(json.dumps(res))
        return
    a = res["at"]
    typer.echo(f"{res['recording']}: before {res['at_move']}: wire tip in {a['vessel']}, "
               f"catheter tip in {a['catheter_vessel']}; then the wire "
               f"{'and the catheter ' if with_catheter else ''}advanced {advance:g} mm")
    table: dict[float, dict[float, str]] = {}
    for r in res["rows"]:
        cell = r["vessel"] + ("" if r["depth_mm"] is None else f" {r['depth_mm']:.0f}")
        table.setdefault(r["back_mm"], {})[r["roll_deg"]] = cell + ("*" if r["in_goal"] else "")
    cols = sorted({r["roll_deg"] for r in res["rows"]})
    typer.echo("back mm \\ roll deg " + "".join(f"{c:>10g}" for c in cols))
    for b, row in table.items():
        typer.echo(f"{b:>18g} " + "".join(f"{row[c]:>10}" for c in cols))
