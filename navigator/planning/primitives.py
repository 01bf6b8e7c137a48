"""The three motion primitives of the contact-aware planner as small compiled functions.

All vectors are (3,) float64 in mm; angles in radians (this is math inside the planner).
Normals point OUT of the lumen (into the wall), as in `navigator.anatomy.model`.

Decisions on the paper's loose ends (section III), each tested in tests/test_planning_*.py:

- Concavity (eq. kappa). The printed kappa = u . (n_near x n_adj) is parallel to the shared
  edge, so it measures sin(fold) * (u . edge direction): zero when u crosses the edge at a
  right angle and its sign flips with the triangulation's diagonals. We use
  kappa = u . (n_adj - n_near) ("fold" test, the default): with normals out of the lumen it
  is > 0 where the wall turns towards the lumen along u (outer wall of a bend: the wire is
  pressed on it and glides) and < 0 where the wall turns away (inner wall, a branch ostium:
  the wire leaves it). A flat wall (kappa = 0) keeps the wire on it (glide). The printed
  formula stays available as KAPPA_PRINTED.
- Launch angle (eq. q_tip). The wire leaves the catheter at theta from the catheter axis,
  which points along u_steer: the angle between q_sample - q_tip and u_steer is theta, so
  lam = a - b cot(theta) with a, b the components of q_sample - q_near along and across
  u_steer (LAUNCH_DEVIATION, default). The printed constraint puts theta between
  q_sample - q_tip and q_near - q_tip (interior angle = pi - deviation) and gives
  lam = a + b cot(theta) (LAUNCH_INTERIOR, kept as an option): for the paper's 30 degree
  catheter it would bend the wire back by 150 degrees, which a 30 degree tip cannot do.
- Bend check (eq. 3 / Algorithm 1 disagree on <= / >=): tau_bend is the largest allowed
  turning angle between the previous segment direction and u_steer, i.e. accept when
  u_steer . v_prev >= cos(tau_bend). At the root v_prev is the insertion axis projected on
  the tangent plane at the first contact (the wire is deflected along the wall; the raw
  axis made every contact steeper than tau_bend a dead end), and no constraint at all when
  the axis meets the wall steeper than tau_bend (the wire buckles; its pre-bent tip,
  rotated, picks the direction): `planner.root_direction`, v_prev = 0 means unconstrained.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# primitive codes stored per tree node (the edge that reached the node)
START, GLIDE, REBOUND, LAUNCH = 0, 1, 2, 3
PRIMITIVE_NAMES = ("start", "glide", "rebound", "launch")

KAPPA_FOLD, KAPPA_PRINTED = 0, 1
LAUNCH_DEVIATION, LAUNCH_INTERIOR = 0, 1

# |kappa| below this counts as a flat wall for the fold test (glide)
KAPPA_FLAT_TOL = 1e-9


@njit(cache=True)
def dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def cross3(a, b):
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@njit(cache=True)
def norm3(a):
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


@njit(cache=True)
def unit3(a):
    """a / |a|, or zeros when |a| is (near) zero."""
    n = norm3(a)
    out = np.zeros(3)
    if n > 1e-12:
        out[0] = a[0] / n
        out[1] = a[1] / n
        out[2] = a[2] / n
    return out


@njit(cache=True)
def steer_vector(q_near, n_near, q_sample):
    """Unit u_steer: q_sample - q_near projected on the tangent plane at q_near (eq. 2)."""
    s = q_sample - q_near
    return unit3(s - dot3(s, n_near) * n_near)


@njit(cache=True)
def bend_ok(u_steer, v_prev, cos_tau_bend):
    """True when the turn from v_prev (unit) to u_steer is at most tau_bend (eq. 3)."""
    return dot3(u_steer, v_prev) >= cos_tau_bend


@njit(cache=True)
def kappa_printed(u_steer, n_near, n_adj):
    """kappa = u . (n_near x n_adj) exactly as printed (eq. 4)."""
    return dot3(u_steer, cross3(n_near, n_adj))


@njit(cache=True)
def kappa_fold(u_steer, n_near, n_adj):
    """kappa = u . (n_adj - n_near): > 0 where the wall turns towards the lumen along u."""
    return dot3(u_steer, n_adj - n_near)


@njit(cache=True)
def concavity(u_steer, n_near, n_adj, mode):
    """kappa by `mode` (KAPPA_FOLD or KAPPA_PRINTED)."""
    if mode == KAPPA_PRINTED:
        return kappa_printed(u_steer, n_near, n_adj)
    return kappa_fold(u_steer, n_near, n_adj)


@njit(cache=True)
def is_glide(kappa, mode):
    """Wall-guided glide when kappa > 0 (printed) or kappa >= 0 up to a tolerance (fold)."""
    if mode == KAPPA_PRINTED:
        return kappa > 0.0
    return kappa > -KAPPA_FLAT_TOL


@njit(cache=True)
def glide_target(q_near, u_steer, delta):
    """q_target = q_near + delta u_steer (Algorithm 1, glide), before projection."""
    return q_near + delta * u_steer


@njit(cache=True)
def launch_lambda(q_near, u_steer, q_sample, theta, mode):
    """Closed-form lam of the virtual catheter tip q_tip = q_near + lam u_steer (eq. q_tip).

    a, b = components of q_sample - q_near along and across u_steer. LAUNCH_DEVIATION:
    angle(q_sample - q_tip, u_steer) = theta -> lam = a - b cot(theta). LAUNCH_INTERIOR:
    angle(q_sample - q_tip, q_near - q_tip) = theta -> lam = a + b cot(theta).
    Returns nan when there is no valid lam > 0 (theta outside (0, pi) or b ~ 0).
    """
    s = q_sample - q_near
    a = dot3(s, u_steer)
    b = norm3(s - a * u_steer)
    if b < 1e-9 or theta <= 0.0 or theta >= math.pi:
        return math.nan
    cot = math.cos(theta) / math.sin(theta)
    if mode == LAUNCH_INTERIOR:
        lam = a + b * cot
    else:
        lam = a - b * cot
    if lam <= 0.0:
        return math.nan
    return lam


@njit(cache=True)
def launch_angle(q_near, u_steer, q_tip, q_sample):
    """(deviation, interior) angles in radians at q_tip, for checking a launch geometry."""
    w = unit3(q_sample - q_tip)
    dev = math.acos(max(-1.0, min(1.0, dot3(w, u_steer))))
    back = unit3(q_near - q_tip)
    interior = math.acos(max(-1.0, min(1.0, dot3(w, back))))
    return dev, interior
