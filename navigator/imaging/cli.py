"""Commands of the imaging stage: `navigator segment`, `navigator calibrate intrinsics`,
`navigator register`, `navigator bench perception`."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from navigator.errors import InputError


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add this stage's commands to the root app and the bench group."""
    app.command("segment")(segment_cmd)
    app.command("register")(register_cmd)
    calib = typer.Typer(help="Calibrate the C-arm.", no_args_is_help=True)
    calib.command("intrinsics")(calibrate_intrinsics_cmd)
    app.add_typer(calib, name="calibrate")
    bench.command("perception")(bench_perception_cmd)


IMAGE_EXTS = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm")


def _iter_inputs(inputs: list[str], max_frames: int | None):
    """Yield (name, image | None, meta, note) for image files and source specs."""
    import cv2

    from navigator.imaging.sources import Frame, open_source

    for spec in inputs:
        p = Path(spec)
        if p.suffix.lower() in IMAGE_EXTS and ":" not in spec.split("/")[0]:
            if not p.is_file():
                raise InputError(f"{spec}: image file not found")
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if img is None:
                yield spec, None, {}, "not a readable image"
                continue
            yield spec, img, {}, ""
            continue
        with open_source(spec) as src:
            n = 0
            for _ in range(100000):
                item = src.read(timeout_s=2.0)
                if isinstance(item, Frame):
                    yield f"{spec}#{item.meta.get('index', n)}", item.image, item.meta, ""
                    n += 1
                    if max_frames is not None and n >= max_frames:
                        break
                elif item.kind == "end":
                    break
                else:
                    yield f"{spec}@{item.timestamp:.3f}s", None, {}, f"{item.kind}: {item.message}"
                    if item.kind in ("lost", "timeout") and not spec.startswith(("camera", "rtsp", "http")):
                        break


def segment_cmd(
    inputs: list[str] = typer.Argument(..., help="Image files (PNG/TIFF/JPEG, 8/16 bit, grey or colour) "
                                                 "or frame sources (video:PATH, images:DIR, dicom:PATH, sim:classic)."),
    mm_per_px: float = typer.Option(None, "--mm-per-px", help="Pixel size at the anatomy (mm); default: the "
                                                              "source's (DICOM) or the default rig's, scaled "
                                                              "to the width."),
    as_json: bool = typer.Option(False, "--json", help="One JSON object per image or frame."),
    overlay: Path = typer.Option(None, "--overlay", help="Write each frame with the result drawn into this "
                                                         "folder."),
    max_frames: int = typer.Option(None, "--max-frames", min=1, help="Stop each source after this many frames."),
) -> None:
    """Find the guidewire: per image or frame, found or not, the tip pixel and the centerline."""
    import cv2

    from navigator.imaging.segment import default_mm_per_px, segment_wire

    if overlay is not None:
        overlay.mkdir(parents=True, exist_ok=True)
    n = 0
    for name, img, meta, note in _iter_inputs(inputs, max_frames):
        if img is None:
            if as_json:
                typer.echo(json.dumps({"input": name, "found": False, "event": note}))
            else:
                typer.echo(f"{name}: {note}")
            continue
        scale = mm_per_px or meta.get("mm_per_px") or _dicom_mmpp(meta) or default_mm_per_px(img.shape[1])
        det = segment_wire(img, scale)
        if as_json:
            typer.echo(json.dumps({"input": name, "mm_per_px": round(float(scale), 5), **det.to_dict(scale)}))
        elif det.found:
            pts = " ".join(f"{x:.1f},{y:.1f}" for x, y in det.centerline_px[:: max(1, len(det.centerline_px) // 12)])
            typer.echo(f"{name}: found tip ({det.tip_px[0]:.2f}, {det.tip_px[1]:.2f}) px, "
                       f"{len(det.centerline_px)} centerline points: {pts}")
        else:
            typer.echo(f"{name}: not found ({det.reason})")
        if overlay is not None:
            vis = _draw(img, det)
            stem = "".join(c if c.isalnum() or c in "-_." else "_" for c in Path(name).name)
            cv2.imwrite(str(overlay / f"{n:05d}_{stem}.png"), vis)
        n += 1


def _dicom_mmpp(meta: dict) -> float | None:
    sp = meta.get("pixel_spacing_mm")
    if not sp:
        return None
    if meta.get("sid_mm") and meta.get("sod_mm"):
        return float(sp[0]) * meta["sod_mm"] / meta["sid_mm"]
    return float(sp[0])


def _draw(img, det):
    import cv2
    import numpy as np

    g = img
    if g.ndim == 3:
        g = cv2.cvtColor(g, cv2.COLOR_BGR2GRAY)
    if g.dtype != np.uint8:
        g = cv2.normalize(g.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    vis = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
    if len(det.tool_px) >= 2:
        cv2.polylines(vis, [np.round(det.tool_px * 4).astype(np.int32)], False, (255, 128, 0), 1, cv2.LINE_AA, 2)
    if det.found:
        cv2.polylines(vis, [np.round(det.centerline_px * 4).astype(np.int32)], False, (0, 200, 255), 1,
                      cv2.LINE_AA, 2)
        c = tuple(int(v) for v in np.round(det.tip_px * 4))
        cv2.circle(vis, c, 8 * 4, (0, 0, 255), 1, cv2.LINE_AA, 2)
    cv2.putText(vis, "wire found" if det.found else f"not found: {det.reason}", (8, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 0) if det.found else (0, 0, 255), 1, cv2.LINE_AA)
    return vis


def _parse_pattern(text: str) -> tuple[int, int]:
    try:
        c, r = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--pattern {text!r}: expected COLSxROWS of inner corners / circles, e.g. 9x6") from None
    if c < 2 or r < 2:
        raise InputError(f"--pattern {text!r}: need at least 2x2")
    return c, r


def calibrate_intrinsics_cmd(
    images: list[Path] = typer.Argument(..., help="Images of the planar target at several tilts."),
    pattern: str = typer.Option("9x6", "--pattern", help="Inner corners (checkerboard) or circles, COLSxROWS."),
    spacing_mm: float = typer.Option(10.0, "--spacing-mm", help="Square size or circle spacing (mm)."),
    circles: bool = typer.Option(False, "--circles", help="A symmetric circle grid instead of a checkerboard."),
    carm_path: Path = typer.Option(None, "--carm", help="Base rig TOML (default calibration/carm.toml)."),
    out: Path = typer.Option(Path("carm_calibrated.toml"), "--out", help="Calibration file to write."),
    no_mirror: bool = typer.Option(False, "--no-mirror", help="Images are not in the mirrored display convention."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Estimate the C-arm intrinsics (focal length -> SID, principal point, distortion)."""
    import cv2

    from navigator.imaging.calibrate import calibrate_intrinsics, calibrated_carm, write_calibration
    from navigator.imaging.carm import load_carm, load_render_params

    base = load_carm(carm_path)
    imgs, names = [], []
    for p in images:
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"{p}: not a readable image")
        imgs.append(img)
        names.append(str(p))
    res = calibrate_intrinsics(imgs, _parse_pattern(pattern), spacing_mm, base, circles, not no_mirror, names)
    try:
        render = load_render_params(carm_path)
    except InputError:
        render = None
    path = write_calibration(out, calibrated_carm(base, res), res, render)
    if as_json:
        typer.echo(json.dumps({**res, "written": str(path)}, indent=2))
        return
    typer.echo(f"target found in {len(res['images_used'])}/{len(images)} images; reprojection RMS "
               f"{res['rms_px']:.3f} px")
    typer.echo(f"fx {res['fx_px']:.1f} px, fy {res['fy_px']:.1f} px -> SID {res['sid_mm']:.1f} mm at pitch "
               f"{res['pixel_pitch_mm']:.4f} mm (base rig {res['sid_base_mm']:.1f} mm); principal point "
               f"({res['cx_px']:.1f}, {res['cy_px']:.1f}) px; distortion {', '.join(f'{d:.2e}' for d in res['dist'])}")
    typer.echo(f"wrote {path}")


def register_cmd(
    anatomy: str = typer.Argument(..., help="Phantom name or mesh path (its landmarks are matched)."),
    landmarks: Path = typer.Option(None, "--landmarks", help='JSON {"label": [u, v], ...} of landmark pixels.'),
    px: list[str] = typer.Option(None, "--px", help="label=u,v (repeatable), e.g. --px ascending_aorta=420,700."),
    method: str = typer.Option("auto", "--method", help="auto (2-3: similarity, >=4: PnP), similarity, pnp."),
    carm_path: Path = typer.Option(None, "--carm", help="C-arm TOML (default calibration/carm.toml)."),
    centre: bool = typer.Option(True, "--centre/--no-centre", help="Start from the rig centred on the arch "
                                                                    "(as the renderer places it)."),
    as_json: bool = typer.Option(False, "--json", help="Print the registration as JSON."),
) -> None:
    """Landmark 2D/3D registration: the anatomy's pose in the C-arm frame and residuals in mm."""
    from navigator.imaging import scenes
    from navigator.imaging.carm import load_carm
    from navigator.registration import parse_landmark_arg, read_landmark_pixels, register_from_pixels

    pixels = {}
    if landmarks is not None:
        pixels.update(read_landmark_pixels(landmarks))
    for item in px or []:
        label, uv = parse_landmark_arg(item)
        pixels[label] = uv
    if len(pixels) < 2:
        raise InputError("give at least 2 landmark pixels with --landmarks FILE or --px label=u,v")
    anat = _load_anatomy(anatomy)
    carm = load_carm(carm_path)
    if centre:
        carm = carm.centred_on(scenes.view_points(anat))
    reg = register_from_pixels(carm, anat, pixels, method)
    if as_json:
        typer.echo(json.dumps(reg.to_dict(), indent=2))
        return
    d = reg.to_dict()
    typer.echo(f"{reg.method} registration from {len(pixels)} landmarks: rotation {d['rotation_deg']:.2f} deg, "
               f"translation {', '.join(f'{v:.2f}' for v in d['t_mm'])} mm, RMS residual {reg.rms_mm:.3f} mm")
    for m in d["landmarks"]:
        typer.echo(f"  {m['label']:<20} {m['residual_px']:8.3f} px {m['residual_mm']:8.3f} mm")


def _load_anatomy(spec: str):
    try:
        from navigator.anatomy import load
    except ImportError:
        load = None
    if load is not None:
        return load(spec)
    from navigator.anatomy.phantoms import build_phantom

    return build_phantom(spec)


def bench_perception_cmd(
    frames: int = typer.Option(24, "--frames", min=2, help="Frames per sequence (phantom x target x condition)."),
    size: int = typer.Option(1024, "--size", min=128, help="Detector size (px); the rig is binned to it."),
    phantoms: str = typer.Option("classic,bovine,vertebral", "--phantoms", help="Comma-separated phantoms."),
    noises: str = typer.Option("low,medium,high", "--noise", help="Comma-separated noise levels."),
    roadmap: str = typer.Option("both", "--roadmap", help="off, on or both."),
    faces: int = typer.Option(4000, "--faces", min=200, help="Phantom mesh resolution."),
    seed: int = typer.Option(0, "--seed", help="Noise seed of the rendered frames."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """Tip detection rate, tip and centerline errors, false detections and time per stage."""
    from navigator.imaging.bench import format_table, run_perception_bench

    modes = {"off": (False,), "on": (True,), "both": (False, True)}
    if roadmap not in modes:
        raise InputError(f"--roadmap {roadmap!r}: use off, on or both")
    res = run_perception_bench(frames=frames, size=size, phantoms=tuple(p for p in phantoms.split(",") if p),
                               noises=tuple(n for n in noises.split(",") if n), roadmaps=modes[roadmap],
                               faces=faces, seed=seed)
    if as_json:
        typer.echo(json.dumps(res, indent=2, default=float))
        return
    typer.echo(format_table(res))
