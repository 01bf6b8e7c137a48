"""The paper's tracking error (Sec. V, Fig. results b) on recordings, plus true 3D errors.

Definition used here (the paper's "Euclidean distance in the image plane between each
projected target node and the actual physical guidewire position", made precise):

- Target nodes: the plan's contact nodes except the start node, projected to the image
  through the recorded calibration and registration: p_i (px).
- The frame of node i, f_i ("step" mode): the LAST frame event with `node_index == i` (and
  the same `plan_id`), i.e. the wire as it stood when the loop moved on from node i, after
  any correction. Recordings without `node_index` ("nearest" mode, e.g. user folders) use
  the frame whose observed wire comes nearest to p_i (a lower bound).
- The observed wire in a frame: the segmented centerline polyline (px) plus the detected
  tip. The error is the distance from p_i to the nearest point of that polyline (segments
  included), times mm per px at the isocentre: a wire that went through the node and on
  scores its cross-track distance; a wire that stopped short scores the distance to its tip.
- Also per node: `nearest_error_mm`, the same distance to the wire of whichever frame of the
  same plan came nearest p_i: the paper's definition read at its most lenient (a wire that
  passed the node at any time scores how close it came), a lower bound of `error_mm` for
  the nodes that have one (the same in "nearest" mode).
- Also per node: `tip_error_mm` (p_i to the observed tip only), and with the twin's ground
  truth `true_error_3d_mm` (3D node to the true guidewire polyline, mm) and
  `true_error_2d_mm` (p_i to the true projected centerline). Per frame with truth:
  `tip_estimate_3d_mm` (tracker's 3D tip vs true tip) and `tip_detection_mm` (detected tip
  vs true tip in the image, mm at the isocentre).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from navigator.errors import InputError
from navigator.analysis.projection import Projector, projector_from_session

PAPER_MAX_ERROR_MM = 0.64  # Sec. V: maximum recorded tracking error on the phantoms


# ----------------------------------------------------------------------------- pure math
def tip_error_mm(pred_px: np.ndarray, true_px: np.ndarray, mm_per_px: float) -> float:
    """Image-plane distance between two points (px), in mm at the isocentre."""
    d = np.asarray(pred_px, dtype=np.float64) - np.asarray(true_px, dtype=np.float64)
    return float(np.linalg.norm(d) * mm_per_px)


def point_polyline_distance(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """(N,) distance from each of `points` (N,D) to the polyline (M,D) (segments included).

    M == 1 is a single point; M == 0 gives inf.
    """
    P = np.atleast_2d(np.asarray(points, dtype=np.float64))
    L = np.asarray(polyline, dtype=np.float64).reshape(-1, P.shape[1])
    if len(L) == 0:
        return np.full(len(P), np.inf)
    if len(L) == 1:
        return np.linalg.norm(P - L[0], axis=1)
    a, b = L[:-1], L[1:]                       # (S,D) segment ends
    ab = b - a
    den = np.einsum("sd,sd->s", ab, ab)
    den = np.where(den > 0, den, 1.0)
    ap = P[:, None, :] - a[None, :, :]          # (N,S,D)
    u = np.clip(np.einsum("nsd,sd->ns", ap, ab) / den, 0.0, 1.0)
    closest = a[None] + u[..., None] * ab[None]
    return np.linalg.norm(P[:, None, :] - closest, axis=2).min(axis=1)


def wire_points(centerline_px: Any, tip_px: Any = None) -> tuple | None:
    """The observed wire: (centerline (M,2) px or None, tip (2,) px or None); None if empty.

    Kept apart (not one polyline) because a centerline's order (base->tip or tip->base)
    is not guaranteed, and appending the tip to the wrong end would add a false chord.
    """
    cl = None
    if centerline_px is not None and len(centerline_px):
        cl = np.asarray(centerline_px, dtype=np.float64).reshape(-1, 2)
    tip = None
    if tip_px is not None and len(tip_px):
        tip = np.asarray(tip_px, dtype=np.float64).reshape(2)
    return None if cl is None and tip is None else (cl, tip)


def _wire_distances(nodes: np.ndarray, wire: Any) -> np.ndarray:
    """(N,) px distance from nodes (N,2) to a wire: a polyline (M,2) or (centerline, tip)."""
    nodes = np.atleast_2d(np.asarray(nodes, dtype=np.float64))
    if wire is None:
        return np.full(len(nodes), np.nan)
    d = np.full(len(nodes), np.inf)
    cl, tip = wire if isinstance(wire, tuple) else (wire, None)
    if cl is not None and len(cl):
        d = point_polyline_distance(nodes, cl)
    if tip is not None:
        d = np.minimum(d, np.linalg.norm(nodes - tip, axis=1))
    return np.where(np.isfinite(d), d, np.nan)


def _wire_distance(node: np.ndarray, wire: Any) -> float:
    """px distance from a node (2,) to a wire (`_wire_distances`)."""
    return float(_wire_distances(node, wire)[0])


def nearest_over_frames(nodes_px: np.ndarray, wires: Sequence[Any]) -> np.ndarray:
    """(N,) px: each node's (N,2) distance to the nearest of `wires` (NaN: none seen)."""
    nodes = np.atleast_2d(np.asarray(nodes_px, dtype=np.float64))
    d = [_wire_distances(nodes, w) for w in wires if w is not None]
    return np.fmin.reduce(np.asarray(d), axis=0) if d else np.full(len(nodes), np.nan)


def node_tracking_errors(nodes_px: np.ndarray, wire_px_per_frame: Sequence[np.ndarray | None],
                         mm_per_px: float, node_frames: Sequence[int] | None = None) -> np.ndarray:
    """(N,) mm: distance from each projected node (N,2 px) to the observed wire.

    `wire_px_per_frame[f]`: the wire in frame f: its centerline polyline (M,2) px (tip
    included), or a (centerline, tip) pair from `wire_points`; None: not seen.
    `node_frames[i]`: the frame of node i (-1: none -> NaN); None: nearest frame per node.
    """
    if node_frames is None:
        return nearest_over_frames(nodes_px, wire_px_per_frame) * mm_per_px
    nodes = np.atleast_2d(np.asarray(nodes_px, dtype=np.float64))
    out = np.full(len(nodes), np.nan)
    for i, p in enumerate(nodes):
        f = int(node_frames[i])
        if 0 <= f < len(wire_px_per_frame):
            out[i] = _wire_distance(p, wire_px_per_frame[f])
    return out * mm_per_px


def error_stats(errors: Sequence[float] | np.ndarray) -> dict:
    """{"n", "median", "p95", "max", "mean"} of the finite values (None when there are none)."""
    e = np.asarray(errors, dtype=np.float64)
    e = e[np.isfinite(e)]
    if len(e) == 0:
        return {"n": 0, "median": None, "p95": None, "max": None, "mean": None}
    return {"n": int(len(e)), "median": float(np.median(e)), "p95": float(np.percentile(e, 95)),
            "max": float(e.max()), "mean": float(e.mean())}


# ----------------------------------------------------------------------------- recordings
@dataclass
class NodeError:
    plan_id: int
    node: int
    primitive: str
    frame: int | None
    node_px: list[float]
    error_mm: float | None
    tip_error_mm: float | None = None
    true_error_3d_mm: float | None = None
    true_error_2d_mm: float | None = None
    nearest_error_mm: float | None = None


@dataclass
class RecordingAnalysis:
    name: str
    path: str
    anatomy: str
    target: str
    mode: str                         # "step" | "nearest"
    mm_per_px: float
    nodes: list[NodeError]
    tip_estimate_3d_mm: list[float] = field(default_factory=list)
    tip_detection_mm: list[float] = field(default_factory=list)
    n_frames: int = 0
    n_frames_seen: int = 0
    wires: dict = field(default_factory=dict, repr=False)  # frame -> observed wire (plots)

    def errors(self, key: str = "error_mm") -> np.ndarray:
        return np.array([np.nan if getattr(n, key) is None else getattr(n, key)
                         for n in self.nodes], dtype=np.float64)

    def summary(self) -> dict:
        return {
            "name": self.name, "path": self.path, "anatomy": self.anatomy, "target": self.target,
            "mode": self.mode, "mm_per_px": self.mm_per_px, "n_frames": self.n_frames,
            "n_frames_wire_seen": self.n_frames_seen,
            "tracking_error_mm": error_stats(self.errors()),
            "tracking_error_nearest_mm": error_stats(self.errors("nearest_error_mm")),
            "tip_error_mm": error_stats(self.errors("tip_error_mm")),
            "true_error_3d_mm": error_stats(self.errors("true_error_3d_mm")),
            "true_error_2d_mm": error_stats(self.errors("true_error_2d_mm")),
            "tip_estimate_3d_mm": error_stats(self.tip_estimate_3d_mm),
            "tip_detection_mm": error_stats(self.tip_detection_mm),
        }

    def to_dict(self) -> dict:
        d = self.summary()
        d["nodes"] = [n.__dict__ for n in self.nodes]
        return d


def event_kind(e: dict) -> str:
    """An event's kind ("kind", or "type" as the loop's sink writes it)."""
    return str(e.get("kind", e.get("type", "")))


@dataclass
class FrameSample:
    """What a recording says about one frame, merged from its "frame" and "decision" events."""

    index: int
    plan_id: int | None = None
    node_index: int | None = None
    wire: tuple | None = None          # (centerline (M,2) px | None, tip (2,) px | None)
    tip_px: np.ndarray | None = None
    tip_mm: np.ndarray | None = None   # the tracker's / back-projected 3D tip
    expected_px: np.ndarray | None = None
    truth: dict = field(default_factory=dict)


def _plans(rec: Any) -> dict[int, dict]:
    plans: dict[int, dict] = {}
    if rec.session.get("plan"):
        plans[int(rec.session.get("plan_id", 0))] = rec.session["plan"]
    for e in rec.events():
        if event_kind(e) == "plan" and e.get("plan"):
            plans[int(e.get("plan_id", len(plans)))] = e["plan"]
    return plans


def _plan_nodes(plan: dict, where: str) -> tuple[np.ndarray, list[str]]:
    nodes = plan.get("nodes")
    if not nodes:
        raise InputError(f"{where}: the plan has no 'nodes' (list of {{'point': [x,y,z], "
                         "'primitive': ...}}); a tracking error needs the planned nodes")
    try:
        pts = np.array([n["point"] if isinstance(n, dict) else n for n in nodes], dtype=np.float64)
    except (KeyError, ValueError, TypeError):
        raise InputError(f"{where}: plan.nodes must be [{{'point': [x, y, z]}}, ...] in mm") from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"{where}: plan.nodes points have shape {pts.shape}, expected (N, 3)")
    prims = [str(n.get("primitive", "")) if isinstance(n, dict) else "" for n in nodes]
    return pts, prims


def _vec(x: Any, n: int) -> np.ndarray | None:
    if x is None:
        return None
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    return a if a.shape == (n,) and np.isfinite(a).all() else None


def frame_samples(rec: Any) -> dict[int, FrameSample]:
    """index -> FrameSample from the events (see the module docstring and the README).

    "frame" events: {"index", "plan_id", "node_index", "detection": {"found", "tip_px",
    "centerline_px"}, "tracker": {"tip_mm"}, "truth": {...}}.
    "decision" events (the loop's sink): {"frame_index", "tip_px", "tip_mm", "expected_px",
    "decision": {"step": node index}, "plan_id"?}; without "plan_id" the plan is counted
    from the successful "replan" events before it.
    """
    out: dict[int, FrameSample] = {}
    replans = 0
    for e in rec.events():
        kind = event_kind(e)
        if kind == "replan" and e.get("success", True):
            replans += 1
            continue
        if kind == "frame" and "index" in e:
            s = out.setdefault(int(e["index"]), FrameSample(int(e["index"])))
            if e.get("plan_id") is not None:
                s.plan_id = int(e["plan_id"])
            if e.get("node_index") is not None:
                s.node_index = int(e["node_index"])
            det = e.get("detection")
            if det and det.get("found", True):
                s.wire = wire_points(det.get("centerline_px"), det.get("tip_px"))
                s.tip_px = _vec(det.get("tip_px"), 2)
            tr = e.get("tracker") or {}
            if tr.get("tip_mm") is not None:
                s.tip_mm = _vec(tr["tip_mm"], 3)
            if e.get("truth"):
                s.truth = e["truth"]
        elif kind == "decision" and e.get("frame_index") is not None and int(e["frame_index"]) >= 0:
            s = out.setdefault(int(e["frame_index"]), FrameSample(int(e["frame_index"])))
            dec = e.get("decision") or {}
            step = dec.get("step", e.get("node_index"))
            if step is not None and s.node_index is None:
                s.node_index = int(step)
            if s.plan_id is None:
                s.plan_id = int(e["plan_id"]) if e.get("plan_id") is not None else replans
            tip = _vec(e.get("tip_px"), 2)
            if s.wire is None and tip is not None:
                s.wire, s.tip_px = (None, tip), tip
            if s.tip_mm is None:
                s.tip_mm = _vec(e.get("tip_mm"), 3)
            if e.get("expected_px") is not None:
                s.expected_px = _vec(e["expected_px"], 2)
    return out


def _segment_frames(rec: Any, samples: dict[int, FrameSample], segment: Any = None,
                    mm_per_px: float | None = None) -> None:
    """Observed wires from the frames themselves (folders with no detections recorded)."""
    if segment is None:
        try:
            from navigator.imaging.segment import segment_wire as segment  # type: ignore
        except Exception as err:
            raise InputError(f"{rec.dir}: no detections in events.jsonl and the segmenter is "
                             f"unavailable ({err}); record detections or install the imaging "
                             "stage") from None
    for idx, _t, img in rec.frames():
        det = segment(img, mm_per_px)
        s = samples.setdefault(idx, FrameSample(idx))
        if getattr(det, "found", False):
            s.wire = wire_points(getattr(det, "centerline_px", None), getattr(det, "tip_px", None))
            s.tip_px = _vec(getattr(det, "tip_px", None), 2)


def analyze_recording(rec: Any, projector: Projector | None = None,
                      segment: Any = None) -> RecordingAnalysis:
    """The tracking error of one recording (see the module docstring for the definition).

    segment(image, mm_per_px) -> WireDetection-like: used on the frames when the events hold
    no detections (default navigator.imaging.segment.segment_wire).
    """
    where = str(rec.dir / "session.json")
    session = rec.session
    plans = _plans(rec)
    if not plans:
        raise InputError(f"{where}: no 'plan' (with 'nodes'); add the plan JSON to the session")
    plan_px = session.get("plan_px")
    if plan_px is not None and projector is None and session.get("calibration") is None:
        mpp = session.get("mm_per_px_at_isocentre")
        if mpp is None:
            raise InputError(f"{where}: 'plan_px' needs 'mm_per_px_at_isocentre' next to it")
        mm_per_px = float(mpp)
    else:
        projector = projector or projector_from_session(session)
        mm_per_px = float(projector.mm_per_px_at_isocentre)

    samples = frame_samples(rec)
    if not any(s.wire is not None for s in samples.values()):
        _segment_frames(rec, samples, segment, mm_per_px)
    frame_ids = sorted(samples)
    step_mode = any(s.node_index is not None for s in samples.values())

    nodes_out: list[NodeError] = []
    base_pid = min(plans)
    for pid in sorted(plans):
        pts, prims = _plan_nodes(plans[pid], where)
        if plan_px is not None and projector is None:
            px = np.asarray(plan_px, dtype=np.float64).reshape(-1, 2)
        else:
            px = projector.project(pts)
        keep = [i for i in range(len(pts)) if i > 0 and prims[i] != "start"]
        if step_mode:
            last: dict[int, int] = {}
            mine = [k for k in frame_ids
                    if (samples[k].plan_id if samples[k].plan_id is not None else base_pid) == pid]
            for k in mine:
                if samples[k].node_index is not None:
                    last[samples[k].node_index] = k
            keep = [i for i in keep if i in last]
            frames = [last[i] for i in keep]
            near = nearest_over_frames(px[keep], [samples[k].wire for k in mine]) * mm_per_px
        else:
            if pid != base_pid:
                continue
            frames = []
            for i in keep:
                d = [(_wire_distance(px[i], samples[k].wire), k) for k in frame_ids
                     if samples[k].wire is not None]
                d = [x for x in d if np.isfinite(x[0])]
                frames.append(min(d)[1] if d else -1)
        for j, (i, f) in enumerate(zip(keep, frames)):
            s = samples.get(f) if f >= 0 else None
            err = _wire_distance(px[i], s.wire if s else None) * mm_per_px
            ne = NodeError(pid, i, prims[i], f if f >= 0 else None, px[i].tolist(),
                           None if not np.isfinite(err) else float(err))
            nearest = near[j] if step_mode and np.isfinite(err) else err  # the same nodes
            ne.nearest_error_mm = float(nearest) if np.isfinite(nearest) else None
            if s is None:
                nodes_out.append(ne)
                continue
            if s.tip_px is not None:
                ne.tip_error_mm = tip_error_mm(px[i], s.tip_px, mm_per_px)
            truth = s.truth
            if truth.get("guidewire") is not None:
                gw = np.asarray(truth["guidewire"], dtype=np.float64).reshape(-1, 3)
                ne.true_error_3d_mm = float(point_polyline_distance(pts[i], gw)[0])
            elif truth.get("guidewire_tip") is not None:
                ne.true_error_3d_mm = float(np.linalg.norm(pts[i] - np.asarray(truth["guidewire_tip"])))
            if truth.get("centerline_px") is not None or truth.get("tip_px") is not None:
                tw = wire_points(truth.get("centerline_px"), truth.get("tip_px"))
                d2 = _wire_distance(px[i], tw)
                ne.true_error_2d_mm = float(d2 * mm_per_px) if np.isfinite(d2) else None
            nodes_out.append(ne)

    est3d, det2d = [], []
    for s in samples.values():
        truth = s.truth
        if truth.get("guidewire_tip") is not None and s.tip_mm is not None:
            est3d.append(float(np.linalg.norm(s.tip_mm - np.asarray(truth["guidewire_tip"], float))))
        if truth.get("tip_px") is not None and s.tip_px is not None:
            det2d.append(tip_error_mm(s.tip_px, truth["tip_px"], mm_per_px))

    if not nodes_out:
        warnings.warn(f"{rec.dir}: no plan node could be matched to a frame", stacklevel=2)
    anat = session.get("anatomy") or {}
    return RecordingAnalysis(
        name=rec.name, path=str(rec.dir),
        anatomy=str(anat.get("spec") or anat.get("name") or "") if isinstance(anat, dict) else str(anat),
        target=str(session.get("target") or (plans[base_pid].get("target") or "")),
        mode="step" if step_mode else "nearest", mm_per_px=mm_per_px, nodes=nodes_out,
        tip_estimate_3d_mm=est3d, tip_detection_mm=det2d,
        n_frames=max(len(rec), len(samples)),
        n_frames_seen=sum(s.wire is not None for s in samples.values()),
        wires={k: s.wire for k, s in samples.items()})


def pooled_summary(analyses: Sequence[RecordingAnalysis]) -> dict:
    """Stats over every node (and frame) of all recordings."""
    cat = lambda key: np.concatenate([a.errors(key) for a in analyses]) if analyses else []  # noqa: E731
    return {
        "recordings": len(analyses),
        "tracking_error_mm": error_stats(cat("error_mm")),
        "tracking_error_nearest_mm": error_stats(cat("nearest_error_mm")),
        "tip_error_mm": error_stats(cat("tip_error_mm")),
        "true_error_3d_mm": error_stats(cat("true_error_3d_mm")),
        "true_error_2d_mm": error_stats(cat("true_error_2d_mm")),
        "tip_estimate_3d_mm": error_stats([x for a in analyses for x in a.tip_estimate_3d_mm]),
        "tip_detection_mm": error_stats([x for a in analyses for x in a.tip_detection_mm]),
        "paper_max_error_mm": PAPER_MAX_ERROR_MM,
    }
