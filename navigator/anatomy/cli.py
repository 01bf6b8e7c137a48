"""`navigator anatomy build|check|centerlines|orient`: write phantoms, diagnose and repair
vessel meshes, derive landmarks, put a mesh in LPS.

Exit codes of `check`: 0 usable by the planner, 1 diagnosed unusable (every problem
listed), 2 the input could not be read at all (one red line).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from navigator.errors import NavigatorError

anatomy_app = typer.Typer(help="Vessel anatomies: build phantoms, check and repair meshes.",
                          no_args_is_help=True)


def _fail(err: NavigatorError) -> None:
    typer.secho(f"error: {err}", err=True, fg=typer.colors.RED)
    sys.exit(2)  # SystemExit, not typer.Exit: the root app runs with standalone_mode=False


@anatomy_app.command("build")
def build(kind: str = typer.Argument(..., help="classic, bovine or vertebral"),
          faces: int = typer.Option(1000, "--faces", help="target number of faces"),
          output: Path = typer.Option(..., "-o", "--output",
                                      help="mesh path (.stl/.obj/.ply); <stem>.mrk.json is written beside it")):
    """Write a built-in phantom mesh and its Slicer annotations."""
    from navigator.anatomy.io import PHANTOMS, save

    try:
        if kind.lower() not in PHANTOMS:
            raise NavigatorError(f"unknown phantom {kind!r}; use one of {', '.join(PHANTOMS)}")
        if faces < 100:
            raise NavigatorError(f"--faces {faces} is too small; use at least 100")
        from navigator.anatomy.phantoms import build_phantom

        anatomy = build_phantom(kind.lower(), faces)
        paths = save(anatomy, output)
    except NavigatorError as err:
        _fail(err)
    typer.echo(f"{kind.lower()}: {anatomy.n_faces} faces, {int(anatomy.cap_faces.sum())} cap faces, "
               f"landmarks {', '.join(sorted(anatomy.landmarks))}")
    for p in paths:
        typer.echo(f"wrote {p}")


def _print_human(res) -> None:
    m = res.mesh
    ext = " x ".join(f"{x:.1f}" for x in m.extents)
    typer.echo(f"mesh        {m.source}")
    typer.echo(f"faces       {m.n_faces} ({m.n_vertices} vertices), extents {ext} mm")
    typer.echo(f"watertight  {'yes' if m.watertight else 'no'}; non-manifold edges "
               f"{m.non_manifold_edges}; degenerate faces {m.degenerate_faces}")
    typer.echo(f"components  {len(m.components)} (faces: {', '.join(map(str, m.components[:8]))})")
    typer.echo(f"open ends   {len(m.open_ends)}" + "".join(
        f"\n  {e['edges']} edges, perimeter {e['perimeter_mm']:.1f} mm, at {e['centre']}"
        for e in m.open_ends[:10]))
    typer.echo(f"cap faces   {m.cap_faces}")
    if res.anatomy is not None:
        typer.echo(f"normals     out of the lumen (signed volume {res.anatomy.signed_volume:.0f} mm^3)")
    typer.echo(f"annotations {res.annotations or 'none'}")
    for lab in res.labels:
        d = lab["distance_to_wall_mm"]
        extra = "".join(f", {k.replace('_', ' ')} {lab[k]}" for k in ("radius_mm", "goal_faces",
                                                                      "region_faces") if k in lab)
        pts = lab["points"]
        fmt = lambda p: "(" + ", ".join(f"{x:.1f}" for x in p) + ")"  # noqa: E731
        where = " ".join(map(fmt, pts)) if len(pts) <= 2 else f"{fmt(pts[0])} .. {fmt(pts[-1])}"
        typer.echo(f"  {lab['label']:<17} {len(pts)} points {where}, distance to wall "
                   f"{min(d):.1f}-{max(d):.1f} mm, inside {sum(lab['inside'])}/{len(d)}{extra}")
    for f in res.findings:
        color = {"error": typer.colors.RED, "warning": typer.colors.YELLOW}.get(f.severity)
        typer.secho(f"{f.severity:<8}{f.code}: {f.message}", fg=color)


@anatomy_app.command("check")
def check(mesh: str = typer.Argument(..., help="mesh path (.stl/.obj/.ply) or phantom name"),
          annotations: Path = typer.Option(None, "--annotations", help=".mrk.json (default: <stem>.mrk.json beside the mesh)"),
          units: str = typer.Option("mm", "--units", help="units of the file: mm or m"),
          as_json: bool = typer.Option(False, "--json", help="print the diagnosis as JSON"),
          keep_largest: bool = typer.Option(False, "--keep-largest", help="keep only the largest component"),
          cap: bool = typer.Option(False, "--cap", help="close open ends with marked cap faces"),
          faces: int = typer.Option(None, "--faces", help="phantom resolution"),
          output: Path = typer.Option(None, "-o", "--output", help="write the repaired mesh (+ .mrk.json) here")):
    """Diagnose a mesh and its annotations; exit 1 when the planner cannot use it."""
    from navigator.anatomy.io import inspect, save

    try:
        res = inspect(mesh, str(annotations) if annotations else None, units, faces,
                      keep_largest=keep_largest, cap=cap, require_annotations=True,
                      with_regions=True)
        written = save(res.anatomy, output) if (output and res.anatomy is not None) else []
    except NavigatorError as err:
        _fail(err)
    if as_json:
        d = res.to_dict()
        d["written"] = [str(p) for p in written]
        typer.echo(json.dumps(d, indent=2))
    else:
        _print_human(res)
        for p in written:
            typer.echo(f"wrote {p}")
    if res.errors:
        if not as_json:
            typer.secho(f"{mesh}: not usable by the planner ({len(res.errors)} problems above)",
                        err=True, fg=typer.colors.RED)
        sys.exit(1)


@anatomy_app.command("centerlines")
def centerlines(directory: Path = typer.Argument(..., help="folder of Slicer centerline curves (*.mrk.json)"),
                output: Path = typer.Option(..., "-o", "--output", help="annotation file to write (.mrk.json)")):
    """Derive landmarks from the stEVE DualDeviceNav centerline curves and write them."""
    from navigator.anatomy.slicer import landmarks_from_centerlines, write_markups

    try:
        marks = landmarks_from_centerlines(directory)
        write_markups(marks, output, name="stEVE landmarks")
    except NavigatorError as err:
        _fail(err)
    for k, v in marks.items():
        typer.echo(f"{k:<17} {len(v)} points, last at ({', '.join(f'{x:.1f}' for x in v[-1])})")
    typer.echo(f"wrote {output}")


@anatomy_app.command("orient")
def orient(mesh: str = typer.Argument(..., help="mesh path (.stl/.obj/.ply)"),
           output: Path = typer.Option(..., "-o", "--output",
                                       help="mesh to write (its .mrk.json goes beside it)"),
           annotations: Path = typer.Option(None, "--annotations",
                                            help=".mrk.json (default: <stem>.mrk.json beside the mesh)")):
    """Write the mesh and its landmarks in LPS, the axes relabelled by the landmarks."""
    from navigator.anatomy import load, save
    from navigator.anatomy.orient import describe, in_lps, lps_rotation, oriented

    try:
        anatomy = load(mesh, str(annotations) if annotations else None)
        r = lps_rotation(anatomy)
        written = save(oriented(anatomy, r), output)
    except NavigatorError as err:
        _fail(err)
    typer.echo(f"{mesh}: {'already in LPS' if in_lps(r) else describe(r)}")
    for p in written:
        typer.echo(f"wrote {p}")


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add `navigator anatomy ...` to the root app."""
    app.add_typer(anatomy_app, name="anatomy")
