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
from navigator.loop import AXES, LOOK_EVENTS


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
