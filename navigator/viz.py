"""rerun logging of a run: one recording per run with a default blueprint.

Entity paths (stable; tests and the README refer to them):
- 3D (anatomy frame, mm):  world/anatomy (Mesh3D, static), world/landmarks (Points3D),
  world/plan/tree (LineStrips3D), world/plan/path (LineStrips3D), world/plan/nodes
  (Points3D coloured by primitive), world/tip/estimate (Points3D), world/tip/covariance
  (Ellipsoids3D, `n_sigma` sigma), world/truth/guidewire, world/truth/catheter
  (LineStrips3D, twin only), world/truth/tip (Points3D)
- 2D (image px of the full-size frame, scaled with the logged image):  fluoro/image
  (Image / JPEG EncodedImage), fluoro/wire (LineStrips2D, segmented centerline),
  fluoro/plan (LineStrips2D + fluoro/plan/nodes Points2D), fluoro/tip (Points2D),
  fluoro/truth (LineStrips2D)
- time series:  metrics/error/<name>, metrics/latency/<stage>, metrics/axes/<axis>,
  metrics/command/<axis>, metrics/<other> (Scalars)
- text:  log (TextLog of state changes and decisions)
Timelines: "time" (duration, the frame timestamp in s) and "frame" (sequence) when given.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

PRIMITIVE_RGB = {"start": (200, 200, 200), "glide": (31, 119, 180), "rebound": (255, 127, 14),
                 "launch": (44, 160, 44)}
OTHER_RGB = (148, 103, 189)
DEFAULT_GRPC = "rerun+http://127.0.0.1:9876/proxy"
LEVELS = {"DEBUG", "INFO", "WARN", "ERROR", "CRITICAL", "TRACE"}


PLANE_ROOTS = {"a": "fluoro", "b": "fluoro_b"}  # imaging plane -> its 2D entity root


def default_blueprint(biplane: bool = False) -> Any:
    """3D view | (fluoroscopy over time series + text log); `biplane`: the second plane's
    frames (its looks) beside the main plane's."""
    import rerun.blueprint as rrb

    fluoro = rrb.Spatial2DView(origin="/fluoro", name="Fluoroscopy")
    if biplane:
        fluoro = rrb.Horizontal(fluoro, rrb.Spatial2DView(origin="/fluoro_b",
                                                          name="Plane B (looks)"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="Anatomy 3D"),
            rrb.Vertical(
                fluoro,
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="/metrics/error", name="Tracking error [mm]"),
                    rrb.TimeSeriesView(origin="/metrics/latency", name="Latency [ms]"),
                    rrb.TimeSeriesView(origin="/metrics/axes", name="Axes [mm, deg]"),
                    rrb.TimeSeriesView(origin="/metrics/command", name="Commands [mm, deg]"),
                ),
                rrb.TextLogView(origin="/log", name="State log"),
                row_shares=[3, 2, 1],
            ),
            column_shares=[1, 1],
        ),
        collapse_panels=True,
    )


def covariance_ellipsoid(cov3: np.ndarray, n_sigma: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """(half_sizes (3,) mm, quaternion xyzw (4,)) of the n-sigma ellipsoid of a 3x3 cov (mm^2)."""
    c = np.asarray(cov3, dtype=np.float64).reshape(3, 3)
    w, v = np.linalg.eigh(0.5 * (c + c.T))
    if np.linalg.det(v) < 0:
        v[:, 0] = -v[:, 0]
    half = n_sigma * np.sqrt(np.clip(w, 0.0, None))
    return half, _quat_xyzw(v)


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) of a rotation matrix (Shepperd's method)."""
    t = np.trace(R)
    if t > 0:
        s = 2.0 * np.sqrt(1.0 + t)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def _nodes_xyz(plan_nodes: Any) -> np.ndarray:
    if len(plan_nodes) and isinstance(plan_nodes[0], dict):
        return np.array([n["point"] for n in plan_nodes], dtype=np.float64).reshape(-1, 3)
    return np.asarray(plan_nodes, dtype=np.float64).reshape(-1, 3)


class RunLogger:
    """Logs one run to rerun: to `path` (.rrd), streamed to `connect_addr`, or both.

    Images: every `image_every`-th call of `log_frame` logs the image, downscaled by
    `image_scale` (integer, area average) and JPEG-compressed at `jpeg_quality` (None: raw);
    overlays are logged every call, scaled to match. `enabled=False` makes every call a no-op.
    `stats()` gives the mean cost per call of each method (ms) measured while logging.
    """

    def __init__(self, path: str | Path | None = None, connect_addr: str | None = None, *,
                 application_id: str = "navigator", recording_id: str | None = None,
                 image_every: int = 1, image_scale: int = 2, jpeg_quality: int | None = 80,
                 n_sigma: float = 2.0, blueprint: Any = "default", enabled: bool = True) -> None:
        self.enabled = enabled and (path is not None or connect_addr is not None)
        self.path = Path(path) if path is not None else None
        self.image_every = max(1, int(image_every))
        self.image_scale = max(1, int(image_scale))
        self.jpeg_quality = jpeg_quality
        self.n_sigma = n_sigma
        self.connect_addr = connect_addr
        self._flush_timeout_s = 2.0 if connect_addr is not None else 1e9
        self._n_frames = 0
        self._cost: dict[str, list[float]] = {}
        self.rec = None
        if not self.enabled:
            return
        os.environ.setdefault("RERUN_ANALYTICS", "0")
        import rerun as rr

        self._rr = rr
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
        bp = default_blueprint() if blueprint == "default" else blueprint
        if self.path is not None and connect_addr is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.rec.set_sinks(rr.FileSink(str(self.path)),
                               rr.GrpcSink(connect_addr or DEFAULT_GRPC))
            if bp is not None:
                self.rec.send_blueprint(bp)
        elif self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(self.path), default_blueprint=bp)
        else:
            self.rec.connect_grpc(connect_addr or DEFAULT_GRPC, default_blueprint=bp)
        self.rec.log("world", rr.ViewCoordinates.LBU, static=True)  # LPS: Left, Back, Up
        if self.jpeg_quality is not None:  # warm the encoder: its first call costs ~25 ms
            rr.Image(np.zeros((16, 16), np.uint8)).compress(jpeg_quality=self.jpeg_quality)
        _downscale(np.zeros((16, 16), np.uint8), 2)

    # ------------------------------------------------------------------ helpers
    def _time(self, t: float | None, frame: int | None = None) -> None:
        if t is not None:
            self.rec.set_time("time", duration=float(t))
        if frame is not None:
            self.rec.set_time("frame", sequence=int(frame))

    def _timed(self, name: str, t0: float) -> None:
        self._cost.setdefault(name, []).append((time.perf_counter() - t0) * 1e3)

    def stats(self) -> dict[str, dict[str, float]]:
        """{method: {"calls", "mean_ms", "max_ms"}} measured so far."""
        return {k: {"calls": len(v), "mean_ms": float(np.mean(v)), "max_ms": float(np.max(v))}
                for k, v in self._cost.items()}

    # ------------------------------------------------------------------ 3D, static
    def log_anatomy(self, anatomy: Any) -> None:
        """The lumen mesh (walls translucent red, caps omitted) and the landmarks, static."""
        if not self.enabled:
            return
        rr, t0 = self._rr, time.perf_counter()
        faces = anatomy.faces
        caps = getattr(anatomy, "cap_faces", None)
        if caps is not None and np.any(caps):
            faces = faces[~np.asarray(caps, dtype=bool)]
        self.rec.log("world/anatomy", rr.Mesh3D(vertex_positions=anatomy.vertices,
                                                triangle_indices=faces,
                                                albedo_factor=(220, 80, 80, 90)), static=True)
        marks = getattr(anatomy, "landmarks", {}) or {}
        if marks:
            pts, labels = [], []
            for k, v in marks.items():
                for p in np.atleast_2d(v):
                    pts.append(p)
                    labels.append(k)
            self.rec.log("world/landmarks", rr.Points3D(np.array(pts), labels=labels, radii=1.0,
                                                        colors=(250, 250, 120)), static=True)
        self._timed("log_anatomy", t0)

    def log_plan(self, plan_nodes: Any, primitives: Sequence[str] | None = None,
                 tree_points: np.ndarray | None = None, tree_parents: np.ndarray | None = None,
                 t: float | None = None, plan_id: int = 0) -> None:
        """The plan (path + nodes coloured by primitive) and optionally the RRT tree.

        plan_nodes: (N,3) mm or the plan JSON's node dicts; tree_parents[i]: parent index of
        tree_points[i] (-1 for the root). Logged at time `t` (default 0): log each replan at
        its time and the viewer shows the plan in force.
        """
        if not self.enabled:
            return
        rr, t0 = self._rr, time.perf_counter()
        pts = _nodes_xyz(plan_nodes)
        if primitives is None and len(plan_nodes) and isinstance(plan_nodes[0], dict):
            primitives = [n.get("primitive", "") for n in plan_nodes]
        prims = list(primitives) if primitives is not None else [""] * len(pts)
        cols = [PRIMITIVE_RGB.get(p, OTHER_RGB) for p in prims]
        # temporal, not static: a replan logged later must replace it in the viewer
        static = False
        self._time(0.0 if t is None else t)
        self.rec.log("world/plan/path", rr.LineStrips3D([pts], radii=0.3, colors=(255, 255, 255)),
                     static=static)
        self.rec.log("world/plan/nodes", rr.Points3D(pts, colors=cols, radii=0.8,
                                                     labels=[f"{i}:{p}" for i, p in enumerate(prims)],
                                                     show_labels=False), static=static)
        if tree_points is not None and tree_parents is not None:
            tp = np.asarray(tree_points, dtype=np.float64).reshape(-1, 3)
            par = np.asarray(tree_parents, dtype=np.int64).reshape(-1)
            child = np.nonzero(par >= 0)[0]
            segs = np.stack([tp[par[child]], tp[child]], axis=1)
            self.rec.log("world/plan/tree", rr.LineStrips3D(segs, radii=0.08,
                                                            colors=(120, 120, 120)), static=static)
        self.rec.log("log", rr.TextLog(f"plan {plan_id}: {len(pts)} nodes", level="INFO"),
                     static=False)
        self._timed("log_plan", t0)

    # ------------------------------------------------------------------ per frame
    def log_frame(self, t: float, image: np.ndarray | None, detection: Any = None,
                  plan_px: np.ndarray | None = None, frame: int | None = None,
                  truth_px: np.ndarray | None = None, plane: str = "a") -> None:
        """A fluoroscopy frame (subsampled/compressed per the settings) with overlays in px.

        detection: a WireDetection-like object or dict with found, tip_px (2,),
        centerline_px (M,2). plan_px (N,2): the projected plan. truth_px (K,2): the true
        projected centerline (twin). plane: "b" for a biplane's second plane (under
        fluoro_b/; every frame of it kept, none counted for image_every).
        """
        if not self.enabled:
            return
        rr, t0 = self._rr, time.perf_counter()
        self._time(t, frame)
        s = float(self.image_scale)
        root = PLANE_ROOTS[plane]
        main = plane == "a"
        if image is not None and (not main or self._n_frames % self.image_every == 0):
            img = np.asarray(image)
            if self.image_scale > 1:
                img = _downscale(img, self.image_scale)
            if img.dtype == np.uint16:
                img = (img >> 8).astype(np.uint8)
            if img.ndim == 3 and img.shape[2] == 3:
                img = np.ascontiguousarray(img[..., ::-1])  # OpenCV BGR -> RGB
            picture = rr.Image(img)
            if self.jpeg_quality is not None and img.dtype == np.uint8:
                picture = picture.compress(jpeg_quality=self.jpeg_quality)
            self.rec.log(f"{root}/image", picture)
        if image is not None and main:
            self._n_frames += 1
        if detection is not None:
            get = detection.get if isinstance(detection, Mapping) else (
                lambda k, d=None: getattr(detection, k, d))
            found = bool(get("found", True))
            cl, tip = get("centerline_px"), get("tip_px")
            if found and cl is not None and len(cl):
                self.rec.log(f"{root}/wire", rr.LineStrips2D(
                    [np.asarray(cl, dtype=np.float32) / s], colors=(255, 60, 60), radii=0.6))
            else:
                self.rec.log(f"{root}/wire", rr.Clear(recursive=False))
            if found and tip is not None:
                self.rec.log(f"{root}/tip", rr.Points2D(
                    np.asarray(tip, dtype=np.float32).reshape(1, 2) / s,
                    colors=(255, 255, 0), radii=2.0))
            else:
                self.rec.log(f"{root}/tip", rr.Clear(recursive=False))
        if plan_px is not None:
            pp = np.asarray(plan_px, dtype=np.float32).reshape(-1, 2) / s
            self.rec.log(f"{root}/plan", rr.LineStrips2D([pp], colors=(80, 160, 255), radii=0.5))
            self.rec.log(f"{root}/plan/nodes", rr.Points2D(pp, colors=(80, 160, 255), radii=1.5))
        if truth_px is not None:
            tp = np.asarray(truth_px, dtype=np.float32).reshape(-1, 2) / s
            self.rec.log(f"{root}/truth", rr.LineStrips2D([tp], colors=(0, 255, 120), radii=0.4))
        self._timed("log_frame", t0)

    def log_tip(self, t: float, p3d: np.ndarray, cov3: np.ndarray | None = None,
                frame: int | None = None) -> None:
        """The estimated 3D tip (mm) and its n-sigma covariance ellipsoid (cov in mm^2)."""
        if not self.enabled:
            return
        rr, t0 = self._rr, time.perf_counter()
        self._time(t, frame)
        p = np.asarray(p3d, dtype=np.float64).reshape(1, 3)
        self.rec.log("world/tip/estimate", rr.Points3D(p, colors=(255, 255, 0), radii=0.7))
        if cov3 is not None:
            half, q = covariance_ellipsoid(cov3, self.n_sigma)
            self.rec.log("world/tip/covariance", rr.Ellipsoids3D(
                centers=p, half_sizes=[half], quaternions=[q], colors=(255, 255, 0, 80),
                fill_mode=rr.components.FillMode.MajorWireframe))
        self._timed("log_tip", t0)

    def log_true_wire(self, t: float, guidewire: np.ndarray, catheter: np.ndarray | None = None,
                      frame: int | None = None) -> None:
        """The twin's true tool shapes (mm), ground truth only."""
        if not self.enabled:
            return
        rr, t0 = self._rr, time.perf_counter()
        self._time(t, frame)
        gw = np.asarray(guidewire, dtype=np.float64).reshape(-1, 3)
        self.rec.log("world/truth/guidewire", rr.LineStrips3D([gw], colors=(0, 255, 120), radii=0.45))
        if len(gw):
            self.rec.log("world/truth/tip", rr.Points3D(gw[-1:], colors=(0, 255, 120), radii=0.6))
        if catheter is not None and len(catheter):
            self.rec.log("world/truth/catheter", rr.LineStrips3D(
                [np.asarray(catheter, dtype=np.float64).reshape(-1, 3)], colors=(0, 180, 255), radii=0.9))
        self._timed("log_true_wire", t0)

    def log_scalars(self, t: float, values: Mapping[str, float], prefix: str = "metrics",
                    frame: int | None = None) -> None:
        """Scalars at `prefix/<key>` (keys may contain "/", e.g. "error/tracking_mm",
        "latency/segment", "axes/guidewire_insertion_mm"); None/NaN values are skipped."""
        if not self.enabled:
            return
        rr, t0 = self._rr, time.perf_counter()
        self._time(t, frame)
        for k, v in values.items():
            if v is None or not np.isfinite(v):
                continue
            self.rec.log(f"{prefix}/{k}", rr.Scalars(float(v)))
        self._timed("log_scalars", t0)

    def log_axes(self, t: float, positions: Mapping[str, float] | Any = None,
                 command: Mapping[str, float] | Any = None, frame: int | None = None) -> None:
        """Axis positions and commanded targets (AXES dicts or AxisPositions dataclasses)."""
        for group, val in (("axes", positions), ("command", command)):
            if val is None:
                continue
            d = val if isinstance(val, Mapping) else getattr(val, "__dict__", {})
            self.log_scalars(t, {f"{group}/{k}": v for k, v in d.items()}, frame=frame)

    def log_latency(self, t: float, stages_ms: Mapping[str, float], frame: int | None = None) -> None:
        self.log_scalars(t, {f"latency/{k}": v for k, v in stages_ms.items()}, frame=frame)

    def log_state(self, t: float, text: str, level: str = "INFO", frame: int | None = None) -> None:
        """A state change or decision as a text log line (level: INFO, WARN, ERROR, ...)."""
        if not self.enabled:
            return
        rr, t0 = self._rr, time.perf_counter()
        self._time(t, frame)
        lvl = level.upper()
        self.rec.log("log", rr.TextLog(text, level=lvl if lvl in LEVELS else "INFO"))
        self._timed("log_state", t0)

    def flush(self) -> None:
        """Push everything logged so far to the sinks (a killed run keeps it readable)."""
        if self.rec is not None:
            try:
                self.rec.flush(timeout_sec=self._flush_timeout_s)
            except Exception as err:
                import warnings

                warnings.warn(f"rerun: flush failed: {err}", stacklevel=2)

    def close(self) -> None:
        """Flush and close the sinks (the .rrd gets its footer)."""
        if self.rec is None:
            return
        try:
            self.rec.flush(timeout_sec=self._flush_timeout_s)
        except Exception as err:  # an unreachable viewer must not fail the run
            import warnings

            warnings.warn(f"rerun: could not deliver everything to {self.connect_addr}: {err}",
                          stacklevel=2)
        finally:
            try:
                self.rec.disconnect()
            finally:
                self.rec = None
                self.enabled = False

    def __enter__(self) -> "RunLogger":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _downscale(img: np.ndarray, k: int) -> np.ndarray:
    """Area-average downscale by an integer factor (cv2 INTER_AREA)."""
    import cv2

    h, w = img.shape[:2]
    return cv2.resize(img, (max(1, w // k), max(1, h // k)), interpolation=cv2.INTER_AREA)


def rrd_entity_paths(path: str | Path) -> set[str]:
    """Entity paths present in an .rrd file's recording store (headless check)."""
    from rerun.chunk import RrdReader

    return {str(c.entity_path) for c in RrdReader(str(path)).stream()}
