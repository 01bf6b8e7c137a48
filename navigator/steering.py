"""Steered execution: the catheter backing the wire, and the roll of the pre-bent tools.

Default ("hold" roll policy): the roll is not predicted at all. Both tools keep the roll
they were loaded with and the closed loop (`navigator.loop.NavigationLoop._retry`) searches
the roll by observation when the tip leaves the planned route: retract, turn, advance, look.
The model below ("model" policy) is kept for comparison; on the twin it does worse than not
turning (see `steered_plan`).

The paper's eq. (wire_rotation) gives phi_g = arctan(t_g . n / |t_g x n|), the angle of
incidence of the wire on the wall at q_new: it does not say about which way the bent tip
should point, and accumulating it (the faithful IK in `navigator.kinematics`) spins the wire
by tens of degrees per step. A passive pre-bent tip is steered by where its bend points, so
for execution we compute the roll that points the bend towards where the path turns next:

- the tool's material frame is parallel-transported (Bishop frame, no twist: a torque-free
  quasi-static wire) from the robot's clamp, where rotation 0 bends the tip towards
  `zero_bend_direction` (how the tool is loaded: `calibration/twin.toml` [rig]),
  along the planned path to the tip at node k, giving the frame normal U_k and tangent T_k;
- the desired bend direction b_k is the part of (q_ahead - q_k) perpendicular to T_k, with
  q_ahead the first node at least `lookahead_mm` further along the path;
- roll phi_k = atan2(b . (T x U), b . U), right-handed about the distal tangent (the sign
  convention of `navigator.kinematics`), unwrapped to the nearest turn of the previous roll.

The guidewire insertions are the plan's (faithful eq. d_g). The catheter follows the wire
`follow_gap_mm` behind its tip (never behind the plan's d_c), turned like the wire: in the
twin, a wire alone runs straight from the descending aorta into the LSA whatever its roll,
while a wire backed by the angled catheter follows the arch (measured, see the README).
"""

from __future__ import annotations

import math
from copy import deepcopy

import numpy as np

from navigator.loop import node_centres, plan_steps


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else np.zeros(3)


def transport(u: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Parallel transport of normal u from unit tangent a to unit tangent b."""
    den = 1.0 + float(np.dot(a, b))
    if den > 1e-9:
        u = u - np.dot(b, u) / den * (a + b)
    return _unit(u - np.dot(u, b) * b)


def bishop_frames(points: np.ndarray, start_point: np.ndarray, start_direction: np.ndarray,
                  zero_bend_direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T (N,3), U (N,3)): arrival tangent and transported frame normal at each path node."""
    d0 = _unit(np.asarray(start_direction, float))
    ref = np.asarray(zero_bend_direction, float)
    u = _unit(ref - np.dot(ref, d0) * d0)
    if np.linalg.norm(u) == 0:
        axis = np.eye(3)[int(np.argmin(np.abs(d0)))]
        u = _unit(axis - np.dot(axis, d0) * d0)
    T = np.zeros_like(points)
    U = np.zeros_like(points)
    prev_t, prev_p = d0, np.asarray(start_point, float)
    for k, q in enumerate(points):
        t = _unit(q - prev_p)
        if np.linalg.norm(t) == 0:
            t = prev_t
        u = transport(u, prev_t, t)
        T[k], U[k] = t, u
        prev_t, prev_p = t, q
    return T, U


def roll_towards_deg(T: np.ndarray, U: np.ndarray, b: np.ndarray) -> float | None:
    """Roll (deg) that bends a tip with frame (T, U) towards b; None if b is along T."""
    b = b - np.dot(b, T) * T
    if np.linalg.norm(b) < 1e-6:
        return None
    return math.degrees(math.atan2(float(np.dot(b, np.cross(T, U))), float(np.dot(b, U))))


def _unwrap(angle: float, previous: float) -> float:
    return previous + ((angle - previous + 180.0) % 360.0) - 180.0


def steering_rolls_deg(points: np.ndarray, T: np.ndarray, U: np.ndarray,
                       lookahead_mm: float, window_mm: float = 6.0) -> np.ndarray:
    """(N,) roll (deg, unwrapped) to hold while the tip is at node k heading to k+1.

    The tip's heading is taken over the last `window_mm` of path (planned nodes zigzag on
    the wall triangles), the turn towards the first node `lookahead_mm` ahead."""
    n = len(points)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    rolls = np.zeros(n)
    prev = 0.0
    for k in range(n):
        j = min(max(int(np.searchsorted(s, s[k] + lookahead_mm)), k + 1), n - 1)
        i = max(int(np.searchsorted(s, s[k] - window_mm)) - 1, 0)
        heading = _unit(points[k] - points[i]) if i < k else T[k]
        if np.linalg.norm(heading) == 0:
            heading = T[k]
        u = U[k] - np.dot(U[k], heading) * heading
        phi = roll_towards_deg(heading, _unit(u), points[j] - points[k]) if j > k else None
        prev = prev if phi is None else _unwrap(phi, prev)
        rolls[k] = prev
    return rolls


ROLL_POLICIES = ("hold", "model")


def steered_plan(plan, zero_bend_direction, lookahead_mm: float = 15.0,
                 follow_gap_mm: float | None = 15.0, roll_policy: str = "hold",
                 min_exposed_mm: float = 10.0, copy: bool = True) -> dict:
    """A copy of the plan (dict) with the catheter following the wire `follow_gap_mm` behind
    (None: the plan's catheter insertions), never closer than `min_exposed_mm` to the wire
    tip, and both tools' rolls set by `roll_policy`:

    - "hold" (default): the roll stays at 0 (the tools as loaded) in every step; the closed
      loop turns it only when it sees the tip leave the route (`NavigationLoop`'s roll
      search). Measured on the perfect twin, open loop, the 6 phantom/target plans: the held
      roll reaches 3 of 6 goals, "model" 0 of 6 (catheter 10 mm behind) (its rolls swing 100-180 deg between 3 mm
      steps on the arch, and each swing of the stiff angled catheter throws the wire into
      another branch).
    - "model": the Bishop-frame roll that bends the tips towards the path's next turn
      (`steering_rolls_deg`), kept for comparison.

    copy False: a dict plan is changed in place (the caller's own copy)."""
    if roll_policy not in ROLL_POLICIES:
        raise ValueError(f"roll_policy {roll_policy!r}: use one of {ROLL_POLICIES}")
    d = plan.to_dict() if not isinstance(plan, dict) else deepcopy(plan) if copy else plan
    pts = node_centres(d)  # the lumen centres when the plan carries them: smoother than the
    # contacts, which zigzag over the wall triangles
    start = np.asarray(d.get("start_point") or pts[0], float)
    direction = np.asarray(d.get("start_direction") or (pts[1] - pts[0]), float)
    T, U = bishop_frames(pts, start, direction, np.asarray(zero_bend_direction, float))
    rolls = (steering_rolls_deg(pts, T, U, lookahead_mm) if roll_policy == "model"
             else np.zeros(len(pts)))
    steps = plan_steps(d)
    cath = 0.0
    for i, step in enumerate(steps):
        prev_abs = dict(step["absolute"])
        ab = step["absolute"]
        ab["guidewire_rotation_deg"] = float(rolls[i])
        if follow_gap_mm is not None:
            ab["catheter_insertion_mm"] = max(ab["catheter_insertion_mm"],
                                              ab["guidewire_insertion_mm"] - follow_gap_mm)
            # ... but never within min_exposed_mm of the wire tip (the plan's launches put it
            # 6 mm behind): the loop must see the wire beyond the catheter to track the tip
            ab["catheter_insertion_mm"] = max(0.0, min(
                ab["catheter_insertion_mm"], ab["guidewire_insertion_mm"] - min_exposed_mm))
            cath = float(rolls[i])
        elif step.get("primitive") == "launch":
            cath = float(rolls[i])
        ab["catheter_rotation_deg"] = cath
        before = steps[i - 1]["absolute"] if i else dict.fromkeys(prev_abs, 0.0)
        step["relative"] = {a: step["absolute"][a] - before[a] for a in step["absolute"]}
    d["steps"] = steps
    d["execution"] = {"rotation": "steered", "roll_policy": roll_policy,
                      "min_exposed_mm": min_exposed_mm,
                      "lookahead_mm": lookahead_mm,
                      "follow_gap_mm": follow_gap_mm,
                      "zero_bend_direction": [float(x) for x in zero_bend_direction]}
    return d
