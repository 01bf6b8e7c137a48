"""What-if experiments on the twin from a recorded run: its mechanics, replayed exactly.

The twin's branch choice at an ostium turns on sub-micrometre differences (a replay whose
targets differ from the run's by the driver's rounding, <= 0.0005 mm, puts the wire 22 mm
away in another branch a few moves later), so a replay reproduces a run only when it
solves the mechanics where the run did: once at the start axes (the twin's first frame),
then once per frame the loop looked at, at the last target sent before it, rounded as the
driver sends it (`decimals` of calibration/robot.toml). Done so, the replayed tools match
the recorded ground truth to 0.00 mm (tested). From there, `WireMechanics` can be copied
and driven any other way (another roll, a deeper retract) in milliseconds per move.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from navigator.errors import InputError
from navigator.loop import AXES, LOOK_EVENTS, closest_on_polyline


def _rounded(axes: dict, decimals: int, pre_mm: float):
    from navigator.robot.base import AxisPositions

    out = {a: round(float(axes[a]), decimals) for a in AXES}
    for a in ("guidewire_insertion_mm", "catheter_insertion_mm"):
        out[a] += pre_mm
    return AxisPositions(**out)


def replay_mechanics(recording: str | Path, until=None):
    """(mechanics, last_axes, pre_insert_mm, frames): a twin run's `WireMechanics` replayed
    to just before the first command event for which `until(event)` is true (None: the
    whole run). last_axes: the last target (AXES dict, mm / deg, robot frame) solved (a
    target not yet looked at is not solved, as in the run); pre_insert_mm: tool length in
    at axis 0; frames: {frame index: replayed ToolShapes} of every frame looked at."""
    from navigator.recording import Recording, recorded_anatomy
    from navigator.robot.config import load_config
    from navigator.twin.mechanics import WireMechanics
    from navigator.twin.params import load_twin_params

    rec = Recording.open(recording)
    s = rec.session
    twin = (s.get("configuration") or {}).get("twin")
    if not twin or s.get("configuration", {}).get("source") != "sim":
        raise InputError(f"{rec.dir}: not a recording of the digital twin (--source sim); "
                         "only a twin's mechanics can be replayed")
    plan = s["plan"]
    anatomy = recorded_anatomy(s, rec.dir)
    start = np.asarray(plan["start_point"], float)
    pre = float(np.linalg.norm(np.asarray(plan["nodes"][0]["point"], float) - start))
    decimals = load_config().decimals
    mech = WireMechanics(anatomy, load_twin_params(twin["losses"]), start,
                         np.asarray(plan["start_direction"], float))
    last = dict.fromkeys(AXES, 0.0)
    shapes = mech.update(_rounded(last, decimals, pre))
    pending, frames = None, {}
    for e in rec.events():
        if e.get("type") == "command":
            if until is not None and until(e):
                break
            pending = e["axes"]
        elif e.get("type") in LOOK_EVENTS:
            if pending is not None:
                shapes = mech.update(_rounded(pending, decimals, pre))
                last, pending = dict(pending), None
            if e.get("frame_index", -1) >= 0:
                frames[int(e["frame_index"])] = shapes
    return mech, last, pre, frames


_STATE = ("_ins", "_rot", "_tip", "_X", "_s", "_A", "_anch", "_fn", "_lens", "_last")


def fork(mech):
    """A copy of a `WireMechanics` to drive another way (its mesh and kernels shared)."""
    import copy

    twin = copy.copy(mech)
    for name in _STATE:
        setattr(twin, name, copy.deepcopy(getattr(mech, name)))
    return twin


VESSEL_MARGIN_MM = 2.0


def vessel_of(anatomy, point) -> tuple[str, float]:
    """(vessel, mm along it) of a point (3,) mm: `vessel_classifier(anatomy)(point)`."""
    return vessel_classifier(anatomy)(point)


def vessel_classifier(anatomy):
    """vessel(point (3,) mm) -> (vessel, mm along it): a phantom's (`phantoms.vessel_at`),
    else the branch label (`regions.BRANCHES`, a polyline of 2+ points) whose polyline
    passes within its local radius (at the polyline's vertex nearest along it) +
    VESSEL_MARGIN_MM of the point (a wire rides the wall; a coarse polyline cuts the
    bends), nearest relative to that radius first; ("aorta", nan) when none does. The
    vertices' radii are measured once, here."""
    from navigator.anatomy.phantoms import PHANTOMS, vessel_at
    from navigator.anatomy.regions import BRANCHES, local_radius

    if anatomy.name in PHANTOMS and not anatomy.source:
        return lambda point: vessel_at(anatomy.name, point)
    branches = []
    for label in BRANCHES:
        P = np.asarray(anatomy.landmarks.get(label, ()), float).reshape(-1, 3)
        if len(P) >= 2:
            r = np.array([local_radius(anatomy, q) for q in P])
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
            branches.append((label, P, np.where(np.isfinite(r), r, 0.0), arc))

    def vessel(point) -> tuple[str, float]:
        p = np.asarray(point, float).reshape(3)
        best = (np.inf, "aorta", float("nan"))
        for label, P, radii, arc in branches:
            d, s = closest_on_polyline(p, P)
            r = float(radii[int(np.argmin(np.abs(arc - s)))])
            if d <= r + VESSEL_MARGIN_MM and d / max(r, 1e-9) < best[0]:
                best = (d / max(r, 1e-9), label, s)
        return best[1], best[2]

    return vessel


def retry_grid(recording: str | Path, at_move: str, backs_mm, rolls_deg,
               advance_mm: float = 50.0, catheter_follows: bool = False,
               step_mm: float = 2.0) -> dict:
    """What a retry would do from the state just before the command `at_move` (a move_id,
    or its start) of a twin recording: for every pull-back b in `backs_mm` (both tools, mm)
    and turn r in `rolls_deg` (both tools, deg, from the rolls they had), the wire advanced
    `advance_mm` alone (the catheter parked; `catheter_follows`: both) in steps of `step_mm`,
    each solved as the driver sends it. {"at": the tools' axes and tips then, "rows": [{"back_mm",
    "roll_deg", "vessel", "depth_mm", "goal_distance_mm", "in_goal", "catheter_vessel",
    "tip_mm"}]}: where the true tips end (`vessel_classifier`; the goal ball of `app.goal_sphere`)."""
    from navigator.app import goal_sphere
    from navigator.recording import Recording, recorded_anatomy
    from navigator.robot.config import load_config

    rec = Recording.open(recording)
    moves = [e for e in rec.events() if e.get("type") == "command"]
    first = next((e for e in moves if str(e.get("move_id", "")).startswith(at_move)), None)
    if first is None:
        raise InputError(f"{rec.dir}: no command whose move_id starts with {at_move!r} "
                         f"(the first are {', '.join(e['move_id'] for e in moves[:3])})")
    if not step_mm > 0 or not np.isfinite(advance_mm):
        raise InputError(f"need step_mm > 0 and a finite advance_mm, got {step_mm}, {advance_mm}")
    mech, here, pre, frames = replay_mechanics(recording,
                                               until=lambda e: e["seq"] == first["seq"])
    anatomy = recorded_anatomy(rec.session, rec.dir)
    centre, radius = goal_sphere(anatomy, rec.session.get("target", "RCCA"))
    vessel = vessel_classifier(anatomy)
    decimals = load_config().decimals
    shape = frames[max(frames)] if frames else mech.update(_rounded(here, decimals, pre))

    def drive(m, a, b, n, now):
        """Solve n steps from axes a to b; `now` (the shape) when a is b (nothing is sent)."""
        for i in range(1, n + 1) if any(a[k] != b[k] for k in AXES) else ():
            now = m.update(_rounded({k: a[k] + (b[k] - a[k]) * i / n for k in AXES},
                                    decimals, pre))
        return now

    def steps(mm: float, per: float) -> int:
        return max(1, int(np.ceil(abs(mm) / per)))

    rows = []
    for back in map(float, backs_mm):
        pulled = dict(here)
        for a in ("guidewire_insertion_mm", "catheter_insertion_mm"):
            pulled[a] = max(pulled[a] - back, 0.0)
        m0 = fork(mech)
        at_back = drive(m0, here, pulled, steps(back, step_mm), shape)
        for roll in map(float, rolls_deg):
            m = fork(m0)
            turned = dict(pulled)
            turned["guidewire_rotation_deg"] += roll
            turned["catheter_rotation_deg"] += roll
            end = drive(m, pulled, turned, steps(roll, 60.0), at_back)
            on = dict(turned)
            on["guidewire_insertion_mm"] += advance_mm
            if catheter_follows:
                on["catheter_insertion_mm"] += advance_mm
            end = drive(m, turned, on, steps(advance_mm, step_mm), end)
            tip = np.asarray(end.guidewire_tip, float)
            name, depth = vessel(tip)
            d = float(np.linalg.norm(tip - centre))
            rows.append({"back_mm": back, "roll_deg": roll, "vessel": name,
                         "depth_mm": None if not np.isfinite(depth) else float(depth),
                         "goal_distance_mm": d, "in_goal": bool(d <= radius),
                         "catheter_vessel": vessel(end.catheter_tip)[0],
                         "tip_mm": tip.round(3).tolist()})
    return {"recording": str(rec.dir), "at_move": first["move_id"],
            "at": {"axes": here, "tip_mm": np.asarray(shape.guidewire_tip).round(3).tolist(),
                   "vessel": vessel(shape.guidewire_tip)[0],
                   "catheter_vessel": vessel(shape.catheter_tip)[0]},
            "advance_mm": advance_mm, "catheter_follows": catheter_follows, "rows": rows}
