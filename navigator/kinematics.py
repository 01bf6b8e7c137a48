"""Inverse kinematics (section IV): a planned path -> ordered robot steps in mm and degrees.

Tool representation (explicit, concentric tools, ideal transmission):
- The guidewire tip rides along the path; its tangent t_g at a new node is the direction it
  arrived from: unit(q_new - q_near) for glide / rebound, unit(q_new - q_tip) for a launch.
- The catheter rides over the wire; it stays where it is during guidewire-only primitives.
  For a launch at q_near it is first advanced over the wire up to q_near, then by
  d_c = |q_tip - q_near| along t_c = unit(q_tip - q_near) (= u_steer).
- Insertions are arc lengths along the path measured from the start node: the guidewire
  axis reads the wire tip's arc length, the catheter axis the catheter tip's. All four axes
  are 0 at the start node (both tools flush there, as in the paper's experiments).

Per step (edge q_near -> q_new), guidewire-only (glide, rebound):
  d_g = |q_new - q_near|                                  (eq. d_g)
  phi_g = arctan(t_g . n_new / |t_g x n_new|)             (eq. wire_rotation)
Angled-catheter launch:
  d_c = |q_tip - q_near|                                  (eq. d_c)
  d_g = |q_new - q_tip|  (the paper writes |q_sample - q_tip|; the wire stops at the first
                          wall hit q_new on the same ray, so we use where it really goes)
  phi_c = arctan(t_c . s / |t_c x s|), s = q_new - q_tip  (eq. phi_c; s has the direction
                          of q_sample - q_tip)
  phi_g as above with t_g = unit(s).

Sign conventions: n points out of the lumen (into the wall). phi_g > 0 when the wire tip
arrives pointing into the wall at q_new (the usual case: it is the angle of incidence);
phi_c > 0 when the wire leaves the catheter on the side t_c points to. A positive rotation
is right-handed about the tool's distal direction (counter-clockwise seen from the operator
looking along the tool into the patient). Relative steps are these increments; absolute
values are their running sums from the start configuration.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from navigator.planning.plan import AXES, PlanNode


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else np.zeros(3)


def rotation_angle_deg(t: np.ndarray, v: np.ndarray) -> float:
    """arctan(t . v / |t x v|) in degrees, in [-90, 90] (eqs. wire_rotation and phi_c)."""
    t, v = np.asarray(t, dtype=float), np.asarray(v, dtype=float)
    return math.degrees(math.atan2(float(np.dot(t, v)), float(np.linalg.norm(np.cross(t, v)))))


def plan_steps(nodes: Sequence[PlanNode]) -> list[dict]:
    """Robot steps for a path (nodes[0] is the start node), one step per edge.

    Each step: {"index", "primitive", "absolute": AXES, "relative": AXES, "d_g_mm",
    "d_c_mm", "phi_g_deg", "phi_c_deg", "t_g", "t_c"} with AXES in mm / deg.
    """
    steps: list[dict] = []
    if len(nodes) < 2:
        return steps
    absolute = dict.fromkeys(AXES, 0.0)
    s_wire = 0.0      # arc length of the guidewire tip along the path, mm
    s_cath = 0.0      # arc length of the catheter tip along the path, mm
    for i in range(1, len(nodes)):
        q_near = np.asarray(nodes[i - 1].point, dtype=float)
        q_new = np.asarray(nodes[i].point, dtype=float)
        n_new = np.asarray(nodes[i].normal, dtype=float)
        rel = dict.fromkeys(AXES, 0.0)
        t_c = None
        d_c = 0.0
        phi_c = 0.0
        if nodes[i].primitive == "launch" and nodes[i].tip is not None:
            q_tip = np.asarray(nodes[i].tip, dtype=float)
            d_c = float(np.linalg.norm(q_tip - q_near))           # eq. d_c
            t_c = _unit(q_tip - q_near)
            s = q_new - q_tip
            d_g = float(np.linalg.norm(s))                        # eq. d_g (launch)
            t_g = _unit(s)
            phi_c = rotation_angle_deg(t_c, s)                    # eq. phi_c
            rel["catheter_insertion_mm"] = (s_wire - s_cath) + d_c
            rel["catheter_rotation_deg"] = phi_c
            rel["guidewire_insertion_mm"] = d_c + d_g
            s_cath = s_wire + d_c
            s_wire += d_c + d_g
        else:
            d_g = float(np.linalg.norm(q_new - q_near))           # eq. d_g
            t_g = _unit(q_new - q_near)
            rel["guidewire_insertion_mm"] = d_g
            s_wire += d_g
        phi_g = rotation_angle_deg(t_g, n_new)                    # eq. wire_rotation
        rel["guidewire_rotation_deg"] = phi_g
        for k in AXES:
            absolute[k] += rel[k]
        steps.append({
            "index": i - 1,
            "primitive": nodes[i].primitive,
            "absolute": {k: round(v, 6) for k, v in absolute.items()},
            "relative": {k: round(v, 6) for k, v in rel.items()},
            "d_g_mm": round(d_g, 6), "d_c_mm": round(d_c, 6),
            "phi_g_deg": round(phi_g, 6), "phi_c_deg": round(phi_c, 6),
            "t_g": [round(float(x), 6) for x in t_g],
            "t_c": None if t_c is None else [round(float(x), 6) for x in t_c],
            "target_point": [round(float(x), 6) for x in q_new],
        })
    return steps
