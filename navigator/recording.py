"""Recordings: a directory written incrementally and crash-safely, and its reader.

Layout (format "navigator-recording", version 1)::

    REC/
      session.json        one JSON object, replaced atomically (tmp + fsync + os.replace)
      events.jsonl        one JSON object per line, appended + flushed per line
      frames.jsonl        one line per frame whose PNG is complete: {"index", "t", "path", ...}
      frames/000000.png   lossless frames (8- or 16-bit grey or 8-bit BGR), one per frame
      frames_b.jsonl      a biplane's second plane: one line per frame it judged (a look),
      frames_b/000000.png   written like the main plane's (by plane B's own frame index)
      run.rrd             the rerun log of the run (written by navigator.viz.RunLogger)
      anatomy.npz         the exact mesh the run was made on (float64 vertices, faces, cap
                          flags, landmarks), written before session.json: replay and
                          what-ifs load it, so a recording does not depend on a phantom
                          being rebuilt bit for bit (its build differs between machines)
                          or on a mesh file staying where it was

Crash safety (kill -9): a PNG is encoded to `frames/.NNNNNN.png.tmp` and renamed with
os.replace, then its line goes to frames.jsonl, so every frame listed or present under its
final name is complete. Event lines are flushed to the OS on every append (survives a killed
process); they are fsync'ed after every frame (and on close) for power loss. The reader
skips a torn last line with a warning.

Event lines (all optional except "kind"; "type" is accepted for "kind"; the writer adds
"seq" and "wall_time"): see `frame_event` for the per-frame line the analysis reads;
other kinds: "state", "decision", "command", "replan", "plan" ({"plan_id", "plan"}: the
plan in force after a replan, the old route spliced in front, `navigator.loop.splice_plan`),
"end".

A user-assembled folder works too: frames (PNG/TIFF, sorted by name) in `frames/` or the
folder itself, plus a session.json with "plan" (at least "nodes"), "calibration" and
"registration"; events.jsonl is optional.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import queue
import re
import threading
import time
import warnings
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from navigator.errors import InputError

FORMAT = "navigator-recording"
VERSION = 1
SESSION_FILE = "session.json"
EVENTS_FILE = "events.jsonl"
FRAMES_INDEX = "frames.jsonl"
FRAMES_DIR = "frames"
FRAMES_B_INDEX = "frames_b.jsonl"
FRAMES_B_DIR = "frames_b"
PLANES = {"a": (FRAMES_DIR, FRAMES_INDEX), "b": (FRAMES_B_DIR, FRAMES_B_INDEX)}  # dir, index
RRD_FILE = "run.rrd"
ANATOMY_FILE = "anatomy.npz"
FRAME_SUFFIXES = (".png", ".tif", ".tiff")


# ----------------------------------------------------------------------------- JSON helpers
def jsonable(obj: Any) -> Any:
    """`obj` with numpy arrays/scalars, dataclasses, Paths and tuples made JSON-ready.

    Non-finite floats become None (JSON has no NaN).
    """
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return jsonable(dataclasses.asdict(obj))
    if hasattr(obj, "to_dict"):
        return jsonable(obj.to_dict())
    return obj


def _dumps(obj: Any) -> str:
    return json.dumps(jsonable(obj), separators=(",", ":"), allow_nan=False)


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write `obj` as JSON to `path` via a temp file, fsync and os.replace (never torn)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(jsonable(obj), fh, indent=1, allow_nan=False)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def read_jsonl(path: str | Path) -> list[dict]:
    """Objects of a JSON-lines file; a torn or corrupt LAST line is skipped with a warning.

    A corrupt line before the last one raises InputError naming the line.
    """
    path = Path(path)
    if not path.exists():
        return []
    raw = path.read_bytes()
    lines = raw.split(b"\n")
    out: list[dict] = []
    # the last element is b"" when the file ends with a newline
    last = len(lines) - 1 if lines and lines[-1] == b"" else len(lines)
    for i, line in enumerate(lines[:last]):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            if i == last - 1:
                warnings.warn(f"{path}: line {i + 1} is torn (the writer stopped mid-line); "
                              f"skipped it, kept {len(out)} lines", stacklevel=2)
                break
            raise InputError(f"{path}: line {i + 1} is not valid JSON ({err.msg}); "
                             "fix or delete that line") from None
        if not isinstance(obj, dict):
            raise InputError(f"{path}: line {i + 1} is not a JSON object")
        out.append(obj)
    return out


# ----------------------------------------------------------------------------- anatomy hash
def anatomy_sha256(vertices: np.ndarray, faces: np.ndarray) -> str:
    """SHA-256 hex of the mesh: shapes, then float64-LE vertices (mm), then int64-LE faces."""
    v = np.ascontiguousarray(vertices, dtype="<f8")
    f = np.ascontiguousarray(faces, dtype="<i8")
    h = hashlib.sha256()
    h.update(f"v{v.shape}f{f.shape}".encode())
    h.update(v.tobytes())
    h.update(f.tobytes())
    return h.hexdigest()


def anatomy_reference(anatomy: Any, spec: str | None = None, faces: int | None = None,
                      annotations: str | None = None) -> dict:
    """The session's "anatomy" entry: how to reload it (spec, faces) and its hash."""
    return {
        "spec": spec if spec is not None else (getattr(anatomy, "source", "") or anatomy.name),
        "name": getattr(anatomy, "name", ""),
        "faces": faces,
        "annotations": annotations,
        "n_vertices": int(len(anatomy.vertices)),
        "n_faces": int(len(anatomy.faces)),
        "sha256": anatomy_sha256(anatomy.vertices, anatomy.faces),
    }


def check_anatomy(session: dict, anatomy: Any) -> None:
    """Raise InputError when `anatomy` is not the mesh the recording was made on."""
    ref = session.get("anatomy") or {}
    want = ref.get("sha256")
    if not want:
        return
    got = anatomy_sha256(anatomy.vertices, anatomy.faces)
    if got != want:
        raise InputError(
            f"anatomy {ref.get('spec')!r} does not match the recording: mesh SHA-256 {got[:12]} "
            f"!= recorded {want[:12]} ({ref.get('n_faces')} faces recorded, "
            f"{len(anatomy.faces)} loaded); load it with the recorded spec/faces (a phantom "
            "rebuilt on another machine or with other library versions differs; recordings "
            f"that carry their mesh ({ANATOMY_FILE}) do not depend on that)")


def write_anatomy(directory: Path, anatomy: Any) -> str:
    """Write the exact mesh and its landmarks to `directory`/`ANATOMY_FILE` (temp file,
    fsync, os.replace: never half written); its path relative to `directory`."""
    arrays = {"vertices": anatomy.vertices, "faces": anatomy.faces,
              "cap_faces": anatomy.cap_faces, "name": np.str_(getattr(anatomy, "name", "")),
              "source": np.str_(getattr(anatomy, "source", "")),
              **{f"landmark:{k}": v for k, v in anatomy.landmarks.items()}}
    path = directory / ANATOMY_FILE
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(directory)
    return ANATOMY_FILE


def read_anatomy(path: Path):
    """The Anatomy `write_anatomy` wrote to `path`."""
    import zipfile

    from navigator.anatomy.model import Anatomy

    try:
        with np.load(path, allow_pickle=False) as z:
            marks = {k.split(":", 1)[1]: z[k] for k in z.files if k.startswith("landmark:")}
            return Anatomy(z["vertices"], z["faces"], marks, z["cap_faces"], str(z["name"]),
                           str(z["source"]))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise InputError(f"{path}: not a readable recorded anatomy ({err}); delete it to "
                         "reload the anatomy from the session's spec instead") from None


def recorded_anatomy(session: dict, directory: str | Path | None = None):
    """The anatomy a recording was made on: its own copy (`ANATOMY_FILE`, named in the
    session's anatomy entry) when `directory` holds one, else reloaded from the session's
    reference (spec, faces); either way checked against the recorded hash."""
    from navigator.anatomy import load

    ref = session["anatomy"]
    copy = Path(directory) / ref["file"] if directory is not None and ref.get("file") else None
    if copy is not None and copy.exists():
        anatomy = read_anatomy(copy)
    else:
        anatomy = load(ref.get("spec") or ref.get("name"), faces=ref.get("faces"))
    check_anatomy(session, anatomy)
    return anatomy


# ----------------------------------------------------------------------------- frames I/O
def frame_relpath(index: int, plane: str = "a") -> str:
    return f"{PLANES[plane][0]}/{index:06d}.png"


def encode_png(image: np.ndarray, compression: int = 1) -> bytes:
    """Lossless PNG bytes of a uint8/uint16 grey (H,W) or BGR (H,W,3) image."""
    import cv2

    img = np.asarray(image)
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"frames must be uint8 or uint16 to record losslessly, got {img.dtype}")
    # zlib level 1 with the RLE strategy: measured fastest and smallest on noisy fluoroscopy
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, int(compression),
                                         cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE])
    if not ok:
        raise InputError(f"could not PNG-encode a frame of shape {img.shape}")
    return buf.tobytes()


def read_image(path: str | Path) -> np.ndarray:
    """A frame file as stored (8/16 bit kept, grey stays 2-D)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: not a readable image (truncated or not PNG/TIFF)")
    return img


def _write_bytes_atomic(path: Path, data: bytes, fsync: bool) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        if fsync:
            fh.flush()
            os.fsync(fh.fileno())
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- events
def frame_event(index: int, t: float, *, frame: str | None = None, detection: Any = None,
                tracker: dict | None = None, plan_id: int = 0, node_index: int | None = None,
                robot: dict | None = None, command: dict | None = None,
                latency_ms: dict | None = None, truth: dict | None = None, **extra: Any) -> dict:
    """The per-frame event line (what `navigator analyze` and replay read).

    index: frame index; t: frame timestamp (s, the source's clock); frame: relpath returned
    by write_frame; detection: WireDetection (its to_dict()) or {"found", "tip_px" [u, v],
    "centerline_px" [[u, v], ...]}; tracker: {"state", "tip_px", "tip_mm" [x,y,z],
    "cov_mm2" 3x3}; plan_id: which plan is in force (0: the session's); node_index: the plan
    node the tip should be at in this frame (k after the step to node k was commanded);
    robot: {"state", "axes": AXES}; command: {"move_id", "axes": AXES}; latency_ms:
    {stage: ms}; truth (twin only): {"guidewire" (N,3) mm, "guidewire_tip" (3,),
    "catheter" (M,3), "catheter_tip" (3,), "tip_px" (2,), "centerline_px" (K,2)}.
    """
    if detection is not None and not isinstance(detection, dict) and hasattr(detection, "to_dict"):
        detection = detection.to_dict()
    ev = {"kind": "frame", "index": int(index), "t": float(t), "frame": frame,
          "detection": detection, "tracker": tracker, "plan_id": int(plan_id),
          "node_index": node_index, "robot": robot, "command": command,
          "latency_ms": latency_ms, "truth": truth}
    ev.update(extra)
    return {k: v for k, v in ev.items() if v is not None}


# ----------------------------------------------------------------------------- writer
class RecordingWriter:
    """Writes a recording directory incrementally; see the module docstring for the layout.

    `write_frame` queues the PNG encode to a background thread (PNG of 1024x1024 costs
    ~50 ms) when `background` is true, so the loop only pays a copy; `close()` drains it.
    `fsync`: "frame" (default: events + frames fsync'ed by the writer thread after each
    frame), "line" (each event line fsync'ed; ~4 ms per line here) or "none". `anatomy`:
    the mesh to keep with the recording (`write_anatomy`), before session.json is written.
    """

    def __init__(self, directory: str | Path, session: dict | None = None, *,
                 anatomy: Any = None, background: bool = True, fsync: str = "frame",
                 png_compression: int = 1, max_queue: int = 64,
                 overwrite: bool = False) -> None:
        if fsync not in ("frame", "line", "none"):
            raise ValueError(f"fsync must be 'frame', 'line' or 'none', not {fsync!r}")
        self.dir = Path(directory)
        if self.dir.exists() and any(self.dir.iterdir()) and not overwrite:
            if (self.dir / SESSION_FILE).exists() or (self.dir / EVENTS_FILE).exists():
                raise InputError(f"{self.dir} already holds a recording; choose a new "
                                 "directory (recordings are never overwritten)")
        (self.dir / FRAMES_DIR).mkdir(parents=True, exist_ok=True)
        self._fsync = fsync
        self._png_compression = png_compression
        self._lock = threading.Lock()
        self._seq = 0
        self._n_frames = 0
        self._closed = False
        self._error: BaseException | None = None
        self.session: dict = {"format": FORMAT, "version": VERSION,
                              "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        self.session.update(jsonable(session or {}))
        if anatomy is not None:  # session["anatomy"] (anatomy_reference) learns where it is
            self.session.setdefault("anatomy", {})["file"] = write_anatomy(self.dir, anatomy)
        write_json_atomic(self.dir / SESSION_FILE, self.session)
        self._events = open(self.dir / EVENTS_FILE, "a", encoding="utf-8")
        self._indexes = {"a": open(self.dir / FRAMES_INDEX, "a", encoding="utf-8")}
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        if background:
            self._queue = queue.Queue(maxsize=max_queue)
            self._thread = threading.Thread(target=self._run, name="recording-writer", daemon=True)
            self._thread.start()

    # -- frames
    def write_frame(self, index: int, timestamp: float, image: np.ndarray,
                    meta: dict | None = None, plane: str = "a") -> str:
        """Record one lossless frame of imaging plane `plane` ("a": the main one, "b": a
        biplane's second); returns its path relative to the recording."""
        self._check()
        img = np.asarray(image)
        if img.dtype not in (np.uint8, np.uint16):
            raise InputError(f"frame {index}: dtype {img.dtype}; recordings store uint8/uint16")
        if plane not in self._indexes:
            (self.dir / PLANES[plane][0]).mkdir(exist_ok=True)
            self._indexes[plane] = open(self.dir / PLANES[plane][1], "a", encoding="utf-8")
        rel = frame_relpath(int(index), plane)
        job = (int(index), float(timestamp), np.array(img, copy=True), rel, meta, plane)
        if self._queue is not None:
            self._queue.put(job)  # blocks when full: lossless beats dropping frames
        else:
            self._write_job(job)
        return rel

    def _write_job(self, job: tuple) -> None:
        index, ts, img, rel, meta, plane = job
        data = encode_png(img, self._png_compression)
        sync = self._fsync != "none"
        _write_bytes_atomic(self.dir / rel, data, fsync=sync)
        entry = {"index": index, "t": ts, "path": rel, "shape": list(img.shape),
                 "dtype": str(img.dtype)}
        if meta:
            entry["meta"] = meta
        with self._lock:
            index_file = self._indexes[plane]
            index_file.write(_dumps(entry) + "\n")
            index_file.flush()
            if plane == "a":
                self._n_frames += 1
            if sync:
                os.fsync(index_file.fileno())
                os.fsync(self._events.fileno())

    def _run(self) -> None:
        assert self._queue is not None
        while True:
            job = self._queue.get()
            try:
                if job is None:
                    return
                if self._error is None:
                    self._write_job(job)
            except BaseException as err:  # reported on the next call
                self._error = err
            finally:
                self._queue.task_done()

    # -- events and session
    def append_event(self, event: dict) -> None:
        """Append one event line (adds "seq" and "wall_time" when absent); flushed at once."""
        self._check()
        obj = dict(event)
        with self._lock:
            obj.setdefault("seq", self._seq)
            self._seq += 1
            obj.setdefault("wall_time", time.time())
            line = _dumps(obj)
            if "\n" in line:  # cannot happen with json.dumps, but a torn-line reader relies on it
                raise ValueError("event serialises to more than one line")
            self._events.write(line + "\n")
            self._events.flush()
            if self._fsync == "line":
                os.fsync(self._events.fileno())

    def update_session(self, changes: dict) -> None:
        """Merge `changes` (top-level keys) into session.json and rewrite it atomically."""
        self._check()
        with self._lock:
            self.session.update(jsonable(changes))
            write_json_atomic(self.dir / SESSION_FILE, self.session)

    def flush(self) -> None:
        """Wait until every queued frame is on disk."""
        if self._queue is not None:
            self._queue.join()
        self._check()

    @property
    def rrd_path(self) -> Path:
        return self.dir / RRD_FILE

    @property
    def n_frames_written(self) -> int:
        return self._n_frames

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._queue is not None and self._thread is not None:
            self._queue.put(None)
            self._thread.join()
        with self._lock:
            for fh in (self._events, *self._indexes.values()):
                fh.flush()
                if self._fsync != "none":
                    os.fsync(fh.fileno())
                fh.close()
        for plane in self._indexes:
            _fsync_dir(self.dir / PLANES[plane][0])
        if self._error is not None:
            raise InputError(f"recording {self.dir}: a frame could not be written: {self._error}")

    def _check(self) -> None:
        if self._closed:
            raise RuntimeError(f"recording {self.dir} is closed")
        if self._error is not None:
            raise InputError(f"recording {self.dir}: a frame could not be written "
                             f"({self._error}); check free space and permissions")

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ----------------------------------------------------------------------------- reader
@dataclasses.dataclass(frozen=True)
class FrameEntry:
    """One frame of a recording on disk: index, timestamp (s) and absolute path."""

    index: int
    timestamp: float
    path: Path


_DIGITS = re.compile(r"(\d+)")


def _natural_key(p: Path) -> tuple:
    return tuple(int(s) if s.isdigit() else s for s in _DIGITS.split(p.name))


class Recording:
    """Read a recording (or a user-assembled folder of frames + session.json)."""

    def __init__(self, directory: Path, session: dict, events: list[dict],
                 frame_entries: list[FrameEntry]) -> None:
        self.dir = directory
        self.session = session
        self._events = events
        self._frames = frame_entries

    @classmethod
    def open(cls, directory: str | Path) -> "Recording":
        d = Path(directory)
        if not d.is_dir():
            raise InputError(f"{d}: not a directory; a recording is a folder with session.json")
        sp = d / SESSION_FILE
        if not sp.exists():
            raise InputError(f"{d}: no {SESSION_FILE}; a recording needs one with the plan "
                             "('plan': {'nodes': [...]}) and 'calibration' / 'registration'")
        try:
            session = json.loads(sp.read_text(encoding="utf-8"))
        except json.JSONDecodeError as err:
            raise InputError(f"{sp}: line {err.lineno}: not valid JSON ({err.msg})") from None
        if not isinstance(session, dict):
            raise InputError(f"{sp}: must hold one JSON object")
        events = read_jsonl(d / EVENTS_FILE)
        return cls(d, session, events, _frame_entries(d, session, events))

    @property
    def name(self) -> str:
        return self.dir.name

    def events(self, kind: str | None = None) -> list[dict]:
        """All events (or those of one "kind"), in file order."""
        if kind is None:
            return list(self._events)
        return [e for e in self._events if e.get("kind", e.get("type")) == kind]

    def frame_events(self) -> dict[int, dict]:
        """index -> the "frame" event of that frame (the last one if repeated)."""
        return {int(e["index"]): e for e in self._events
                if e.get("kind", e.get("type")) == "frame" and "index" in e}

    @property
    def frame_entries(self) -> list[FrameEntry]:
        return list(self._frames)

    def plane_b_frames(self) -> dict[int, FrameEntry]:
        """A biplane's second plane: its frame index -> the frame recorded at a look."""
        entries = _indexed_entries(self.dir, "b", read_jsonl(self.dir / FRAMES_B_INDEX), {})
        return {fe.index: fe for fe in entries}

    def __len__(self) -> int:
        return len(self._frames)

    def frames(self) -> Iterator[tuple[int, float, np.ndarray]]:
        """(index, timestamp s, image) per readable frame; unreadable files are skipped."""
        for fe in self._frames:
            try:
                img = read_image(fe.path)
            except InputError as err:
                warnings.warn(f"skipped frame {fe.index}: {err}", stacklevel=2)
                continue
            yield fe.index, fe.timestamp, img

    def source(self, realtime: bool = False) -> "RecordingSource":
        return RecordingSource(self, realtime=realtime)


def _frame_entries(d: Path, session: dict, events: list[dict]) -> list[FrameEntry]:
    """Frames from frames.jsonl; else the image files sorted by name (user folders)."""
    index = read_jsonl(d / FRAMES_INDEX)
    if index:
        times = {int(e["index"]): float(e["t"]) for e in events
                 if e.get("kind", e.get("type")) == "frame" and "index" in e and "t" in e}
        return _indexed_entries(d, "a", index, times)
    folder = d / FRAMES_DIR if (d / FRAMES_DIR).is_dir() else d
    files = sorted((p for p in folder.iterdir()
                    if p.suffix.lower() in FRAME_SUFFIXES and not p.name.startswith(".")),
                   key=_natural_key)
    # timestamps: from frame events naming the file, else index / fps
    by_path = {str(e.get("frame")): e for e in events
               if e.get("kind", e.get("type")) == "frame" and e.get("frame")}
    fps = (session.get("frames") or {}).get("fps") or (session.get("configuration") or {}).get("fps")
    out = []
    for i, p in enumerate(files):
        rel = str(p.relative_to(d))
        ev = by_path.get(rel)
        if ev is not None and "t" in ev:
            idx, ts = int(ev.get("index", i)), float(ev["t"])
        else:
            idx, ts = i, (i / float(fps) if fps else float(i))
        out.append(FrameEntry(idx, ts, p))
    return out


def _indexed_entries(d: Path, plane: str, index: list[dict],
                     times: dict[int, float]) -> list[FrameEntry]:
    """The frames of `plane` (PLANES) listed in `index` (its index file's lines), plus any
    PNG renamed into place just before a crash whose index line never got written (its
    time from `times`, index -> s, else NaN); sorted by index."""
    folder = PLANES[plane][0]
    seen: dict[int, FrameEntry] = {}
    for e in index:
        p = d / e["path"]
        if p.exists():
            seen[int(e["index"])] = FrameEntry(int(e["index"]), float(e.get("t", 0.0)), p)
    for p in (d / folder).glob("[0-9]*.png"):
        if p.stem.isdigit() and int(p.stem) not in seen:
            k = int(p.stem)
            seen[k] = FrameEntry(k, times.get(k, float("nan")), p)
    return [seen[k] for k in sorted(seen)]


# ----------------------------------------------------------------------------- frame source
def _frame_types() -> tuple[Any, Any]:
    try:
        from navigator.imaging.sources import Frame, SourceEvent  # type: ignore

        return Frame, SourceEvent
    except Exception:  # the imaging stage is not there: same fields, local types
        return _Frame, _SourceEvent


@dataclasses.dataclass(frozen=True)
class _Frame:
    timestamp: float
    image: np.ndarray
    meta: dict


@dataclasses.dataclass(frozen=True)
class _SourceEvent:
    timestamp: float
    kind: str
    message: str


class RecordingSource:
    """A frame source over a recording's frames: `read()` -> Frame | SourceEvent("end").

    Frame.meta carries {"index", "path", "recording", "event"} ("event": the recorded frame
    event or None). With `realtime`, read() sleeps to reproduce the recorded frame spacing.
    """

    def __init__(self, recording: Recording | str | Path, realtime: bool = False) -> None:
        self.recording = recording if isinstance(recording, Recording) else Recording.open(recording)
        self.realtime = realtime
        self._it = iter(self.recording.frame_entries)
        self._events = self.recording.frame_events()
        self._t0_wall: float | None = None
        self._t0_rec: float | None = None
        self._last_t = 0.0
        self._Frame, self._SourceEvent = _frame_types()

    def read(self, timeout_s: float = 1.0) -> Any:
        for fe in self._it:
            try:
                img = read_image(fe.path)
            except InputError as err:
                return self._SourceEvent(fe.timestamp, "corrupt", str(err))
            if self.realtime:
                if self._t0_wall is None:
                    self._t0_wall, self._t0_rec = time.monotonic(), fe.timestamp
                wait = (fe.timestamp - self._t0_rec) - (time.monotonic() - self._t0_wall)
                if wait > 0:
                    time.sleep(wait)
            self._last_t = fe.timestamp
            meta = {"index": fe.index, "path": str(fe.path.relative_to(self.recording.dir)),
                    "recording": str(self.recording.dir), "event": self._events.get(fe.index)}
            return self._Frame(fe.timestamp, img, meta)
        return self._SourceEvent(self._last_t, "end", f"end of recording {self.recording.dir}")

    def close(self) -> None:
        self._it = iter(())

    def __enter__(self) -> "RecordingSource":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def open_recording_source(directory: str | Path, realtime: bool = False) -> RecordingSource:
    """The frame source of a recording directory (for `--source recording:DIR` / replay)."""
    return RecordingSource(directory, realtime=realtime)
