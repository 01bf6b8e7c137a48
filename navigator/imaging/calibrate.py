"""C-arm intrinsics from images of a planar target (OpenCV checkerboard or circle grid).

A C-arm is a pinhole camera with focal length f = SID / pitch (px) and a principal point.
Images follow the display convention of `CArm` (mirrored), so they are flipped left-right
before cv2.calibrateCamera and the principal column is flipped back. The result is written
as a calibration TOML loadable by `load_carm` ([carm] with the estimated sid_mm and
principal_px, the rest copied from the base rig) plus an [intrinsics] record.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from navigator.errors import InputError
from navigator.imaging.carm import CArm


def board_points(pattern: tuple[int, int], spacing_mm: float, circles: bool = False) -> np.ndarray:
    """(cols*rows, 3) target points (mm, z = 0) in OpenCV's detection order."""
    cols, rows = pattern
    g = np.zeros((rows * cols, 3), np.float32)
    g[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * spacing_mm
    return g


def find_target(image: np.ndarray, pattern: tuple[int, int], circles: bool = False) -> np.ndarray | None:
    """(N, 2) float32 sub-pixel target points of one (already un-mirrored) image, or None."""
    img = image
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = cv2.normalize(img.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if circles:
        ok, pts = cv2.findCirclesGrid(img, pattern, flags=cv2.CALIB_CB_SYMMETRIC_GRID)
        return pts.reshape(-1, 2) if ok else None
    ok, pts = cv2.findChessboardCorners(img, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    pts = cv2.cornerSubPix(img, pts, (5, 5), (-1, -1), crit)
    return pts.reshape(-1, 2)


def calibrate_intrinsics(images: list[np.ndarray], pattern: tuple[int, int], spacing_mm: float,
                         base: CArm, circles: bool = False, mirrored: bool = True,
                         names: list[str] | None = None) -> dict:
    """Estimate fx, fy, cx, cy (display pixels) and distortion; derive sid_mm = fx * pitch.

    images: grey or colour frames; pattern: inner corners (cols, rows) or circle grid;
    spacing_mm: square size or circle spacing. Returns a dict (see `write_calibration`)."""
    names = names or [f"image {i}" for i in range(len(images))]
    obj, img_pts, used, skipped = [], [], [], []
    size = None
    for name, im in zip(names, images):
        if mirrored:
            im = cv2.flip(im, 1)
        h, w = im.shape[:2]
        if size is None:
            size = (w, h)
        elif size != (w, h):
            raise InputError(f"{name}: size {w}x{h} differs from the first image's {size[0]}x{size[1]}")
        pts = find_target(im, pattern, circles)
        if pts is None:
            skipped.append(name)
            continue
        obj.append(board_points(pattern, spacing_mm, circles))
        img_pts.append(pts.astype(np.float32))
        used.append(name)
    if len(used) < 3:
        raise InputError(f"the target ({pattern[0]}x{pattern[1]} {'circles' if circles else 'corners'}) was found "
                         f"in {len(used)} image(s); need at least 3 views at different tilts "
                         f"(not found in: {', '.join(skipped) or '-'})")
    flags = cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    rms, k, dist, _, _ = cv2.calibrateCamera(obj, img_pts, size, None, None, flags=flags)
    w, h = size
    fx, fy, cx, cy = float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
    if mirrored:
        cx = (w - 1) - cx
    pitch = base.pixel_pitch_mm * base.detector_px[0] / w      # detector pitch at this image size
    sid = 0.5 * (fx + fy) * pitch
    return {"fx_px": fx, "fy_px": fy, "cx_px": cx, "cy_px": cy, "dist": [float(v) for v in dist.ravel()],
            "rms_px": float(rms), "image_size": [w, h], "images_used": used, "images_skipped": skipped,
            "pattern": list(pattern), "spacing_mm": spacing_mm, "circles": circles,
            "sid_mm": sid, "pixel_pitch_mm": pitch, "sid_base_mm": base.sid_mm}


def calibrated_carm(base: CArm, result: dict) -> CArm:
    """The base rig with the estimated SID and principal point (at the calibrated image size)."""
    w, h = result["image_size"]
    rig = base if tuple(base.detector_px) == (w, h) else base.scaled(w / base.detector_px[0])
    return dataclasses.replace(rig, sid_mm=result["sid_mm"], pixel_pitch_mm=result["pixel_pitch_mm"],
                               principal_px=(result["cx_px"], result["cy_px"]))


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float, np.floating, np.integer)):
        return repr(float(v)) if isinstance(v, (float, np.floating)) else str(int(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def write_calibration(path: str | Path, carm: CArm, result: dict, render: dict | None = None) -> Path:
    """Write [carm] (+ [render] copied from the base file) + [intrinsics] as TOML."""
    p = Path(path)
    lines = ["# C-arm calibration written by `navigator calibrate intrinsics`", "", "[carm]"]
    for k, v in carm.to_dict().items():
        lines.append(f"{k} = {_toml_value(v)}")
    if render:
        lines += ["", "[render]"] + [f"{k} = {_toml_value(v)}" for k, v in render.items()]
    lines += ["", "[intrinsics]"]
    for k, v in result.items():
        lines.append(f"{k} = {_toml_value(v)}")
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text("\n".join(lines) + "\n")
    return p


def render_target(carm: CArm, pattern: tuple[int, int], spacing_mm: float, rotation: np.ndarray,
                  centre_mm: np.ndarray, circles: bool = False, px_per_mm: float = 8.0) -> np.ndarray:
    """(H, W) uint8 X-ray-like image of a radio-opaque planar target (dark squares / discs on
    a bright field) whose board frame is rotated by `rotation` (3,3) and centred at `centre_mm`
    in the world: exact, since a plane maps to the image by a homography."""
    cols, rows = pattern
    margin = 1.5 * spacing_mm
    wmm, hmm = (cols + 1) * spacing_mm + 2 * margin, (rows + 1) * spacing_mm + 2 * margin
    tw, th = int(wmm * px_per_mm), int(hmm * px_per_mm)
    tex = np.full((th, tw), 230, np.uint8)
    if circles:
        for j in range(rows):
            for i in range(cols):
                c = (int((margin + (i + 1) * spacing_mm) * px_per_mm), int((margin + (j + 1) * spacing_mm) * px_per_mm))
                cv2.circle(tex, c, int(0.3 * spacing_mm * px_per_mm), 40, -1, cv2.LINE_AA)
    else:
        for j in range(rows + 1):
            for i in range(cols + 1):
                if (i + j) % 2 == 0:
                    x0, y0 = (margin + i * spacing_mm) * px_per_mm, (margin + j * spacing_mm) * px_per_mm
                    cv2.rectangle(tex, (int(x0), int(y0)), (int((x0 + spacing_mm * px_per_mm)) - 1,
                                                            int((y0 + spacing_mm * px_per_mm)) - 1), 40, -1)
    # texture px -> board mm (x right, y down) -> world -> image
    corners_tex = np.array([[0, 0], [tw, 0], [tw, th], [0, th]], np.float64)
    board = np.c_[corners_tex / px_per_mm - [wmm / 2, hmm / 2], np.zeros(4)]
    world = board @ np.asarray(rotation).T + np.asarray(centre_mm)
    img_pts = carm.project(world)
    hmat = cv2.getPerspectiveTransform(corners_tex.astype(np.float32), img_pts.astype(np.float32))
    w, h = carm.detector_px
    out = cv2.warpPerspective(tex, hmat, (w, h), flags=cv2.INTER_AREA, borderValue=200)
    return out
