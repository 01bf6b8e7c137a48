"""The loop's eyes: frame -> segment wire -> track the tip (2D Kalman) -> back-project (3D).

`Perception.observe(after)` returns the loop's `Observation` from the first frame that
arrived after a motion ended, and hands every frame and its results to `on_frame` (the
recording and the rerun log).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from navigator.loop import Observation


@dataclass(frozen=True)
class PerceptionSettings:
    """Tracker and back-projection tuning (px, s)."""

    meas_std_px: float = 1.5
    accel_std_px: float = 400.0
    lost_after_s: float = 1.0
    read_timeout_s: float = 1.0
    max_stale_frames: int = 30
    motion_std_px: float = 60.0   # tip jump expected across one commanded motion (~12 mm;
                                  # the gate then passes jumps up to ~45 mm, a whole move)
    tool_end_std_mm: float = 4.0  # only the catheter seen: its distal end stands for the tip
                                  # (a wire out of it but unseen is curled or foreshortened
                                  # there), this uncertain; None: the tip is not seen
    tool_end_gate_mm: float = 12.0  # ... if within this of the tracker's prediction


class Perception:
    """Wraps a frame source with segmentation, tip tracking and back-projection.

    carm: the C-arm model; registration: anatomy -> C-arm world; anatomy: for the wall
    crossings of the back-projected ray; on_frame(frame, detection, track, tip_mm, timings).
    The first frame after a new `after` (a motion ended) is marked frame.meta["after_motion"]
    and the tracker expects a jump there (`TipTracker.maneuver`); motion_of(frame) -> bool
    overrides that inference (replay reads the recorded mark).
    """

    def __init__(self, source, carm, registration, anatomy, *,
                 settings: PerceptionSettings = PerceptionSettings(),
                 on_frame: Callable | None = None, clock: Callable[[], float] = time.monotonic,
                 motion_of: Callable | None = None):
        from navigator.registration import WallRayCaster
        from navigator.tracking import TipTracker

        self.source, self.carm, self.registration = source, carm, registration
        self.settings, self.on_frame, self.clock = settings, on_frame, clock
        self.mm_per_px = float(carm.mm_per_px_at_isocentre)
        self.caster = WallRayCaster(anatomy)
        self.tracker = TipTracker(dim=2, meas_std=settings.meas_std_px,
                                  accel_std=settings.accel_std_px,
                                  lost_after_s=settings.lost_after_s)
        self.last_tip_mm: np.ndarray | None = None
        self.frames = 0
        self.motion_of = motion_of
        self.live = getattr(source, "live", True)  # file frames arrive when they are read
        self._after = -float("inf")
        self.plane_b: SecondView | None = None  # a biplane's second plane: every tip found
                                                # is triangulated (else back-projected)

    def _read(self, after: float):
        """The next frame that arrived after `after` (a file source: its next frame), or a
        SourceEvent."""
        from navigator.imaging.sources import SourceEvent

        for _ in range(self.settings.max_stale_frames):
            item = self.source.read(timeout_s=self.settings.read_timeout_s)
            if isinstance(item, SourceEvent) or not self.live or item.timestamp >= after:
                return item
        return item

    def observe(self, after: float) -> Observation:
        from navigator.imaging.segment import AT_BORDER, FOLDED, segment_wire
        from navigator.imaging.sources import SourceEvent
        from navigator.registration import back_project

        item = self._read(after)
        if isinstance(item, SourceEvent):
            return Observation(self.clock(), False, event=item.kind,
                               meta={"message": item.message})
        frame = item
        frame_b = self.plane_b.source.read() if self.plane_b is not None else None
        read_at = time.monotonic()
        arrival = float(frame.meta.get("arrival", frame.timestamp if self.live else read_at))
        moved = after > self._after if self.motion_of is None else bool(self.motion_of(frame))
        self._after = max(self._after, after)
        frame.meta["after_motion"] = moved
        t0 = time.perf_counter()
        if moved:
            self.tracker.maneuver(self.settings.motion_std_px)
        pred_px = None
        if self.tracker.status in ("tracking", "coasting"):
            pred_px, _ = self.tracker.predict(frame.timestamp)
        det = segment_wire(frame.image, self.mm_per_px, prior_tip_px=pred_px)
        t1 = time.perf_counter()
        z, std = (det.tip_px, None) if det.found else self._tool_end(det, pred_px)
        track = self.tracker.update(frame.timestamp, z, std)
        t2 = time.perf_counter()
        found = bool(z is not None and track.accepted)
        tip_px = np.asarray(z, float) if found else None
        tip_mm = None
        if found:
            tip_mm = back_project(tip_px, self.carm, self.registration,
                                  prediction_mm=self.last_tip_mm, caster=self.caster)
            if not np.all(np.isfinite(tip_mm)):
                tip_mm = None
            else:
                if frame_b is not None:
                    seen = self.plane_b.judge(frame_b, tip_px, tip_mm)
                    tip_mm = seen["tip_mm"] if seen["found"] else tip_mm
                self.last_tip_mm = tip_mm
        t3 = time.perf_counter()
        timings = {"segment_ms": (t1 - t0) * 1e3, "track_ms": (t2 - t1) * 1e3,
                   "backproject_ms": (t3 - t2) * 1e3, "perception_ms": (t3 - t0) * 1e3}
        index = int(frame.meta.get("index", self.frames))
        self.frames += 1
        if self.on_frame is not None:
            self.on_frame(frame, det, track, tip_mm, timings)
        return Observation(frame.timestamp, found, tip_px, tip_mm, index, arrival,
                           meta={"timings": timings, "track": track.status,
                                 "reason": det.reason, "at_border": det.reason.startswith(AT_BORDER),
                                 "folded": det.reason.startswith(FOLDED),
                                 "catheter_tip_px": det.catheter_tip_px,
                                 "tip_direction": det.tip_direction if det.found else None,
                                 "tip_from": None if not found else
                                 ("wire" if det.found else "catheter_end")})

    def _tool_end(self, det, pred_px) -> tuple[np.ndarray | None, float | None]:
        """(z (2,) px, std px) when only the catheter was seen and a track predicts the tip:
        the tool path's end nearest the prediction, if within tool_end_gate_mm of it; else
        (None, None)."""
        from navigator.imaging.segment import CATHETER_ONLY

        std_mm = self.settings.tool_end_std_mm
        tool = det.tool_px
        if (std_mm is None or pred_px is None or not det.reason.startswith(CATHETER_ONLY)
                or tool is None or len(tool) < 2):
            return None, None
        ends = np.asarray(tool, float)[[0, -1]]
        gap = np.linalg.norm(ends - np.asarray(pred_px, float), axis=1)
        if gap.min() * self.mm_per_px > self.settings.tool_end_gate_mm:
            return None, None
        return ends[int(np.argmin(gap))], std_mm / self.mm_per_px


MAX_RAY_GAP_MM = 3.0  # the two planes' rays of one tip pass closer than this (registration
                      # error, segmentation): further apart, the planes see different points


MAX_SYNC_READS = 1000  # frames of the second plane read to catch up with the main plane's


class SecondView:
    """A biplane's second plane: the tip seen there and triangulated with the main plane.

    source: the second plane's FrameSource; carm_a / carm_b: the main / second plane's
    calibration; registration: anatomy -> C-arm world, shared by both planes (one rig).
    session: what a recording keeps of the plane (its maker fills it in); on_frame(frame,
    detection): called with every frame judged (a recording keeps it)."""

    def __init__(self, source, carm_a, carm_b, registration,
                 max_gap_mm: float = MAX_RAY_GAP_MM):
        self.source, self.carm_a, self.carm_b = source, carm_a, carm_b
        self.registration, self.max_gap_mm = registration, max_gap_mm
        self.session: dict = {}
        self.on_frame: Callable | None = None

    def look(self, tip_px, tip_mm=None, at: float = -math.inf, tip_direction=None) -> dict:
        """The tip seen at `tip_px` (2,) px in the main plane (back-projected to `tip_mm`
        (3,) mm, the second plane's prior), triangulated with the second plane's next
        frame no older than `at` (s: the main plane's frame time; the planes' sources on
        one clock, or files recorded together): {"found", "reason", "tip_mm" (3,) anatomy
        mm, "tip_px_b" (2,) px, "gap_mm", "frame_index", "truth"}, and with the main
        plane's image direction of the tip `tip_direction` (2,), "tip_direction" (3,)
        anatomy unit (None where the two planes do not fix it)."""
        from navigator.imaging.sources import SourceEvent

        item = self.source.read()
        for _ in range(MAX_SYNC_READS):
            if isinstance(item, SourceEvent) or item.timestamp >= at:
                break
            item = self.source.read()
        else:
            return {"found": False, "reason": f"second plane: {MAX_SYNC_READS} frames read, "
                                              f"all older than the main plane's ({at:.3f} s)"}
        return self.judge(item, tip_px, tip_mm, tip_direction)

    def judge(self, item, tip_px, tip_mm=None, tip_direction=None) -> dict:
        """`look` on a frame (or SourceEvent) of the second plane read already."""
        from navigator.imaging.segment import segment_wire
        from navigator.imaging.sources import SourceEvent
        from navigator.registration import triangulate, triangulate_direction

        if isinstance(item, SourceEvent):
            return {"found": False, "reason": f"second plane: {item.kind} {item.message}"}
        prior = (None if tip_mm is None else
                 self.registration.project(self.carm_b, np.asarray(tip_mm, float)[None])[0])
        det = segment_wire(item.image, float(self.carm_b.mm_per_px_at_isocentre),
                           prior_tip_px=prior)
        if self.on_frame is not None:
            self.on_frame(item, det)
        out = {"found": False, "frame_index": int(item.meta.get("index", -1)),
               "truth": item.meta.get("truth")}
        if not det.found:
            return {**out, "reason": f"second plane: no wire ({det.reason})"}
        p, gap = triangulate(tip_px, self.carm_a, det.tip_px, self.carm_b, self.registration)
        out.update(tip_px_b=np.asarray(det.tip_px, float), gap_mm=gap)
        if not gap <= self.max_gap_mm:
            return {**out, "reason": f"the planes' rays pass {gap:.1f} mm apart (limit "
                                     f"{self.max_gap_mm:g} mm): they see different points"}
        u = (None if tip_direction is None else
             triangulate_direction(tip_px, tip_direction, self.carm_a, det.tip_px,
                                   det.tip_direction, self.carm_b, self.registration))
        u = u if u is not None and np.all(np.isfinite(u)) else None
        return {**out, "found": True, "reason": "", "tip_mm": p, "tip_direction": u}
