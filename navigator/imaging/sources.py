"""Frame sources: one interface, chosen by a spec string.

    camera:N | rtsp://... | http://...   live capture (OpenCV), newest frame only, reconnects
    video:PATH                           .mkv (FFV1 lossless), .mp4, .avi
    images:DIR                           sorted PNG / TIFF (8 or 16 bit)
    dicom:PATH                           multi-frame X-ray angiography (pydicom)
    sim:classic[,target=LCCA,...]        the renderer with a scripted wire motion
    sim (with tools=callable)            the renderer fed by a callable giving tool shapes

`read(timeout_s)` returns a Frame or a SourceEvent ("end", "corrupt", "lost",
"reconnected", "timeout"); a bad frame, a truncated file or a vanished device is an event,
never an exception. Frames are grey (H, W) uint8/uint16; timestamps in seconds.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from navigator.errors import InputError

EVENT_KINDS = ("end", "corrupt", "lost", "reconnected", "timeout")


@dataclass(frozen=True)
class Frame:
    """One image. timestamp: s (arrival time for live sources, frame time for files)."""

    timestamp: float
    image: np.ndarray
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SourceEvent:
    """Something the caller should know instead of a frame."""

    timestamp: float
    kind: str
    message: str = ""


class FrameSource:
    """Base class: read() -> Frame | SourceEvent, close(), context manager, iteration.

    live: frame timestamps are on the reader's clock (arrival times), so "a frame newer
    than t" means something; file sources stamp frame times and are played in order."""

    spec: str = ""
    live: bool = False

    def read(self, timeout_s: float = 1.0) -> Frame | SourceEvent:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def frames(self, max_events: int = 100):
        """Yield Frames until "end" (or `max_events` consecutive events)."""
        bad = 0
        while True:
            item = self.read()
            if isinstance(item, Frame):
                bad = 0
                yield item
                continue
            if item.kind == "end":
                return
            bad += 1
            if bad >= max_events:
                return


def grey(image: np.ndarray) -> np.ndarray:
    """(H, W) grey from (H, W), (H, W, 1), BGR or BGRA; dtype kept."""
    import cv2

    if image.ndim == 2:
        return image
    if image.shape[2] == 1:
        return image[:, :, 0]
    if image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)


# ---------------------------------------------------------------------------------------
class VideoFileSource(FrameSource):
    """A video file read with cv2.VideoCapture; timestamps from the frame index and FPS."""

    def __init__(self, path: str | Path, fps: float | None = None):
        import cv2

        self.path = Path(path)
        self.spec = f"video:{self.path}"
        if not self.path.is_file():
            raise InputError(f"video file {self.path} not found")
        self.cap = cv2.VideoCapture(str(self.path))
        if not self.cap.isOpened():
            raise InputError(f"{self.path}: OpenCV cannot open this video (codec or container unsupported)")
        self.fps = fps or self.cap.get(cv2.CAP_PROP_FPS) or 15.0
        self.n_frames = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.index = 0
        self._failures = 0
        self._ended = False

    def read(self, timeout_s: float = 1.0) -> Frame | SourceEvent:
        if self._ended:
            return SourceEvent(self.index / self.fps, "end", f"{self.path}: end of video")
        try:
            ok, img = self.cap.read()
        except Exception as err:  # a decoder exception is an event, not a crash
            ok, img = False, None
            msg = str(err)
        else:
            msg = ""
        t = self.index / self.fps
        if ok and img is not None and img.size:
            self.index += 1
            self._failures = 0
            return Frame(t, grey(img), {"source": self.spec, "index": self.index - 1})
        self.index += 1
        self._failures += 1
        # a failed read before the known end is a corrupt frame; past it (or repeated), the end
        if self.n_frames and self.index < self.n_frames and self._failures <= 3:
            return SourceEvent(t, "corrupt", f"{self.path}: frame {self.index - 1} could not be decoded {msg}".strip())
        self._ended = True
        if self.n_frames and self.index - 1 < self.n_frames - 1:
            return SourceEvent(t, "corrupt", f"{self.path}: stream truncated at frame {self.index - 1} "
                                             f"of {self.n_frames}")
        return SourceEvent(t, "end", f"{self.path}: end of video")

    def close(self) -> None:
        self.cap.release()


class ImageFolderSource(FrameSource):
    """Sorted PNG/TIFF/JPEG files of a folder; 8/16-bit kept; timestamps index / fps."""

    EXTS = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm")

    def __init__(self, folder: str | Path, fps: float = 15.0):
        self.folder = Path(folder)
        self.spec = f"images:{self.folder}"
        if not self.folder.is_dir():
            raise InputError(f"image folder {self.folder} not found")
        self.files = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in self.EXTS)
        if not self.files:
            raise InputError(f"{self.folder}: no images ({', '.join(self.EXTS)})")
        self.fps = fps
        self.index = 0

    def read(self, timeout_s: float = 1.0) -> Frame | SourceEvent:
        import cv2

        if self.index >= len(self.files):
            return SourceEvent(self.index / self.fps, "end", f"{self.folder}: no more images")
        path = self.files[self.index]
        t = self.index / self.fps
        self.index += 1
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None or not img.size:
            return SourceEvent(t, "corrupt", f"{path}: not a readable image")
        return Frame(t, grey(img), {"source": self.spec, "index": self.index - 1, "path": str(path)})


class DicomSource(FrameSource):
    """Multi-frame (or single-frame) DICOM: frame time and pixel spacing in meta; missing
    geometry tags listed in meta["missing"] (not fatal); compressed syntaxes via pydicom's
    handlers (RLE natively, JPEG lossless / JPEG-LS / JPEG 2000 through pylibjpeg)."""

    GEOMETRY_TAGS = ("DistanceSourceToDetector", "DistanceSourceToPatient", "ImagerPixelSpacing",
                     "PositionerPrimaryAngle", "PositionerSecondaryAngle")

    def __init__(self, path: str | Path):
        import pydicom

        self.path = Path(path)
        self.spec = f"dicom:{self.path}"
        if not self.path.is_file():
            raise InputError(f"DICOM file {self.path} not found")
        try:
            self.ds = pydicom.dcmread(str(self.path))
        except Exception as err:
            raise InputError(f"{self.path}: not a readable DICOM file ({err})") from None
        ds = self.ds
        if "PixelData" not in ds:
            raise InputError(f"{self.path}: DICOM without pixel data")
        self.n_frames = int(getattr(ds, "NumberOfFrames", 1) or 1)
        ft = getattr(ds, "FrameTime", None)              # ms
        rate = getattr(ds, "CineRate", None)
        self.frame_time_s = float(ft) / 1000.0 if ft else (1.0 / float(rate) if rate else None)
        self.missing = [t for t in self.GEOMETRY_TAGS if t not in ds]
        if self.frame_time_s is None:
            self.missing.append("FrameTime")
        spacing = getattr(ds, "ImagerPixelSpacing", None) or getattr(ds, "PixelSpacing", None)
        self.meta = {
            "source": self.spec,
            "frame_time_s": self.frame_time_s,
            "pixel_spacing_mm": None if spacing is None else [float(v) for v in spacing],
            "sid_mm": float(ds.DistanceSourceToDetector) if "DistanceSourceToDetector" in ds else None,
            "sod_mm": float(ds.DistanceSourceToPatient) if "DistanceSourceToPatient" in ds else None,
            "primary_deg": float(ds.PositionerPrimaryAngle) if "PositionerPrimaryAngle" in ds else None,
            "secondary_deg": float(ds.PositionerSecondaryAngle) if "PositionerSecondaryAngle" in ds else None,
            "transfer_syntax": str(ds.file_meta.TransferSyntaxUID) if "TransferSyntaxUID" in ds.file_meta else None,
            "missing": list(self.missing),
        }
        self.index = 0
        self._pixels = None
        self._pixel_error = None

    def mm_per_px(self) -> float | None:
        """Pixel size at the isocentre when spacing and magnification are known, else the
        detector spacing, else None."""
        sp = self.meta["pixel_spacing_mm"]
        if sp is None:
            return None
        if self.meta["sid_mm"] and self.meta["sod_mm"]:
            return sp[0] * self.meta["sod_mm"] / self.meta["sid_mm"]
        return sp[0]

    def _frame(self, i: int) -> np.ndarray:
        if self._pixels is None and self._pixel_error is None:
            try:
                arr = self.ds.pixel_array
                self._pixels = arr if self.n_frames > 1 else arr[None]
            except Exception as err:
                self._pixel_error = str(err)
        if self._pixel_error is not None:
            # try frame by frame (pydicom 3) so a single bad fragment spoils one frame only
            from pydicom.pixels import pixel_array

            arr = pixel_array(self.ds, index=i)
            return arr
        return self._pixels[i]

    def read(self, timeout_s: float = 1.0) -> Frame | SourceEvent:
        dt = self.frame_time_s or (1.0 / 15.0)
        if self.index >= self.n_frames:
            return SourceEvent(self.index * dt, "end", f"{self.path}: all {self.n_frames} frames read")
        i = self.index
        self.index += 1
        try:
            img = self._frame(i)
        except Exception as err:
            return SourceEvent(i * dt, "corrupt", f"{self.path}: frame {i} cannot be decoded ({err})")
        if img.ndim == 3 and img.shape[-1] in (3, 4):
            img = grey(np.ascontiguousarray(img[..., ::-1]))
        return Frame(i * dt, np.ascontiguousarray(img), {**self.meta, "index": i})


class LiveCaptureSource(FrameSource):
    """A live device or URL via cv2.VideoCapture in a background thread that keeps only the
    newest frame (stale ones are dropped), stamps arrival times, and reopens a vanished
    device every `reconnect_s`. `capture_factory(target)` builds the capture object (tests
    pass a fake); default cv2.VideoCapture."""

    live = True

    def __init__(self, target, capture_factory: Callable | None = None, reconnect_s: float = 0.5,
                 lost_after_s: float = 1.0):
        import cv2

        self.target = target
        self.spec = f"camera:{target}"
        self.factory = capture_factory or cv2.VideoCapture
        self.reconnect_s = reconnect_s
        self.lost_after_s = lost_after_s
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self._events: list[SourceEvent] = []
        self._stop = threading.Event()
        self._seq = 0
        self._read_seq = 0
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name=f"capture-{target}", daemon=True)
        self._thread.start()

    def _open(self):
        try:
            cap = self.factory(self.target)
            return cap if cap is not None and cap.isOpened() else None
        except Exception:
            return None

    def _push_event(self, kind: str, message: str) -> None:
        with self._cond:
            self._events.append(SourceEvent(time.monotonic(), kind, message))
            self._cond.notify_all()

    def _run(self) -> None:
        cap = self._open()
        was_lost = cap is None
        if cap is None:
            self._push_event("lost", f"{self.spec}: cannot open the device; retrying every {self.reconnect_s} s")
        while not self._stop.is_set():
            if cap is None:
                if self._stop.wait(self.reconnect_s):
                    break
                cap = self._open()
                if cap is not None and was_lost:
                    self._push_event("reconnected", f"{self.spec}: device back")
                    was_lost = False
                continue
            try:
                ok, img = cap.read()
            except Exception:
                ok, img = False, None
            if not ok or img is None:
                try:
                    cap.release()
                except Exception:
                    pass
                cap = None
                was_lost = True
                self._push_event("lost", f"{self.spec}: device stopped delivering frames; reconnecting")
                continue
            with self._cond:
                if self._frame is not None and self._read_seq < self._seq:
                    self.dropped += 1                       # never read: stale, replaced
                self._seq += 1
                self._frame = Frame(time.monotonic(), grey(img), {"source": self.spec, "seq": self._seq})
                self._cond.notify_all()
        if cap is not None:
            try:
                cap.release()
            except Exception:
                pass

    def read(self, timeout_s: float = 1.0) -> Frame | SourceEvent:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if self._events:
                    return self._events.pop(0)
                if self._frame is not None and self._read_seq < self._seq:
                    self._read_seq = self._seq
                    return self._frame
                left = deadline - time.monotonic()
                if left <= 0:
                    return SourceEvent(time.monotonic(), "timeout", f"{self.spec}: no new frame in {timeout_s} s")
                self._cond.wait(left)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


class SimSource(FrameSource):
    """The renderer as a source. `tools()` returns (guidewire (N,3), catheter (M,3)) mm or an
    object with .guidewire/.catheter; or scripted: the wire advanced along a phantom route."""

    def __init__(self, anatomy, carm=None, tools: Callable | None = None, *, wire_radius_mm: float = 0.178,
                 catheter_radius_mm: float = 0.833, roadmap: bool = False, noise="medium", fps: float = 15.0,
                 seed: int = 0, bits: int = 8, script: dict | None = None, n_frames: int | None = None,
                 realtime: bool = False):
        from navigator.imaging import scenes
        from navigator.imaging.carm import load_carm
        from navigator.imaging.render import FluoroRenderer

        self.spec = f"sim:{getattr(anatomy, 'name', '') or 'anatomy'}"
        self.anatomy = anatomy
        self.carm = carm if carm is not None else load_carm().centred_on(scenes.view_points(anatomy))
        self.renderer = FluoroRenderer(anatomy, self.carm)
        self.tools = tools
        self.kw = dict(roadmap=roadmap, noise=noise, bits=bits)
        self.radii = (wire_radius_mm, catheter_radius_mm)
        self.fps, self.seed, self.realtime = fps, seed, realtime
        self.index = 0
        self.n_frames = n_frames
        self._t0 = time.monotonic()
        self.script = None
        if tools is None:
            script = dict(script or {})
            kind = script.get("phantom", anatomy.name or "classic")
            path = scenes.phantom_wire_path(kind, script.get("target", "LCCA"))
            speed = float(script.get("speed_mm_s", 10.0))
            start = float(script.get("start_mm", 170.0))
            self.script = (path, speed, start, float(script.get("gap_mm", 25.0)))
            if self.n_frames is None:
                self.n_frames = int((len(path) - 4 - start) / speed * fps)
        self.last_truth = None

    def read(self, timeout_s: float = 1.0) -> Frame | SourceEvent:
        from navigator.imaging import scenes

        t = self.index / self.fps
        if self.n_frames is not None and self.index >= self.n_frames:
            return SourceEvent(t, "end", f"{self.spec}: scripted motion finished")
        if self.realtime:
            wait = self._t0 + t - time.monotonic()
            if wait > 0:
                time.sleep(min(wait, timeout_s))
        if self.script is not None:
            path, speed, start, gap = self.script
            pose = scenes.tool_pose(path, start + speed * t, gap_mm=gap, roll_deg=20.0 * t)
            gw, ct = pose.guidewire, pose.catheter
        else:
            shapes = self.tools()
            gw, ct = (shapes.guidewire, shapes.catheter) if hasattr(shapes, "guidewire") else shapes
        img, truth = self.renderer.render(gw, ct, *self.radii, seed=self.seed + self.index, **self.kw)
        self.last_truth = truth
        self.index += 1
        return Frame(t, img, {"source": self.spec, "index": self.index - 1, "truth_tip_px": truth.tip_px.tolist(),
                              "mm_per_px": self.carm.mm_per_px_at_isocentre})


# ---------------------------------------------------------------------------------------
def open_source(spec: str, **kw) -> FrameSource:
    """A FrameSource for `spec` (see the module docstring). Raises InputError for a bad spec."""
    kind, sep, arg = spec.partition(":")
    kind = kind.lower()
    if "://" in spec:
        return LiveCaptureSource(spec, **kw)
    if kind == "camera":
        try:
            return LiveCaptureSource(int(arg), **kw)
        except ValueError:
            return LiveCaptureSource(arg, **kw)
    if kind == "video":
        return VideoFileSource(arg, **kw)
    if kind == "images":
        return ImageFolderSource(arg, **kw)
    if kind == "dicom":
        return DicomSource(arg, **kw)
    if kind == "sim":
        return _open_sim(arg, **kw)
    p = Path(spec)
    if p.is_dir():
        return ImageFolderSource(p, **kw)
    if p.suffix.lower() in (".mkv", ".mp4", ".avi", ".mov"):
        return VideoFileSource(p, **kw)
    if p.suffix.lower() in (".dcm", ".dicom"):
        return DicomSource(p, **kw)
    raise InputError(f"unknown frame source {spec!r}; use camera:N, video:PATH, images:DIR, dicom:PATH, "
                     "sim:PHANTOM or a capture URL")


def _open_sim(arg: str, **kw) -> SimSource:
    """sim:classic[,target=RCCA,noise=high,roadmap=1,speed=10]"""
    parts = [a for a in arg.split(",") if a]
    name = parts[0] if parts and "=" not in parts[0] else "classic"
    opts = dict(a.split("=", 1) for a in parts if "=" in a)
    anatomy = kw.pop("anatomy", None)
    if anatomy is None:
        from navigator.anatomy.phantoms import PHANTOMS, build_phantom

        if name not in PHANTOMS:
            raise InputError(f"sim:{name}: unknown phantom; use one of {', '.join(PHANTOMS)}")
        anatomy = build_phantom(name, int(opts.get("faces", 4000)))
    script = {"phantom": name, "target": opts.get("target", "LCCA"), "speed_mm_s": float(opts.get("speed", 10.0))}
    if "noise" in opts:
        kw.setdefault("noise", opts["noise"])
    if "roadmap" in opts:
        kw.setdefault("roadmap", opts["roadmap"] in ("1", "true", "yes"))
    if kw.get("tools") is not None:
        script = None
    return SimSource(anatomy, script=script, **kw)
