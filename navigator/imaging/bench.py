"""`navigator bench perception`: segmentation + tracking quality on rendered sequences.

Sequences: each phantom x target (LCCA, RCCA): the wire advanced from the descending aorta
over the arch into the target, catheter 20-40 mm behind its tip, rendered at every noise
level with and without the contrast roadmap; plus wire-free frames (wire retracted into the
catheter, or no tools) that must give "not found". Errors in px and in mm at the isocentre.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

AIMS = {"detection_rate": 0.99, "tip_median_mm": 0.2, "tip_p95_mm": 0.5, "false_detections": 0,
        "per_frame_ms": 10.0}
PAPER_MAX_TRACKING_ERROR_MM = 0.64   # the paper's reported maximum tracking error (Sec. V)
TOOLS = (  # (label, guidewire radius mm, catheter radius mm)
    ("0.014in/5F", 0.5 * 0.014 * 25.4, 0.5 * 5 / 3),
    ("0.035in/6F", 0.5 * 0.035 * 25.4, 0.5 * 6 / 3),
)


@dataclass
class _Acc:
    tip_px: list
    line_px: list
    visible: int = 0
    found: int = 0
    gross: int = 0
    free: int = 0
    false: int = 0
    track_px: list = None
    smooth_px: list = None

    @staticmethod
    def new() -> "_Acc":
        return _Acc([], [], track_px=[], smooth_px=[])


def polyline_distance(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(N,) distance (px) of each point to a (M, 2) polyline."""
    p = np.asarray(points, dtype=np.float64)[:, None, :]
    a, b = poly[:-1][None], poly[1:][None]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab ** 2).sum(-1), 1e-12), 0, 1)
    d = np.linalg.norm(a + t[..., None] * ab - p, axis=-1)
    return d.min(axis=1)


def _stats(v: list) -> dict:
    a = np.asarray(v, dtype=np.float64)
    if not len(a):
        return {"median": float("nan"), "p95": float("nan"), "max": float("nan"), "n": 0}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(a.max()),
            "n": int(len(a))}


def run_perception_bench(frames: int = 24, size: int = 1024, phantoms=("classic", "bovine", "vertebral"),
                         targets=("LCCA", "RCCA"), noises=("low", "medium", "high"), roadmaps=(False, True),
                         faces: int = 4000, seed: int = 0, speed_mm_s: float = 20.0, progress=None) -> dict:
    """Render, segment and track; return metrics grouped by condition and overall."""
    from navigator.anatomy.phantoms import build_phantom
    from navigator.imaging import scenes
    from navigator.imaging.carm import load_carm
    from navigator.imaging.render import FluoroRenderer
    from navigator.imaging.segment import segment_wire
    from navigator.tracking import TipTracker, rts_smooth_track

    import cv2

    cv2.setNumThreads(1)      # one core per frame, as budgeted
    base = load_carm()
    groups: dict[str, _Acc] = {}
    failures: list[dict] = []
    times = {"render": [], "segment": [], "track": [], "perception": [], "perception_cpu": [], "ridge": [],
             "label": [], "path": [], "refine": []}
    slow: list[tuple] = []      # (segment + track ms, frame, stage timings): where the p95 goes
    t_start = time.perf_counter()
    seq_i = 0
    mmpp = None
    for kind in phantoms:
        anat = build_phantom(kind, faces)
        carm = base.centred_on(scenes.view_points(anat))
        if size != carm.detector_px[0]:
            carm = carm.scaled(size / carm.detector_px[0])
        mmpp = carm.mm_per_px_at_isocentre
        t0 = time.perf_counter()
        rend = FluoroRenderer(anat, carm)
        rend.scene(False)
        rend.scene(True)
        times.setdefault("precompute_s", []).append(time.perf_counter() - t0)
        w, h = carm.detector_px
        for target in targets:
            path = scenes.phantom_wire_path(kind, target)
            inside = _inside(carm.project(path), w, h)
            first = int(np.argmax(inside)) if inside.any() else 0
            s_lo, s_hi = first + 15.0, len(path) - 4.0
            tool_label, r_wire, r_cath = TOOLS[seq_i % len(TOOLS)]
            seq_i += 1
            ins = np.linspace(s_lo, s_hi, frames)
            stamps = (ins - ins[0]) / speed_mm_s            # s: the wire advances at speed_mm_s
            gaps = 20.0 + 20.0 * (0.5 + 0.5 * np.sin(np.linspace(0, 3 * np.pi, frames)))
            rolls = np.linspace(0.0, 300.0, frames)
            poses = [scenes.tool_pose(path, s, gap_mm=g, roll_deg=r) for s, g, r in zip(ins, gaps, rolls)]
            n_free = max(2, frames // 4)
            free = [scenes.tool_pose(path, s, gap_mm=-5.0) if k % 2 == 0 else None
                    for k, s in enumerate(np.linspace(s_lo, s_hi, n_free))]
            for noise in noises:
                for roadmap in roadmaps:
                    key = f"{noise}{'+roadmap' if roadmap else ''}"
                    acc = groups.setdefault(key, _Acc.new())
                    tracker = TipTracker(dim=2, meas_std=0.7, accel_std=400.0, lost_after_s=0.5)
                    ts, dets, truths = [], [], []
                    for k, pose in enumerate(poses):
                        fseed = _seed(kind, target, noise, roadmap, k, seed)
                        t0 = time.perf_counter()
                        img, truth = rend.render(pose.guidewire, pose.catheter, r_wire, r_cath, roadmap=roadmap,
                                                 noise=noise, seed=fseed)
                        t1 = time.perf_counter()
                        c1 = time.process_time()
                        pr, _ = tracker.predict(stamps[k])
                        det = segment_wire(img, mmpp, prior_tip_px=pr)
                        t2 = time.perf_counter()
                        st = tracker.update(stamps[k], det.tip_px if det.found else None)
                        t3 = time.perf_counter()
                        times["perception_cpu"].append((time.process_time() - c1) * 1e3)
                        times["render"].append((t1 - t0) * 1e3)
                        times["segment"].append((t2 - t1) * 1e3)
                        times["track"].append((t3 - t2) * 1e3)
                        times["perception"].append((t3 - t1) * 1e3)
                        slow.append(((t3 - t1) * 1e3, f"{kind} {target} {noise}{'+roadmap' if roadmap else ''} #{k}",
                                     {st: round(float(v), 2) for st, v in det.timings_ms.items()}))
                        if len(slow) > 64:
                            slow = sorted(slow, key=lambda r: -r[0])[:8]
                        for stage in ("ridge", "label", "path", "refine"):
                            if stage in det.timings_ms:
                                times[stage].append(det.timings_ms[stage])
                        ts.append(stamps[k])
                        dets.append(det.tip_px if det.found else np.full(2, np.nan))
                        truths.append(truth.tip_px if truth.tip_visible else np.full(2, np.nan))
                        if not truth.tip_visible:
                            continue
                        acc.visible += 1
                        where = {"phantom": kind, "target": target, "condition": key, "frame": k,
                                 "insertion_mm": round(float(ins[k]), 1)}
                        if not det.found:
                            failures.append({**where, "kind": "miss", "reason": det.reason})
                            continue
                        acc.found += 1
                        err = float(np.linalg.norm(det.tip_px - truth.tip_px))
                        if err * mmpp > 2.0:
                            acc.gross += 1
                            failures.append({**where, "kind": "gross", "error_mm": round(err * mmpp, 2)})
                        acc.tip_px.append(err)
                        if st.status == "tracking" or st.status == "coasting":
                            acc.track_px.append(float(np.linalg.norm(st.position - truth.tip_px)))
                        if len(det.centerline_px) >= 2:
                            acc.line_px.append(float(polyline_distance(det.centerline_px,
                                                                       truth.centerline_px).mean()))
                    sm = rts_smooth_track(np.array(ts), np.array(dets), meas_std=0.7, accel_std=400.0,
                                          lost_after_s=0.5)
                    tr_arr = np.array(truths)
                    ok = np.isfinite(sm).all(1) & np.isfinite(tr_arr).all(1)
                    acc.smooth_px.extend(np.linalg.norm(sm[ok] - tr_arr[ok], axis=1).tolist())
                    for k, pose in enumerate(free):
                        fseed = _seed(kind, target, noise, roadmap, "free", k, seed)
                        gw = None if pose is None else pose.guidewire
                        ct = None if pose is None else pose.catheter
                        img, truth = rend.render(gw, ct, r_wire, r_cath, roadmap=roadmap, noise=noise, seed=fseed)
                        det = segment_wire(img, mmpp)
                        acc.free += 1
                        acc.false += int(det.found)
                        if det.found:
                            failures.append({"phantom": kind, "target": target, "condition": key, "frame": k,
                                             "kind": "false", "tools": pose is not None})
                    if progress is not None:
                        progress(f"{kind} {target} {key} {tool_label}: {acc.found}/{acc.visible} found")
    res = _summarise(groups, times, mmpp, size, frames, time.perf_counter() - t_start)
    res["failures"] = failures
    res["slowest_frames"] = [{"ms": round(ms, 2), "frame": where, "stages_ms": st}
                             for ms, where, st in sorted(slow, key=lambda r: -r[0])[:5]]
    return res


def _seed(*parts) -> int:
    """A stable per-frame seed (Python's hash() of strings changes between runs)."""
    import zlib

    return zlib.crc32(repr(parts).encode()) & 0x7FFFFFFF


def _inside(px: np.ndarray, w: int, h: int) -> np.ndarray:
    return (px[:, 0] >= 2) & (px[:, 0] <= w - 3) & (px[:, 1] >= 2) & (px[:, 1] <= h - 3)


def _summarise(groups: dict, times: dict, mmpp: float, size: int, frames: int, wall_s: float) -> dict:
    def block(acc: _Acc) -> dict:
        tip = _stats(acc.tip_px)
        return {
            "visible_frames": acc.visible, "detected": acc.found,
            "detection_rate": acc.found / acc.visible if acc.visible else float("nan"),
            "gross_errors_over_2mm": acc.gross,
            "tip_px": tip, "tip_mm": {k: (v * mmpp if k != "n" else v) for k, v in tip.items()},
            "tracked_tip_mm": {k: (v * mmpp if k != "n" else v) for k, v in _stats(acc.track_px).items()},
            "smoothed_tip_mm": {k: (v * mmpp if k != "n" else v) for k, v in _stats(acc.smooth_px).items()},
            "centerline_mm": {k: (v * mmpp if k != "n" else v) for k, v in _stats(acc.line_px).items()},
            "wire_free_frames": acc.free, "false_detections": acc.false,
        }

    total = _Acc.new()
    for acc in groups.values():
        total.tip_px += acc.tip_px
        total.line_px += acc.line_px
        total.track_px += acc.track_px
        total.smooth_px += acc.smooth_px
        for f in ("visible", "found", "gross", "free", "false"):
            setattr(total, f, getattr(total, f) + getattr(acc, f))
    tstats = {k: _stats(v) for k, v in times.items() if v}
    return {"size_px": size, "frames_per_sequence": frames, "mm_per_px_at_isocentre": mmpp,
            "groups": {k: block(v) for k, v in groups.items()}, "overall": block(total),
            "timing_ms": tstats, "wall_s": wall_s, "aims": AIMS,
            "paper_max_tracking_error_mm": PAPER_MAX_TRACKING_ERROR_MM}


def format_table(res: dict) -> str:
    """Plain-text table of the benchmark result, aims alongside."""
    lines = [f"perception benchmark: {res['size_px']} px frames, {res['frames_per_sequence']} frames per sequence, "
             f"{res['mm_per_px_at_isocentre']:.4f} mm/px at the isocentre",
             f"{'condition':<16}{'det.rate':>9}{'gross':>6}{'tip med':>8}{'p95':>7}{'max':>7}"
             f"{'track med':>10}{'smooth med':>11}{'line med':>9}{'false':>8}",
             f"{'':<16}{'':>9}{'':>6}{'mm':>8}{'mm':>7}{'mm':>7}{'mm':>10}{'mm':>11}{'mm':>9}{'':>8}"]
    rows = list(res["groups"].items()) + [("overall", res["overall"])]
    for name, b in rows:
        lines.append(f"{name:<16}{b['detection_rate']:>9.3f}{b['gross_errors_over_2mm']:>6d}"
                     f"{b['tip_mm']['median']:>8.3f}{b['tip_mm']['p95']:>7.3f}{b['tip_mm']['max']:>7.2f}"
                     f"{b['tracked_tip_mm']['median']:>10.3f}{b['smoothed_tip_mm']['median']:>11.3f}"
                     f"{b['centerline_mm']['median']:>9.3f}{b['false_detections']:>5d}/{b['wire_free_frames']:<3d}")
    a = res["aims"]
    lines.append(f"{'aim':<16}{a['detection_rate']:>9.2f}{'':>6}{a['tip_median_mm']:>8.2f}{a['tip_p95_mm']:>7.2f}"
                 f"{'':>7}{'':>10}{'':>11}{'':>9}{a['false_detections']:>5d}")
    lines.append(f"paper (Sec. V): max tracking error {res['paper_max_tracking_error_mm']} mm "
                 f"(ours, overall max tip error {res['overall']['tip_mm']['max']:.2f} mm)")
    tm = res["timing_ms"]
    lines.append("time per frame (ms, median / p95 / max): " + ", ".join(
        f"{k} {v['median']:.2f}/{v['p95']:.2f}/{v['max']:.2f}" for k, v in tm.items() if k != "precompute_s"))
    seg_track = tm["perception"]["median"] if "perception" in tm else tm["segment"]["median"] + tm["track"]["median"]
    p95 = f" (p95 {tm['perception']['p95']:.2f})" if "perception" in tm else ""
    lines.append(f"perception (segment + track) median {seg_track:.2f} ms wall{p95}, "
                 f"{tm['perception_cpu']['median']:.2f} ms CPU (p95 {tm['perception_cpu']['p95']:.2f}) "
                 f"vs aim < {a['per_frame_ms']:.0f} ms; "
                 f"static precompute per phantom {np.mean([0] + [tm['precompute_s']['median']]):.2f} s "
                 f"(once per anatomy and rig); wall {res['wall_s']:.1f} s")
    if res.get("slowest_frames"):
        lines.append("slowest frames (segment + track ms: stages): " + "; ".join(
            f"{r['frame']} {r['ms']:.1f}: " + " ".join(f"{k} {v:.1f}" for k, v in r["stages_ms"].items() if k != "total")
            for r in res["slowest_frames"][:3]))
    return "\n".join(lines)
