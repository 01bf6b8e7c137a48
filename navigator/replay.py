"""Replay: re-run perception, tracking and the loop's decisions on a recording (robot none)
and report where the decisions differ from the recorded ones."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from navigator.errors import InputError
from navigator.loop import (
    STEPS_EXHAUSTED,
    Decision,
    LoopLimits,
    LoopState,
    decide,
    decide_blind,
    goal_lag_correction,
    goal_seen,
    node_centres,
    node_points,
    node_radii_of,
    second_plane_decision,
    wrong_branch_excess_mm,
)


def _limits(session: dict) -> LoopLimits:
    raw = dict((session.get("configuration") or {}).get("limits") or {})
    raw = {k: (math.inf if v is None else v) for k, v in raw.items()}
    if raw:  # recorded before a limit existed: its rule was not applied then
        raw.setdefault("wrong_branch_mm", math.inf)
        raw.setdefault("align_mm", math.inf)
        raw.setdefault("goal_stall_mm", math.inf)
        raw.setdefault("goal_lag_min_mm", math.inf)
    return LoopLimits(**raw) if raw else LoopLimits()


def _plans(rec) -> dict[int, dict]:
    plans = {0: rec.session["plan"]}
    for ev in rec.events("plan"):
        plans[int(ev["plan_id"])] = ev["plan"]
    return plans


def recorded_motion(frame) -> bool:
    """Whether the recorded frame was the first after a motion (its event's mark)."""
    return bool((frame.meta.get("event") or {}).get("after_motion", False))


def recorded_registration(r: dict):
    """The Registration of a recorded {"R", "t_mm"} (its `to_dict`)."""
    from navigator.registration import Registration

    return Registration(np.asarray(r["R"], float), np.asarray(r["t_mm"], float))


LOOK_TIP_MM = 0.1  # a re-derived look whose triangulated tip moved further than this differs


class RecordedPlaneB:
    """A recording's biplane second plane: its looks ("second_view" events) by (main frame
    index, why), each re-derived (`at`) from plane B's recorded frame (`frames_b/`) with
    the tip perception finds again in the main plane; a look with no frame recorded (a
    recording from before frames_b, or plane B gave none) or an unreadable one is taken as
    recorded."""

    def __init__(self, rec, anatomy, carm, target: str):
        from navigator.app import second_view_checker
        from navigator.imaging.carm import CArm
        from navigator.perception import SecondView

        self.looks = {(int(ev["frame_index"]), ev["why"]): ev for ev in rec.events("second_view")}
        self.frames = rec.plane_b_frames()
        self.checker, pb = None, rec.session.get("plane_b")
        if pb and self.frames:
            try:
                view = SecondView(None, carm, CArm(**pb["carm"]), recorded_registration(
                    pb["registration"]))
            except (KeyError, TypeError, ValueError) as err:
                raise InputError(f"{rec.dir}/session.json: plane_b needs 'carm' (the fields of "
                                 f"calibration/carm.toml) and 'registration' ({err})") from None
            self.checker = second_view_checker(anatomy, target, view)
        self.rederived, self.agree = 0, 0
        self.differences: list[dict] = []
        self.unread: list[str] = []

    def at(self, obs) -> None:
        """Re-derive the looks taken at `obs`'s frame; they replace the recorded ones."""
        for why in ("confirm", "end"):
            ev = self.looks.get((obs.frame_index, why))
            fe = None if ev is None else self.frames.get(int(ev.get("plane_b_frame", -1)))
            if fe is None or self.checker is None:
                continue
            frame = self._frame(fe)
            if frame is None:
                continue
            new = (self.checker(obs, frame) if obs.found
                   else {"verdict": "unsure", "reason": "tip not seen"})
            self.rederived += 1
            moved = _moved_mm(ev.get("tip_mm"), new.get("tip_mm"))
            if new["verdict"] == ev.get("verdict") and moved <= LOOK_TIP_MM:
                self.agree += 1
            else:
                self.differences.append({"frame_index": obs.frame_index, "why": why,
                                         "plane_b_frame": fe.index,
                                         "recorded": ev.get("verdict"), "replayed": new["verdict"],
                                         "tip_moved_mm": moved if math.isfinite(moved) else None})
            self.looks[(obs.frame_index, why)] = {**ev, **new}

    def _frame(self, fe):
        from navigator.imaging.sources import Frame
        from navigator.recording import read_image

        try:
            return Frame(fe.timestamp, read_image(fe.path), {"index": fe.index})
        except InputError as err:
            self.unread.append(f"plane B frame {fe.index}: {err}; its recorded look is used")
            return None

    def report(self) -> dict:
        return {"looks": len(self.looks), "rederived": self.rederived, "agree": self.agree,
                "differences": self.differences, "unread": self.unread}


def _moved_mm(a, b) -> float:
    """mm between two optional (3,) points: 0 when both are None, inf when one is."""
    if a is None and b is None:
        return 0.0
    if a is None or b is None:
        return math.inf
    return float(np.linalg.norm(np.subtract(a, b)))


def replay(recording: str | Path, realtime: bool = False, rrd: str | Path | None = None) -> dict:
    """{"decisions", "agree", "differences": [...], "second_plane": {"looks", "rederived",
    "agree", "differences", "unread"}} for a recording made by `run`/`demo`."""
    from navigator.app import goal_checker, wrong_branch_checker
    from navigator.imaging.carm import CArm
    from navigator.perception import Perception
    from navigator.recording import Recording, recorded_anatomy
    from navigator.viz import RunLogger

    rec = Recording.open(recording)
    s = rec.session
    for key in ("anatomy", "calibration", "registration", "plan"):
        if key not in s:
            raise InputError(f"{rec.dir}/session.json has no {key!r}; replay needs a recording "
                             "written by `navigator run` or `navigator demo`")
    anatomy = recorded_anatomy(s, rec.dir)
    carm = CArm(**s["calibration"]["carm"])
    registration = recorded_registration(s["registration"])
    limits = _limits(s)
    plans = _plans(rec)
    # per plan: lumen centres (N,3), radii (N,) or None, centres and contacts in the image
    routes = {pid: (node_centres(p), node_radii_of(p),
                    registration.project(carm, node_centres(p)),
                    registration.project(carm, node_points(p))) for pid, p in plans.items()}
    frame_plan = {ev["index"]: int(ev.get("plan_id", 0)) for ev in rec.events("frame")}
    recorded = [ev for ev in rec.events() if ev.get("type") == "decision"
                or ev.get("kind") == "decision"]
    by_frame: dict[int, list[dict]] = {}
    for ev in recorded:
        by_frame.setdefault(int(ev["frame_index"]), []).append(ev)
    plane_b = RecordedPlaneB(rec, anatomy, carm, s.get("target", "RCCA"))
    looks = plane_b.looks
    logger = RunLogger(rrd) if rrd is not None else None
    mmpp = float(carm.mm_per_px_at_isocentre)
    at_goal = goal_checker(anatomy, s.get("target", "RCCA"), registration, carm)
    in_wrong_branch = wrong_branch_checker(anatomy, s.get("target", "RCCA"))
    perception = Perception(rec.source(realtime), carm, registration, anatomy,
                            motion_of=recorded_motion)
    state = LoopState()
    diffs, agree, first = [], 0, True
    while True:
        obs = perception.observe(after=-math.inf)
        if obs.event == "end":
            break
        if first:
            state.last_seen = state.last_frame = obs.timestamp
            first = False
        if obs.event == "":
            state.last_frame = obs.timestamp
        if obs.found:
            state.last_seen = obs.timestamp
        if logger is not None and obs.tip_mm is not None:
            logger.log_tip(obs.timestamp, obs.tip_mm)
        plane_b.at(obs)
        for ev in by_frame.get(obs.frame_index, []):
            want = ev["decision"]
            for key, val in (ev.get("state") or {}).items():
                kind = type(getattr(state, key))
                setattr(state, key, kind(val) if val is not None else kind("nan"))
            k = int(want["step"])
            pts, radii, pts_px, contacts_px = routes.get(frame_plan.get(obs.frame_index, 0),
                                                         routes[0])
            k = min(k, len(pts) - 1)
            exp_px = np.asarray(ev.get("expected_px") or pts_px[k])
            look = looks.get((obs.frame_index, "confirm"), {})
            # a goal the second plane refuted before, with the tip still there, is none
            goal = (goal_seen(obs, at_goal)
                    and not (ev.get("goal_refuted", False) and not look))
            if ev.get("end_look"):  # the steps ran out: the second plane's look moved the wire
                end_look = looks.get((obs.frame_index, "end"), {})
                got = (goal_lag_correction(end_look, k, want["reason"].split(";")[0], pts, limits)
                       or Decision("hold", k, "no correction from the recorded look",
                                   stop=STEPS_EXHAUSTED))
            elif ev.get("observable") is False:
                got = decide_blind(k, state.blind_steps, limits)
            else:
                now = obs.timestamp
                clk = ev.get("clock")
                if clk:  # the loop's own clock readings: the timers replay exactly
                    now, state.last_seen, state.last_frame = (clk["now"], clk["last_seen"],
                                                              clk["last_frame"])
                r_k = float(ev.get("radius_mm", 0.0)) if radii is None else radii
                wrong = (wrong_branch_excess_mm(obs.tip_mm, in_wrong_branch, pts, r_k, limits)
                         if obs.found else float("nan"))
                args = (obs, exp_px, pts[k], pts, k, mmpp, limits, state, now)
                rest = (k == len(pts) - 1, pts_px, r_k, wrong, contacts_px[k], contacts_px)
                got = decide(*args, goal, *rest)
                if got.kind == "goal" and look:
                    got = (second_plane_decision(got, look, pts, limits)
                           or decide(*args, False, *rest))
            if got.kind == want["kind"]:
                agree += 1
            else:
                diffs.append({"frame_index": obs.frame_index, "step": k,
                              "recorded": want["kind"], "recorded_reason": want["reason"],
                              "replayed": got.kind, "replayed_reason": got.reason})
    if logger is not None:
        logger.close()
    return {"recording": str(rec.dir), "decisions": len(recorded), "agree": agree,
            "differences": diffs, "second_plane": plane_b.report()}
