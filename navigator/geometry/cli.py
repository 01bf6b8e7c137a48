"""Commands of the geometry stage: `navigator bench geometry`."""

from __future__ import annotations

import typer

from navigator.errors import InputError


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add this stage's commands to the root app and the bench group."""
    bench.command("geometry")(bench_geometry_cmd)


def _parse_faces(text: str) -> list[int]:
    try:
        faces = [int(part) for part in text.replace(" ", "").split(",") if part]
    except ValueError:
        raise InputError(f"--faces {text!r}: expected comma-separated integers, "
                         "e.g. --faces 1000,100000") from None
    if not faces or min(faces) < 20:
        raise InputError(f"--faces {text!r}: give one or more face counts >= 20, "
                         "e.g. --faces 1000,100000")
    return faces


def bench_geometry_cmd(
    faces: str = typer.Option("1000,100000", "--faces",
                              help="Comma-separated mesh sizes (faces) to benchmark."),
    queries: int = typer.Option(20000, "--queries", min=10,
                                help="Calls per query kind for the fast backend (the "
                                     "reference backend uses fewer on large meshes)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random queries."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """Per-query latency (us) of the BVH kernels vs the paper-style linear scans."""
    import json

    from navigator.geometry.bench import bench_geometry

    result = bench_geometry(_parse_faces(faces), queries=queries, seed=seed)
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    _print_table(result)


def _print_table(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    for m in result["meshes"]:
        table = Table(title=(f"{m['mesh']}: {m['faces']} faces ({m['wall_faces']} wall), "
                             f"BVH {m['bvh_nodes']} nodes built in {m['build_s'] * 1e3:.1f} ms"),
                      caption="us per single call from a compiled loop (median over chunks "
                              "of distinct queries); fast = BVH, ref = linear scan over all "
                              "faces (the paper's way); aim for the fast backend")
        table.add_column("query", no_wrap=True)
        table.add_column("fast us", justify="right")
        table.add_column("ref us", justify="right")
        table.add_column("ref/fast", justify="right")
        table.add_column(f"< {m['aim_us']:g} us", justify="center")
        table.add_column("calls fast/ref", justify="right")
        for r in m["rows"]:
            table.add_row(r["query"], f"{r['fast_us']:.3f}", f"{r['reference_us']:.2f}",
                          f"{r['ratio']:.1f}x", "yes" if r["fast_meets_aim"] else "NO",
                          f"{r['fast_queries']} / {r['reference_queries']}")
        console.print(table)
        console.print(f"one fast.closest_point call from Python (boxing the Surface): "
                      f"{m['python_call_overhead_us']:.2f} us")
