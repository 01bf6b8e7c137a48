"""`navigator analyze RECORDING... [--out DIR] [--json]` and the Python entry `run_analysis`."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import typer


@dataclass
class AnalysisOutput:
    """What `run_analysis` wrote: the JSON summary and the figures."""

    summary: dict
    json_path: Path
    figure_path: Path
    overlay_paths: list[Path]


def run_analysis(recordings: list[str | Path], out: str | Path | None = None) -> AnalysisOutput:
    """Analyse recordings; write `analysis.json`, `tracking_error.png` and one
    `<name>_overlay.png` per recording into `out` (default: RECORDING/analysis for one
    recording, ./navigator-analysis for several)."""
    from navigator.analysis.plots import plot_overlay, plot_tracking_error
    from navigator.analysis.tracking_error import analyze_recording, pooled_summary
    from navigator.errors import InputError
    from navigator.recording import Recording, read_image, write_json_atomic

    if not recordings:
        raise InputError("give at least one recording directory")
    recs = [Recording.open(p) for p in recordings]
    if out is None:
        out = recs[0].dir / "analysis" if len(recs) == 1 else Path("navigator-analysis")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    analyses = [analyze_recording(r) for r in recs]
    summary = {"recordings": [a.to_dict() for a in analyses], "pooled": pooled_summary(analyses)}
    json_path = out / "analysis.json"
    write_json_atomic(json_path, summary)
    fig = plot_tracking_error(analyses, out / "tracking_error.png")
    overlays = []
    for r, a in zip(recs, analyses):
        frames = [n.frame for n in a.nodes if n.frame is not None]
        entry = {fe.index: fe for fe in r.frame_entries}
        img = None
        if frames and frames[-1] in entry:
            try:
                img = read_image(entry[frames[-1]].path)
            except InputError:
                img = None
        overlays.append(plot_overlay(a, img, a.wires, out / f"{a.name}_overlay.png"))
    return AnalysisOutput(summary, json_path, fig, overlays)


def _fmt(v: Optional[float]) -> str:
    return "-" if v is None else f"{v:.3f}"


def print_table(summary: dict) -> None:
    """A rich table: one row per recording and the pooled row (mm)."""
    from rich.console import Console
    from rich.table import Table

    t = Table(title="Tracking error (mm at isocentre; paper max 0.64 mm)")
    for col in ("recording", "anatomy", "target", "mode", "nodes", "median", "p95", "max",
                "mean", "nearest median", "nearest max", "true 3D max", "true 3D mean",
                "tip est. 3D mean"):
        t.add_column(col, justify="left" if col in ("recording", "anatomy", "target", "mode")
                     else "right")

    def row(name: str, anat: str, target: str, mode: str, s: dict) -> None:
        te, tr, es = s["tracking_error_mm"], s["true_error_3d_mm"], s["tip_estimate_3d_mm"]
        ne = s["tracking_error_nearest_mm"]
        t.add_row(name, anat, target, mode, str(te["n"]), _fmt(te["median"]), _fmt(te["p95"]),
                  _fmt(te["max"]), _fmt(te["mean"]), _fmt(ne["median"]), _fmt(ne["max"]),
                  _fmt(tr["max"]), _fmt(tr["mean"]), _fmt(es["mean"]))

    for r in summary["recordings"]:
        row(r["name"], r["anatomy"], r["target"], r["mode"], r)
    if len(summary["recordings"]) > 1:
        row("pooled", "", "", "", summary["pooled"])
    width = Console().width
    Console(width=max(width, 170)).print(t)  # never truncate the numbers


def analyze(
    recordings: list[Path] = typer.Argument(..., metavar="RECORDING...",
                                            help="Recording directories (from run, demo, "
                                            "or a folder of frames + session.json)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output directory (default: "
                                       "RECORDING/analysis, or ./navigator-analysis for several)."),
    as_json: bool = typer.Option(False, "--json", help="Print the JSON summary instead of a table."),
) -> None:
    """The paper's tracking error: planned contact nodes projected to the image vs the
    observed wire (mm at the isocentre), per recording and pooled, with a figure."""
    res = run_analysis(list(recordings), out)
    if as_json:
        typer.echo(json.dumps(res.summary, indent=1))
        return
    print_table(res.summary)
    typer.echo(f"figure: {res.figure_path}")
    typer.echo(f"json:   {res.json_path}")
    for p in res.overlay_paths:
        typer.echo(f"overlay: {p}")


def _bench_image(size: int, bits: int = 8) -> "np.ndarray":
    import numpy as np

    y, x = np.mgrid[0:size, 0:size]
    rng = np.random.default_rng(0)
    img = 140 + 50 * np.sin(x / (size / 20)) * np.cos(y / (size / 14)) + rng.normal(0, 6, (size, size))
    img[size // 2 - 2: size // 2 + 2, size // 4: 3 * size // 4] = 40  # a dark "wire"
    img = img.clip(0, 255)
    return (img * 257).astype(np.uint16) if bits == 16 else img.astype(np.uint8)


def bench_logging(
    frames: int = typer.Option(30, "--frames", help="Frames per configuration."),
    size: int = typer.Option(1024, "--size", help="Frame size (px, square)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
) -> None:
    """Per-call cost on the loop's thread of rerun frame logging (raw vs JPEG vs
    downscaled) and of recording a lossless frame (background thread vs in-line)."""
    import tempfile
    import time

    import numpy as np

    from navigator.recording import RecordingWriter, encode_png
    from navigator.viz import RunLogger

    img = _bench_image(size)
    det = {"found": True, "tip_px": [size * 0.75, size * 0.5],
           "centerline_px": np.c_[np.linspace(size / 4, size * 0.75, 200), np.full(200, size / 2)]}
    plan_px = np.c_[np.linspace(0, size, 20), np.linspace(0, size, 20)]
    rows = []
    with tempfile.TemporaryDirectory(prefix="navigator-bench-") as tmp:
        for name, kw in [("rerun raw full-size", dict(image_scale=1, jpeg_quality=None)),
                         ("rerun JPEG q80 full-size", dict(image_scale=1, jpeg_quality=80)),
                         ("rerun raw 1/2 size", dict(image_scale=2, jpeg_quality=None)),
                         ("rerun JPEG q80 1/2 size (default)", dict(image_scale=2, jpeg_quality=80)),
                         ("rerun JPEG q80 1/2, every 3rd", dict(image_scale=2, jpeg_quality=80,
                                                               image_every=3))]:
            path = f"{tmp}/{len(rows)}.rrd"
            lg = RunLogger(path, **kw)
            for k in range(frames):
                lg.log_frame(0.05 * k, img, detection=det, plan_px=plan_px, frame=k)
            lg.close()
            st = lg.stats()["log_frame"]
            size_mb = Path(path).stat().st_size / 1e6
            rows.append({"what": name, "mean_ms": st["mean_ms"], "max_ms": st["max_ms"],
                         "file_MB_per_frame": size_mb / frames})
        for name, bg in [("record PNG frame, background thread (default)", True),
                         ("record PNG frame, in-line", False)]:
            w = RecordingWriter(f"{tmp}/rec{int(bg)}", {}, background=bg)
            costs = []
            for k in range(frames):
                t0 = time.perf_counter()
                w.write_frame(k, 0.05 * k, img)
                w.append_event({"kind": "frame", "index": k, "detection": det})
                costs.append((time.perf_counter() - t0) * 1e3)
                time.sleep(0.06 if bg else 0.0)  # a loop at ~15 fps leaves the thread time
            w.close()
            mb = sum(p.stat().st_size for p in Path(f"{tmp}/rec{int(bg)}/frames").iterdir()) / 1e6
            rows.append({"what": name, "mean_ms": float(np.mean(costs)),
                         "max_ms": float(np.max(costs)), "file_MB_per_frame": mb / frames})
        t0 = time.perf_counter()
        for _ in range(5):
            png = encode_png(img)
        rows.append({"what": "PNG encode alone (zlib 1, RLE)", "mean_ms": (time.perf_counter() - t0) * 200,
                     "max_ms": float("nan"), "file_MB_per_frame": len(png) / 1e6})
    if as_json:
        typer.echo(json.dumps({"frames": frames, "size": size, "rows": rows}, indent=1))
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"Logging cost per frame on the loop's thread ({size}x{size} uint8, "
                    f"{frames} frames; loop budget 50 ms)")
    for c in ("what", "mean ms", "max ms", "MB/frame"):
        t.add_column(c, justify="left" if c == "what" else "right")
    for r in rows:
        t.add_row(r["what"], f"{r['mean_ms']:.2f}", f"{r['max_ms']:.2f}", f"{r['file_MB_per_frame']:.3f}")
    Console(width=max(Console().width, 110)).print(t)


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add `navigator analyze` and `navigator bench logging`."""
    app.command("analyze")(analyze)
    bench.command("logging")(bench_logging)
