"""Python API of the planner: `plan(anatomy, target, ...) -> Plan` and `PlannerParams`.

The closed loop calls `plan` again from an observed tip position to replan. Reusing a tree:
`plan(..., tree=previous.tree)` continues growing the previous tree (same anatomy, target,
start node and parameters) for `params.max_iterations` more iterations, e.g. after a
search that ran out of budget; a tree grown from another start node cannot be reused
(its nodes' arrival directions and reachability depend on the root), so it is ignored and
a fresh tree is grown (reported in `Plan.stats["tree_reused"]`).
"""

from __future__ import annotations

import math
import time
import weakref
from dataclasses import asdict, dataclass, replace

import numpy as np

from navigator.errors import InputError
from navigator.planning import primitives as P
from navigator.planning.plan import Plan, PlanNode, PRIMITIVES

START_TILT_MAX_DEG = 45.0  # replanning: how far a start axis meeting an avoid region may be tilted


@dataclass(frozen=True)
class PlannerParams:
    """Planner parameters (mm, degrees). Defaults reproduce the paper's setting.

    delta_mm: glide step; tau_bend_deg: largest turn between successive segments;
    theta_deg: catheter tip angle (the paper's catheter: 30); goal_radius_mm: goal band
    radius around the target's distal landmark (None: the local vessel radius);
    kappa: "fold" (u . (n_adj - n_near), default) or "printed" (u . (n_near x n_adj));
    launch_angle: "deviation" (theta from the catheter axis, default) or "interior"
    (the printed constraint); use_catheter: allow the angled-catheter launch.
    """

    delta_mm: float = 3.0
    tau_bend_deg: float = 60.0
    theta_deg: float = 30.0
    max_iterations: int = 60_000
    seed: int = 0
    goal_radius_mm: float | None = None
    kappa: str = "fold"
    launch_angle: str = "deviation"
    use_catheter: bool = True

    def validate(self) -> "PlannerParams":
        bad = []
        if not (self.delta_mm > 0 and math.isfinite(self.delta_mm)):
            bad.append(f"delta_mm={self.delta_mm} (need > 0)")
        if not 0 < self.tau_bend_deg <= 180:
            bad.append(f"tau_bend_deg={self.tau_bend_deg} (need 0 < tau <= 180)")
        if not 0 < self.theta_deg < 180:
            bad.append(f"theta_deg={self.theta_deg} (need 0 < theta < 180)")
        if self.max_iterations < 0:
            bad.append(f"max_iterations={self.max_iterations} (need >= 0)")
        if self.kappa not in ("fold", "printed"):
            bad.append(f"kappa={self.kappa!r} (use 'fold' or 'printed')")
        if self.launch_angle not in ("deviation", "interior"):
            bad.append(f"launch_angle={self.launch_angle!r} (use 'deviation' or 'interior')")
        if self.goal_radius_mm is not None and not self.goal_radius_mm > 0:
            bad.append(f"goal_radius_mm={self.goal_radius_mm} (need > 0 or None)")
        if bad:
            raise InputError("planner parameters: " + "; ".join(bad))
        return self


@dataclass
class PlannerTree:
    """The grown tree (arrays sized for its capacity) and what it was grown for."""

    pts: np.ndarray
    nrm: np.ndarray
    face: np.ndarray
    parent: np.ndarray
    prim: np.ndarray
    vdir: np.ndarray
    tip: np.ndarray
    n: int
    key: tuple
    rng_calls: int = 0
    cpu_s: float = 0.0  # CPU time of the last grow call (wall time is Plan.time_s)

    @property
    def points(self) -> np.ndarray:
        return self.pts[: self.n]

    @property
    def parents(self) -> np.ndarray:
        return self.parent[: self.n]

    @property
    def primitives(self) -> np.ndarray:
        return self.prim[: self.n]


class _Context:
    """Per-anatomy cached surface and goal/avoid masks (built once, reused on replans)."""

    def __init__(self, anatomy):
        from navigator.geometry.surface import build_surface

        self.S = build_surface(anatomy)
        self.masks: dict = {}

    def masks_for(self, anatomy, target: str, goal_radius_mm):
        key = (target, goal_radius_mm)
        if key not in self.masks:
            from navigator.anatomy import regions

            F = anatomy.n_faces
            goal = np.zeros(F, dtype=np.bool_)
            if goal_radius_mm is None:
                goal[regions.goal_faces(anatomy, target)] = True
            else:
                t = regions._target(anatomy, target)
                goal[regions.region_faces(anatomy, anatomy.landmarks[t][-1:],
                                          radius=goal_radius_mm)] = True
            avoid = np.zeros(F, dtype=np.bool_)
            avoid[regions.avoid_faces(anatomy, target)] = True
            goal &= anatomy.wall_faces
            avoid &= ~goal
            if not goal.any():
                raise InputError(f"{anatomy.name or anatomy.source}: the goal region of "
                                 f"{target} has no wall face; check the {target} landmark")
            self.masks[key] = (goal, avoid)
        return self.masks[key]


_CONTEXTS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_WARM: set = set()


def context(anatomy) -> _Context:
    """The cached `_Context` of an anatomy (surface built on first use)."""
    ctx = _CONTEXTS.get(anatomy)
    if ctx is None:
        ctx = _Context(anatomy)
        _CONTEXTS[anatomy] = ctx
    return ctx


def _target_name(target: str) -> str:
    from navigator.anatomy.model import TARGETS, canonical_label

    t = canonical_label(str(target))
    if t not in TARGETS:
        raise InputError(f"unknown target {target!r}; use one of "
                         f"{', '.join(x.lower() for x in TARGETS)}")
    return t


def grow_tree(S, goal, avoid, root, params: PlannerParams, backend: str = "fast",
              tree: PlannerTree | None = None, key: tuple = ()) -> tuple[PlannerTree, np.ndarray, float]:
    """Run the compiled loop: (tree, stats int64 vector, seconds of the loop alone).

    root = (q_init (3,), face, n_init (3,), v_init (3,) insertion axis).
    """
    from navigator.planning import rrt

    use_ref = backend == "reference"
    if backend not in ("fast", "reference"):
        raise InputError(f"backend {backend!r}: use 'fast' or 'reference'")
    N_more = int(params.max_iterations)
    if tree is not None and tree.key == key:
        n0 = tree.n
        cap = n0 + N_more + 1
        def grown(a):
            out = np.zeros((cap,) + a.shape[1:], dtype=a.dtype)
            out[:n0] = a[:n0]
            return out
        T = PlannerTree(grown(tree.pts), grown(tree.nrm), grown(tree.face), grown(tree.parent),
                        grown(tree.prim), grown(tree.vdir), grown(tree.tip), n0, key,
                        tree.rng_calls + 1)
    else:
        cap = N_more + 1
        T = PlannerTree(np.zeros((cap, 3)), np.zeros((cap, 3)), np.zeros(cap, np.int64),
                        np.full(cap, -1, np.int64), np.zeros(cap, np.int8), np.zeros((cap, 3)),
                        np.full((cap, 3), np.nan), 1, key, 0)
        q0, f0, n0_, v0 = root
        T.pts[0], T.face[0], T.nrm[0], T.vdir[0] = q0, f0, n0_, v0
        T.prim[0] = P.START
    allv = S.tri.reshape(-1, 3)
    kd_lo, kd_hi = allv.min(axis=0) - 1.0, allv.max(axis=0) + 1.0
    args = (S, use_ref, goal, avoid, float(params.delta_mm),
            math.cos(math.radians(params.tau_bend_deg)), math.radians(params.theta_deg),
            P.KAPPA_PRINTED if params.kappa == "printed" else P.KAPPA_FOLD,
            P.LAUNCH_INTERIOR if params.launch_angle == "interior" else P.LAUNCH_DEVIATION,
            bool(params.use_catheter))
    if backend not in _WARM:  # compile / load from cache outside the timed call
        rrt.grow(*args, 0, 0, T.pts.copy(), T.nrm.copy(), T.face.copy(), T.parent.copy(),
                 T.prim.copy(), T.vdir.copy(), T.tip.copy(), T.n, kd_lo, kd_hi)
        _WARM.add(backend)
    # a continued tree draws a different stream: seed + (number of continuations) * 1e6
    seed = int(params.seed) + 1_000_003 * T.rng_calls
    t0, c0 = time.perf_counter(), time.process_time()
    st = rrt.grow(*args, N_more, seed, T.pts, T.nrm, T.face, T.parent, T.prim, T.vdir,
                  T.tip, T.n, kd_lo, kd_hi)
    dt = time.perf_counter() - t0
    T.cpu_s = time.process_time() - c0
    T.n = int(st[rrt.ST_NODES])
    return T, st, dt


def root_direction(axis: np.ndarray, n_init: np.ndarray, tau_bend_deg: float) -> np.ndarray:
    """The root's previous-segment direction for the bend check (unit, or zeros: free).

    The wire meets the wall at the start contact at an angle beta between its axis and the
    tangent plane. beta < tau_bend: it is deflected along the wall, so the direction is the
    axis projected on the tangent plane (the raw axis would reject every tangent step when
    beta > tau_bend). beta >= tau_bend: the wall stops it more steeply than the tool bends,
    the wire buckles against the wall and the direction its pre-bent tip takes is set by the
    rotation: no constraint at the root (zeros).
    """
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    beta = math.degrees(math.asin(min(1.0, abs(float(np.dot(a, n_init))))))
    if beta >= tau_bend_deg:
        return np.zeros(3)
    t = a - np.dot(a, n_init) * n_init
    return t / float(np.linalg.norm(t))


def plan(anatomy, target: str, start_point=None, start_direction=None,
         params: PlannerParams = PlannerParams(), backend: str = "fast",
         tree: PlannerTree | None = None, catheter: str | None = None,
         snap_mm: float = 0.5, with_steps: bool = True) -> Plan:
    """Plan a path from a start point (mm, in the lumen) to `target` ("LCCA" / "RCCA").

    start_point / start_direction (mm / unit): the wire tip and its axis; the start node is
    the first wall contact along that axis; a tip in the lumen within `snap_mm` of the wall
    (or outside it within 3 mm) is already in contact and snaps to the closest wall point
    (replanning from an observed tip). A given start whose contact lies in an avoid region
    (the axis meets a wrong branch's ostium) takes the least tilted axis, up to
    START_TILT_MAX_DEG, whose contact is clear (the pre-bent tip can be turned there).
    None: the anatomy's 'start' landmark, else the descending aorta landmark, along the
    vessel axis towards the arch (`start.default_start`). Deterministic for params.seed. `catheter` only labels the
    plan (theta comes from params). Returns a Plan; success False with `reason` when no
    path was found within params.max_iterations. with_steps False: no robot steps (for a
    caller that picks one of several plans and computes the kept one's).
    """
    from navigator.kinematics import plan_steps
    from navigator.planning import rrt
    from navigator.planning.start import default_start, start_node, tilted_clear_of

    params = params.validate()
    tgt = _target_name(target)
    ctx = context(anatomy)
    S = ctx.S
    goal, avoid = ctx.masks_for(anatomy, tgt, params.goal_radius_mm)
    if start_point is None:
        sp, sd = default_start(anatomy, S)
        if start_direction is not None:
            sd = np.asarray(start_direction, dtype=np.float64)
    else:
        sp = np.asarray(start_point, dtype=np.float64)
        if start_direction is None:
            _p, sd = default_start(anatomy)
        else:
            sd = np.asarray(start_direction, dtype=np.float64)
    sd = sd / np.linalg.norm(sd)
    q0, f0, n0 = start_node(S, sp, sd, backend=backend, snap_mm=snap_mm)
    if avoid[f0] and start_point is not None:
        # a tip in the aorta whose axis meets a wrong branch's wall: its pre-bent tip can be
        # turned to meet the wall elsewhere, so start from the least tilted clear contact
        sd2 = tilted_clear_of(S, sp, sd, avoid, START_TILT_MAX_DEG, backend)
        q2, f2, n2 = start_node(S, sp, sd2, backend=backend, snap_mm=0.0)
        if not avoid[f2]:
            sd, q0, f0, n0 = sd2, q2, f2, n2
    v0 = root_direction(sd, n0, params.tau_bend_deg)
    p_key = asdict(replace(params, max_iterations=0, seed=0))
    key = (id(anatomy), tgt, tuple(np.round(q0, 9)), tuple(np.round(sd, 9)),
           tuple(sorted(p_key.items())), backend)
    reused = tree is not None and tree.key == key
    T, st, dt = grow_tree(S, goal, avoid, (q0, f0, n0, v0), params, backend, tree, key)
    goal_node = int(st[rrt.ST_GOAL])
    success = goal_node >= 0
    nodes: tuple[PlanNode, ...] = ()
    if success:
        idx = rrt.extract_path(T.parent, goal_node)
        nodes = tuple(
            PlanNode(point=tuple(float(x) for x in T.pts[i]),
                     normal=tuple(float(x) for x in T.nrm[i]), face=int(T.face[i]),
                     primitive=PRIMITIVES[int(T.prim[i])],
                     tip=(tuple(float(x) for x in T.tip[i]) if T.prim[i] == P.LAUNCH else None))
            for i in idx)
    reason = ""
    if not success:
        reason = (f"no node reached the {tgt} goal region within {int(st[rrt.ST_ITER])} "
                  f"iterations (tree of {T.n} nodes; {int(st[rrt.ST_BEND_REJECT])} samples "
                  f"failed the bend check, {int(st[rrt.ST_AVOID])} landed in avoid regions, "
                  f"{int(st[rrt.ST_NO_HIT])} rays left the anatomy); raise --max-iterations, "
                  "try another seed or catheter")
        if avoid[f0]:
            reason = (f"the start contact {np.round(q0, 1).tolist()} lies in an avoid region "
                      f"(a branch not on the way to {tgt}); start from the aorta") + "; " + reason
        elif int(st[rrt.ST_GLIDE] + st[rrt.ST_REBOUND] + st[rrt.ST_LAUNCH]) == 0 and params.max_iterations > 0:
            reason = (f"the tree never grew from the start node {np.round(q0, 1).tolist()}: every "
                      "sample failed the bend check or left the anatomy; check the start "
                      "direction points along the vessel")
    stats = {"glide_nodes": int(st[rrt.ST_GLIDE]), "rebound_nodes": int(st[rrt.ST_REBOUND]),
             "launch_nodes": int(st[rrt.ST_LAUNCH]), "bend_rejects": int(st[rrt.ST_BEND_REJECT]),
             "no_hit": int(st[rrt.ST_NO_HIT]), "avoid_rejects": int(st[rrt.ST_AVOID]),
             "degenerate": int(st[rrt.ST_DEGENERATE]),
             "tree_reused": bool(reused),
             "us_per_iteration": 1e6 * dt / max(int(st[rrt.ST_ITER]), 1),
             "cpu_s": T.cpu_s}
    return Plan(anatomy=anatomy.name or str(anatomy.source), target=tgt, success=success,
                iterations=int(st[rrt.ST_ITER]), time_s=dt, tree_size=T.n, catheter=catheter,
                theta_deg=float(params.theta_deg), nodes=nodes,
                steps=tuple(plan_steps(nodes)) if with_steps else (), reason=reason,
                backend=backend,
                seed=int(params.seed), params=asdict(params),
                start_point=tuple(float(x) for x in sp),
                start_direction=tuple(float(x) for x in sd), stats=stats, tree=T)
