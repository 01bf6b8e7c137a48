"""One navigation run, wired from the pipeline's stages (what `run`, `demo` and `bench loop`
call): anatomy -> C-arm -> plan -> robot + frame source (or the digital twin) -> registration
-> perception -> closed loop -> recording, rerun log, outcome.
"""

from __future__ import annotations

import gc
import itertools
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from navigator.errors import InputError
from navigator.loop import (LoopLimits, NavigationLoop, Outcome, floats_or_none,
                            node_points, second_plane_says)
from navigator.twin.rig import TwinSettings, truth_json

OPEN_LOOP = LoopLimits(correct_mm=math.inf, replan_mm=math.inf, max_deviation_mm=math.inf,
                       tip_lost_s=math.inf, no_frame_s=math.inf, max_blind_steps=10**9,
                       wrong_branch_mm=math.inf, align_mm=math.inf)


MIN_LUMEN_RADIUS_MM = 1.5  # under the narrowest vessel a route runs in (3-4 mm across)
REPLAN_BUDGET_S = 0.030  # the planner's share of the 50 ms replanning budget


@dataclass(frozen=True)
class RunConfig:
    """Everything one run needs (mm, degrees, s)."""

    anatomy: str = "classic"
    faces: int | None = None
    target: str = "RCCA"
    source: str = "sim"
    robot: str = "sim"
    record: Path | None = None
    rrd: Path | None = None
    connect: str | None = None
    landmarks: Path | None = None          # landmark pixels (JSON) for a live registration
    twin: TwinSettings = TwinSettings()
    registration_error_mm: float = 1.5     # simulated landmark error (twin only)
    seed: int = 0
    closed_loop: bool = True
    rotation: str = "steered"              # "steered" (navigator.steering) | "paper" (eq. wire_rotation)
    limits: LoopLimits = LoopLimits()
    replan_iterations: int = 20_000
    replan_budget_s: float | None = REPLAN_BUDGET_S  # wall-time deadline of a replan; None:
                                           # replan_iterations alone bound it, so twin runs
                                           # repeat exactly whatever the machine's load
    image_every: int = 2                   # rerun: log every k-th frame image
    # The C-arm view (LAO+/RAO-, cranial+/caudal-, deg). None: calibration/carm.toml's
    # (the live C-arm's). The twin's default is LAO 45, the clinical arch view: in A/P the
    # wire turning anterior into the branch ostia is foreshortened to a hook that
    # segment_wire takes for the catheter (measured: all 6 phantom/target runs lost the tip
    # at the arch top in A/P; 3 of 6 reached the goal in LAO 45, same code otherwise).
    view_deg: tuple[float, float] | None = None
    twin_view_deg: tuple[float, float] = (45.0, 0.0)
    # The twin's biplane: its second plane (deg), which confirms a goal and finds one the
    # main plane cannot tell (`navigator.loop`, second_view). None: one plane.
    twin_plane_b_deg: tuple[float, float] | None = (-45.0, 0.0)
    twin_biplane_tracking: bool = False    # every observed tip triangulated from both planes
                                           # (not only at the goal; `bench loop` mode
                                           # closed-biplane)
    # A live biplane's second plane: its frame source (a --source SPEC), its calibration
    # (a carm TOML in plane A's world: the shift centring plane A moves it too) and the
    # landmark pixels picked in its first frame. None: one plane.
    source_b: str | None = None
    calibration_b: Path | None = None
    landmarks_b: Path | None = None

    def check(self) -> None:
        """Refuse, before any planning or motion, a run that cannot start (InputError)."""
        if self.source == "sim" and self.robot != "sim":
            raise InputError("--source sim is the digital twin: it needs --robot sim")
        if self.source != "sim" and self.landmarks is None:
            raise InputError("a live run needs --landmarks FILE with the landmark pixels "
                             "of the first frame (JSON {label: [u, v]})")
        if self.source_b is not None:
            if self.source == "sim" or self.source_b == "sim":
                raise InputError("--source-b is a live biplane's second plane; the twin "
                                 "has its own (RAO 45; --one-plane turns it off)")
            if not self.closed_loop:
                raise InputError("--source-b needs the closed loop: the open loop (the "
                                 "paper's way) looks at nothing")
            missing = [opt for opt, v in (("--calibration-b FILE", self.calibration_b),
                                          ("--landmarks-b FILE", self.landmarks_b)) if v is None]
            if missing:
                raise InputError(f"--source-b needs {' and '.join(missing)}: plane B's C-arm "
                                 "calibration and the landmark pixels of its first frame")


@dataclass
class RunResult:
    outcome: Outcome
    plan: dict
    config: dict
    true_success: bool | None = None       # twin ground truth: true tip in the goal ball
    true_success_faces: bool | None = None  # ... nearest wall face a goal face (planner's)
    true_tip_error_mm: list = field(default_factory=list)
    final_true_tip_mm: list | None = None
    registration: dict | None = None
    stage_ms: dict = field(default_factory=dict)
    frames: int = 0
    record: str | None = None
    rrd: str | None = None

    def summary(self) -> dict:
        o = self.outcome
        lat = np.asarray(o.latencies_ms) if o.latencies_ms else np.zeros(0)
        return {
            "stop": o.stop, "reason": o.reason, "success": o.success,
            "true_success": self.true_success, "true_success_faces": self.true_success_faces,
            "steps": o.steps_executed,
            "corrections": o.corrections, "replans": o.replans, "commands": o.commands,
            "aligns": sum(d["kind"] == "align" for d in o.decisions), "catch_ups": o.catch_ups,
            "slack_pulls": o.slack_pulls, "aims": o.aims,
            "duration_s": round(o.duration_s, 3), "frames": self.frames,
            "latency_ms_median": round(float(np.median(lat)), 2) if lat.size else None,
            "latency_ms_max": round(float(lat.max()), 2) if lat.size else None,
            "latency_over_budget": int((lat > LATENCY_BUDGET_MS).sum()),
            "replan_ms_max": round(max(o.replan_ms), 2) if o.replan_ms else None,
            "stage_ms": {k: round(v, 2) for k, v in self.stage_ms.items()},
            "true_tip_error_mm_max": (round(float(max(self.true_tip_error_mm)), 3)
                                      if self.true_tip_error_mm else None),
            "record": self.record, "rrd": self.rrd,
        }


def route_view_points(anatomy, plan, target: str) -> np.ndarray:
    """(N, 3) mm the view is centred on: the planned route from its first contact to the
    target's distal landmark (the loop must see the tip all the way to the goal; framing
    the whole arch from the aortic root put the carotid goals at the detector's edge)."""
    from navigator.anatomy.model import canonical_label

    pts = [np.asarray([n.point for n in plan.nodes], float).reshape(-1, 3)]
    key = canonical_label(target) or target
    if key in anatomy.landmarks:
        pts.append(np.asarray(anatomy.landmarks[key][-1:], float))
    return np.vstack(pts)


def visible_landmarks(anatomy, carm, margin_px: float = 20.0) -> list[str]:
    """Landmark labels (not `model.UNSEEN`) whose first point projects inside the detector."""
    from navigator.anatomy.model import UNSEEN

    w, h = carm.detector_px
    out = []
    for label, pts in anatomy.landmarks.items():
        if label in UNSEEN:
            continue
        u, v = carm.project(pts[:1])[0]
        if margin_px <= u < w - margin_px and margin_px <= v < h - margin_px:
            out.append(label)
    return out


def picked_landmarks(anatomy, carm, error_mm: float, seed: int) -> dict[str, np.ndarray]:
    """label -> (3,) mm: the landmarks the twin's C-arm sees, each displaced by `error_mm`
    in a random direction (annotation and picking error)."""
    rng = np.random.default_rng(seed)
    labels = visible_landmarks(anatomy, carm)
    if len(labels) < 2:
        raise InputError("fewer than 2 landmarks are visible to the C-arm; cannot register")
    out = {}
    for lab in labels:
        d = rng.normal(size=3)
        out[lab] = anatomy.landmarks[lab][0] + error_mm * d / np.linalg.norm(d)
    return out


def simulated_registration(anatomy, carm, error_mm: float, seed: int):
    """Register from the picked landmarks (`picked_landmarks`) as the C-arm sees them:
    returns (Registration, pixels)."""
    from navigator.registration import register_from_pixels

    pixels = {lab: carm.project(p[None])[0]
              for lab, p in picked_landmarks(anatomy, carm, error_mm, seed).items()}
    return register_from_pixels(carm, anatomy, pixels), pixels


def simulated_biplane_registration(anatomy, carm_a, carm_b, error_mm: float, seed: int):
    """The same picked landmarks seen by both planes of the twin's biplane
    (`registration.register_biplane`)."""
    from navigator.registration import landmark_point, register_biplane

    picked = picked_landmarks(anatomy, carm_a, error_mm, seed)
    labels = tuple(picked)
    P = np.asarray([picked[lab] for lab in labels])
    return register_biplane(carm_a, carm_b, [landmark_point(anatomy, lab) for lab in labels],
                            carm_a.project(P), carm_b.project(P), labels=labels)


def second_plane(cfg: RunConfig, anatomy, carm, twin, shift, pixels: dict):
    """The biplane's second plane (`perception.SecondView`, its `session` record set), or
    None: the twin's (closed loop, twin_plane_b_deg) or a live one (cfg.source_b; its
    calibration moved by `shift` (3,) mm, the table shift that centred plane A `carm`; the
    biplane registration from plane A's landmark `pixels` and plane B's)."""
    from navigator.perception import SecondView

    if not cfg.closed_loop:  # the paper's open loop looks at nothing
        return None
    if twin is not None and cfg.twin_plane_b_deg is not None:
        plane_b = carm.with_view(*map(float, cfg.twin_plane_b_deg))
        biplane = simulated_biplane_registration(anatomy, carm, plane_b,
                                                 cfg.registration_error_mm, cfg.seed)
        view, extra = SecondView(twin.plane(plane_b), carm, plane_b, biplane), {}
    elif twin is None and cfg.source_b is not None:
        from navigator.imaging.carm import load_carm
        from navigator.imaging.sources import open_source
        from navigator.registration import read_landmark_pixels, register_biplane_from_pixels

        b = load_carm(cfg.calibration_b)
        plane_b = replace(b, isocentre_mm=tuple(float(x) for x in np.add(b.isocentre_mm, shift)))
        pixels_b = read_landmark_pixels(cfg.landmarks_b)
        biplane = register_biplane_from_pixels(carm, plane_b, anatomy, pixels, pixels_b)
        view = SecondView(open_source(cfg.source_b), carm, plane_b, biplane)
        extra = {"source": cfg.source_b,
                 "landmark_pixels": {k: floats_or_none(v) for k, v in pixels_b.items()}}
    else:
        return None
    view.session = {"carm": plane_b.to_dict(), "registration": biplane.to_dict(), **extra}
    return view


def goal_sphere(anatomy, target: str) -> tuple[np.ndarray, float]:
    """((3,) mm, mm): the target's goal region as `navigator.anatomy.regions` defines it
    around a one-point landmark (its distal point): the ball of radius d_wall + the local
    vessel radius, d_wall the point's distance to the nearest wall."""
    from navigator.anatomy.model import canonical_label
    from navigator.anatomy.regions import local_radius
    from navigator.geometry import closest_points
    from navigator.planning.planner import context

    key = canonical_label(target) or target
    c = np.asarray(anatomy.landmarks[key][-1], float)
    _q, _f, d_wall = closest_points(context(anatomy).S, c[None])
    r = float(local_radius(anatomy, c))
    r = r if math.isfinite(r) else float(np.asarray(d_wall)[0])
    return c, float(np.asarray(d_wall)[0]) + r


GOAL_MARGIN_MM = 1.5  # the loop sees the tip in the goal this far inside its image (the
                      # registration error, 1-2 mm, shifts the projected goal)


def goal_checker(anatomy, target: str, registration, carm, margin_mm: float = GOAL_MARGIN_MM):
    """at_goal(tip_mm, tip_px): the tip's image lies inside the projected goal ball
    (`goal_sphere`) by `margin_mm` (mm at the isocentre; at least 1 mm radius left)."""
    c, radius = goal_sphere(anatomy, target)
    goal_px = registration.project(carm, c[None])[0]
    mmpp = float(carm.mm_per_px_at_isocentre)
    tol = max(1.0, radius - margin_mm)

    def at_goal(tip_mm, tip_px) -> bool:
        if tip_px is None:
            return False
        return bool(np.linalg.norm(np.asarray(tip_px, float) - goal_px) * mmpp <= tol)

    return at_goal


GOAL_REFUTED_MM = 2.0  # a tip the two planes put this far outside the goal ball is not in it
                       # (the registration's 1-2 mm error moves both planes' rays alike)


def second_view_checker(anatomy, target: str, view, margin_mm: float = GOAL_MARGIN_MM,
                        refuted_mm: float = GOAL_REFUTED_MM):
    """second_view(obs) -> dict for the loop: the tip triangulated from both planes
    (`perception.SecondView`) against the goal ball (`goal_sphere`): "goal" inside it by
    `margin_mm`, "not_goal" more than `refuted_mm` outside it, else "unsure". Planes that
    disagree (their rays pass apart) still refute a goal whose projection, a disk in plane
    B, the tip's image there lies `refuted_mm` outside (a point in a ball projects into
    its disk in every view). The report carries the goal's centre ("goal_mm") and radius
    for the loop's correction towards it (`navigator.loop.goal_lag_correction_mm`).
    frame_b: plane B's frame to judge (replay: the recorded one) instead of its next."""
    c, radius = goal_sphere(anatomy, target)
    goal_px_b = view.registration.project(view.carm_b, c[None])[0]
    mmpp_b = float(view.carm_b.mm_per_px_at_isocentre)

    def second_view(obs, frame_b=None) -> dict:
        d_a = obs.meta.get("tip_direction")
        seen = (view.look(obs.tip_px, obs.tip_mm, at=obs.timestamp, tip_direction=d_a)
                if frame_b is None else view.judge(frame_b, obs.tip_px, obs.tip_mm, d_a))
        truth = (seen.get("truth") or {}).get("guidewire_tip")
        px_b = seen.get("tip_px_b")
        off_b = (None if px_b is None else
                 float(np.linalg.norm(np.asarray(px_b) - goal_px_b)) * mmpp_b)
        outside_disk_b = off_b is not None and off_b > radius + refuted_mm
        out = {"found": seen["found"], "reason": seen["reason"],
               "plane_b_frame": seen.get("frame_index", -1), "tip_px_b": floats_or_none(px_b),
               "gap_mm": seen.get("gap_mm"), "goal_radius_mm": radius,
               "plane_b_goal_offset_mm": off_b, "goal_mm": floats_or_none(c),
               "verdict": "not_goal" if outside_disk_b else "unsure",
               "true_tip_mm": floats_or_none(truth)}  # logged only: no decision reads it
        if not seen["found"]:
            return out
        out["tip_direction"] = floats_or_none(seen.get("tip_direction"))
        d = float(np.linalg.norm(seen["tip_mm"] - c))
        verdict = ("goal" if d <= max(1.0, radius - margin_mm) else
                   "not_goal" if d > radius + refuted_mm else "unsure")
        return {**out, "verdict": verdict, "tip_mm": floats_or_none(seen["tip_mm"]),
                "goal_distance_mm": d}

    return second_view


def shared_ostium_of(anatomy, target: str):
    """`phantoms.shared_ostium` of a built-in phantom; for a mesh `regions.shared_ostium`
    (its `common_origin` landmark; None without one): the loop's aim and probes there."""
    from navigator.anatomy.phantoms import PHANTOMS, shared_ostium
    from navigator.anatomy.regions import shared_ostium as from_landmarks

    if anatomy.name not in PHANTOMS or not anatomy.source.startswith(f"phantom:{anatomy.name}:"):
        return from_landmarks(anatomy, target)
    return shared_ostium(anatomy.name, target)


def in_detector(carm, px, margin_px: float) -> np.ndarray:
    """(N,) bool (or a bool for one (2,) pixel): inside the detector, `margin_px` from its edge."""
    w, h = carm.detector_px
    p = np.asarray(px, float)
    return ((p[..., 0] >= margin_px) & (p[..., 0] < w - margin_px)
            & (p[..., 1] >= margin_px) & (p[..., 1] < h - margin_px))


def route_in_view(carm, registration, points, margin_px: float = 10.0) -> bool:
    """Every route point (N,3) mm projects inside the detector, `margin_px` from its edge."""
    px = registration.project(carm, np.asarray(points, float).reshape(-1, 3))
    return bool(np.all(in_detector(carm, px, margin_px)))


def observability(carm, min_exposed_mm: float = LoopLimits.min_exposed_mm,
                  margin_px: float = 10.0):
    """observable(expected_px, axes): the node projects into the detector and the wire
    sticks out of the catheter by at least `min_exposed_mm` (else it cannot be segmented)."""
    def observable(px, axes) -> bool:
        exposed = axes["guidewire_insertion_mm"] - axes["catheter_insertion_mm"]
        return bool(in_detector(carm, px, margin_px) and exposed >= min_exposed_mm)

    return observable


# The first plan's route is framed at least this far inside the detector's edge (px, 16 mm
# at the isocentre): a tip following a route along the edge leaves the view and comes back
# until the loop holds "tip lost" (classic RCCA 42: a 306 mm plan down the ascending aorta
# and back, framed 38 px from the edge).
FRAME_MARGIN_PX = 80.0


def frames_with_margin(carm, points, margin_px: float = FRAME_MARGIN_PX) -> bool:
    """The points (N,3) mm, the view centred on them (`CArm.centred_on`), all project at
    least `margin_px` inside the detector."""
    pts = np.asarray(points, float).reshape(-1, 3)
    c = carm.centred_on(pts)
    return bool(np.all(in_detector(c, c.project(pts), margin_px)))


def near_edge(carm, margin_px: float = 40.0):
    """near(px): the pixel lies within `margin_px` of the detector's edge (or outside it)."""
    return lambda px: not bool(in_detector(carm, px, margin_px))


def node_radii(anatomy, points: np.ndarray) -> np.ndarray:
    """(N,) mm: the local vessel radius at each point (N,3) (`regions.local_radius`: half
    the chord across the lumen from the nearest wall point), batched on the compiled
    surface; on a wall crease measured along the smoothed normal (`lumen_chords`). NaN
    where the chord meets no wall (an open end)."""
    return lumen_chords(anatomy, points)[0]


def lumen_chords(anatomy, points: np.ndarray) -> tuple[np.ndarray, ...]:
    """((N,) mm, (N,3), (N,) bool, (N,) int): half the chord across the lumen from each
    point's (N,3) nearest wall point q, the chord's unit direction from q, whether it was
    measured on a crease, and q's face. Along q -> point for a point on the lumen side of q's face, else along
    the face's inward normal; where that half-chord is under MIN_LUMEN_RADIUS_MM or meets
    no wall (q on a crease of a coarse mesh: the normal leaves the lumen through the next
    face), along the inward normal smoothed over the corners (`Anatomy.vertex_normals`);
    NaN when that fails too."""
    from trimesh.triangles import points_to_barycentric

    from navigator.geometry import closest_points, ray_hits
    from navigator.planning.planner import context

    S = context(anatomy).S
    P = np.asarray(points, float).reshape(-1, 3)
    if len(P) == 0:
        return np.zeros(0), np.zeros((0, 3)), np.zeros(0, bool), np.zeros(0, int)
    Q, face, d = closest_points(S, P)
    face = np.asarray(face, int)
    n = np.asarray(anatomy.face_normals, float)[face]
    inside = (d > 1e-6) & (np.einsum("ij,ij->i", P - Q, n) < 0)  # lumen side of its face
    U = np.where(inside[:, None], (P - Q) / np.maximum(d, 1e-12)[:, None], -n)
    t, _f, _q = ray_hits(S, Q, U, skip_faces=face)
    r = np.where(np.isfinite(t), 0.5 * t, np.where(d > 0, d, np.nan))
    crease = ~(r >= MIN_LUMEN_RADIUS_MM)
    if crease.any():
        f = face[crease]
        w = points_to_barycentric(anatomy.triangles[f], Q[crease])
        m = -np.einsum("ij,ijk->ik", w, anatomy.vertex_normals[anatomy.faces[f]])
        U[crease] = m / np.maximum(np.linalg.norm(m, axis=1), 1e-12)[:, None]
        t, _f, _q = ray_hits(S, Q[crease], U[crease], skip_faces=f)
        r[crease] = np.where(0.5 * t >= MIN_LUMEN_RADIUS_MM, 0.5 * t, np.nan)
    return r, U, crease, face


def true_in_goal(anatomy, target: str, tip_mm: np.ndarray) -> bool:
    """Ground truth: the true tip lies in the target's goal ball (`goal_sphere`, the
    regions' semantics applied to the tip; the nearest-goal-face test, `true_in_goal_faces`,
    depends on the mesh: the phantoms' long sliver faces put "goal" faces 30 mm short)."""
    c, radius = goal_sphere(anatomy, target)
    return bool(np.linalg.norm(np.asarray(tip_mm, float) - c) <= radius)


def nearest_face_in(anatomy, target: str, region: str):
    """in_region(point (3,) mm) -> bool: the point's nearest wall face lies in the planner's
    `region` ("goal" or "avoid") for `target`."""
    from navigator.geometry import closest_points
    from navigator.planning.planner import context

    ctx = context(anatomy)
    goal, avoid = ctx.masks_for(anatomy, target.upper(), None)
    mask = {"goal": goal, "avoid": avoid}[region]

    def in_region(p) -> bool:
        _q, face, _d = closest_points(ctx.S, np.asarray(p, float).reshape(1, 3))
        return bool(mask[int(np.asarray(face)[0])])

    return in_region


def true_in_goal_faces(anatomy, target: str, tip_mm: np.ndarray) -> bool:
    """Ground truth as the planner sees it: the tip's nearest wall face is a goal face."""
    return nearest_face_in(anatomy, target, "goal")(tip_mm)


def wrong_branch_checker(anatomy, target: str):
    """in_wrong_branch(tip_mm (3,)) -> bool: the tip's nearest wall face lies in an avoid
    region (a branch not on the way to `target`, its ostium included): no route starts there."""
    return nearest_face_in(anatomy, target, "avoid")


def _wall_point(anatomy, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((3,) mm, (3,) unit): the wall point nearest p and its face's outward normal."""
    from navigator.geometry import closest_points
    from navigator.planning.planner import context

    S = context(anatomy).S
    q, face, _d = closest_points(S, np.asarray(p, float)[None])
    return q[0], S.normals[int(face[0])]


def inside_point(anatomy, p: np.ndarray, depth_mm: float = 1.0) -> np.ndarray:
    """The point `depth_mm` inside the lumen from the wall point nearest p (a back-projected
    tip with registration error may lie just outside the wall)."""
    q, normal = _wall_point(anatomy, p)
    return q - depth_mm * normal


def replan_start(anatomy, tip_mm: np.ndarray, direction: np.ndarray,
                 max_flight_mm: float | None = None) -> np.ndarray:
    """(3,) mm: where a replan starts from a back-projected tip (on or near the wall):
    `inside_point`, so the planner's start node is the first wall contact along
    `direction` (the route's), unless that contact lies more than max_flight_mm (default
    REPLAN_MAX_FLIGHT_MM) ahead; then the tip's own wall point, where the start node snaps."""
    from navigator.planning.planner import context
    from navigator.planning.start import start_node

    limit = REPLAN_MAX_FLIGHT_MM if max_flight_mm is None else max_flight_mm
    wall, normal = _wall_point(anatomy, tip_mm)
    p = wall - normal  # `inside_point`: 1 mm inside
    try:
        q, _f, _n = start_node(context(anatomy).S, p, direction)
    except InputError:  # the axis leaves through an open end: the wall point, as below
        q = None
    if q is not None and float(np.linalg.norm(q - p)) <= limit:
        return p
    return wall


def replanner(anatomy, cfg: "RunConfig", zero_bend_direction, accept=None):
    """replan(tip_mm (3,), direction (3,)) -> execution plan dict, or None when no route
    leaves from there: `make_plan` from `replan_start` within the run's replan budget. The
    k-th call (k = 0, 1, ...) plans with seeds cfg.seed + 1 + k REPLAN_SEED_STRIDE, so
    replans from nearby tips try other routes; a new run repeats them."""
    seeds = itertools.count(cfg.seed + 1, REPLAN_SEED_STRIDE)

    def replan(start_mm, direction):
        seed = next(seeds)
        try:
            start = replan_start(anatomy, start_mm, direction)
            p = make_plan(anatomy, cfg.target, seed, start, direction, cfg.replan_iterations,
                          attempts=REPLAN_ATTEMPTS, more_attempts=0,
                          budget_s=cfg.replan_budget_s, accept=accept)
        except InputError:
            return None
        if not p.success:
            return None
        return execution_plan(p, cfg.rotation, zero_bend_direction, anatomy)

    return replan


def path_excursion_mm(anatomy, points: np.ndarray, samples: int = 24) -> np.ndarray:
    """(N-1,) mm: how far each straight segment between consecutive plan nodes leaves the
    lumen (0: inside; the deepest sample outside the wall otherwise)."""
    from navigator.geometry import closest_points, contains_points
    from navigator.planning.planner import context

    S = context(anatomy).S
    P = np.asarray(points, float)
    if len(P) < 2:
        return np.zeros(0)
    t = np.linspace(0.0, 1.0, samples)[1:-1]
    seg = (P[:-1, None, :] * (1 - t)[None, :, None] + P[1:, None, :] * t[None, :, None])
    flat = seg.reshape(-1, 3)
    inside = np.asarray(contains_points(S, flat), bool)
    _q, _f, d = closest_points(S, flat)
    depth = np.where(inside, 0.0, np.asarray(d, float))
    return depth.reshape(len(P) - 1, -1).max(axis=1)


# A plan whose straight segments leave the lumen by more than this is not executed: the
# tools cannot pass through the wall (the planner's launch check can miss thin walls; e.g.
# classic RCCA seed 0 launches 13.6 mm through tissue from the LCCA into the RCCA).
MAX_EXCURSION_MM = 1.0
PLAN_ATTEMPTS = 4
PLAN_MORE_ATTEMPTS = 8  # when none of the first PLAN_ATTEMPTS passes: up to this many more
REPLAN_ATTEMPTS = 2  # seeds per replan (within replan_budget_s: the replan budget is 50 ms)
REPLAN_SEED_STRIDE = 1_000_003  # between the seeds of consecutive replans (`replanner`)
# A replan's start node is the first wall contact along the route's direction from the tip
# (the wire flies until it touches the wall), unless that is farther than this: then the
# tip's own wall point (classic LCCA 97 on the twin: from a tip at the BCA's origin the
# contact lay 66 mm up the RCCA, and the plan came back down from there in one 100 mm step)
REPLAN_MAX_FLIGHT_MM = 40.0
LATENCY_BUDGET_MS = 50.0  # frame arrival to command out (issue: per-frame latency budget)
PLAN_CHUNK = 1000        # iterations grown between two looks at the deadline


def plan_by(deadline: float | None, anatomy, target: str, start_point, start_direction,
            params):
    """`planner.plan` without robot steps, grown in chunks of PLAN_CHUNK iterations (the
    tree continued) until a path, params.max_iterations, or time.perf_counter() passing
    `deadline` (None: one go)."""
    from navigator.planning.planner import plan

    if deadline is None:
        return plan(anatomy, target, start_point, start_direction, params, with_steps=False)
    p, done = None, 0
    while True:
        n = min(PLAN_CHUNK, params.max_iterations - done)
        p = plan(anatomy, target, start_point, start_direction,
                 replace(params, max_iterations=n), tree=None if p is None else p.tree,
                 with_steps=False)
        done += n
        if p.success or done >= params.max_iterations or time.perf_counter() >= deadline:
            return p


def make_plan(anatomy, target: str, seed: int, start_point=None, start_direction=None,
              max_iterations: int = 60_000, attempts: int = PLAN_ATTEMPTS,
              budget_s: float | None = None, accept=None,
              more_attempts: int = PLAN_MORE_ATTEMPTS, grown: dict | None = None):
    """The shortest of the planner's plans for seeds seed + 7919 i (i < attempts) whose
    segments stay inside the lumen (within MAX_EXCURSION_MM): RRT paths wander, and a rod
    pushed from the groin follows the shortest route far better than a detour over the
    arch's walls. If none passes, up to `more_attempts` further seeds until one does; if
    none does, the least bad one with `success` False. Every tried seed
    (excursion, length) is in `plan.stats["feasibility"]`. budget_s: stop trying (and
    growing) once this much wall time has passed (replanning). accept(plan) -> bool: a
    further test a plan must pass (replanning: its route stays in the C-arm's view).
    grown: {seed: plan} of plans already grown from the same start, reused and filled in."""
    from navigator.kinematics import plan_steps
    from navigator.planning.planner import PlannerParams

    deadline = None if budget_s is None else time.perf_counter() + budget_s
    tried, best, worst_ok = [], None, None    # best: (length, plan); worst_ok: (excursion, plan)
    p = None
    for i in range(max(1, attempts) + max(0, more_attempts)):
        if i > 0 and deadline is not None and time.perf_counter() >= deadline:
            break
        if i >= attempts and best is not None:
            break
        s = seed + 7919 * i
        p = None if grown is None else grown.get(s)
        if p is None:
            p = plan_by(deadline, anatomy, target, start_point, start_direction,
                        PlannerParams(seed=s, max_iterations=max_iterations))
        if grown is not None:
            grown[s] = p
        if not p.success:
            tried.append({"seed": s, "success": False})
            continue
        ex = path_excursion_mm(anatomy, [n.point for n in p.nodes])
        worst = float(ex.max()) if len(ex) else 0.0
        length = float(p.path_length_mm)
        ok = accept is None or bool(accept(p))
        tried.append({"seed": s, "excursion_mm": round(worst, 3), "length_mm": round(length, 1),
                      "segment": int(ex.argmax()) if len(ex) else -1, "accepted": ok})
        if not ok:
            continue
        if worst <= MAX_EXCURSION_MM:
            if best is None or length < best[0]:
                best = (length, p)
        elif worst_ok is None or worst < worst_ok[0]:
            worst_ok = (worst, p)
    if best is not None:
        p = best[1]
    elif worst_ok is not None:
        p = replace(worst_ok[1], success=False, reason=f"every plan tried leaves the lumen "
                    f"by more than {MAX_EXCURSION_MM} mm: {tried}")
    elif p is not None and p.success:  # every feasible plan was refused by `accept`
        p = replace(p, success=False, reason=f"no plan tried passed the acceptance test: {tried}")
    # robot steps (eq. d_g, d_c, phi) for the kept plan only: they cost ~1.3 ms a plan
    return replace(p, steps=tuple(plan_steps(p.nodes)),
                   stats={**(p.stats or {}), "feasibility": tried})


def first_plan(anatomy, target: str, seed: int, carm, margin_px: float = FRAME_MARGIN_PX):
    """`make_plan` refusing routes the view (`carm`, centred on the route) cannot frame
    `margin_px` inside the detector (`frames_with_margin`); when none passes, the best plan
    regardless."""
    grown: dict = {}  # the fallback looks again at the plans grown, not grows them again
    p = make_plan(anatomy, target, seed, accept=lambda q: frames_with_margin(
        carm, route_view_points(anatomy, q, target), margin_px), grown=grown)
    return p if p.success else make_plan(anatomy, target, seed, grown=grown)


def lumen_centres(anatomy, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((N,3) mm, (N,) mm): the lumen centre beside each wall contact point (N,3) of a
    route (the contact moved along the inward wall normal by the local radius,
    `lumen_chords`) and that radius."""
    from navigator.planning.planner import context

    P = np.asarray(points, float).reshape(-1, 3)
    r, U, crease, face = lumen_chords(anatomy, P)
    r0 = r.copy()
    for i in np.flatnonzero(~np.isfinite(r0)):  # no chord even on the smoothed normal
        v = r0[max(0, i - 3):i + 4]
        r[i] = np.median(v[np.isfinite(v)]) if np.isfinite(v).any() else 0.0
    # a contact at a branch ostium measures its chord into the branch: cap each radius by
    # the median of its neighbours' (+-3 nodes)
    med = np.array([np.median(r[max(0, i - 3):i + 4]) for i in range(len(r))])
    r = np.minimum(r, med)
    n = context(anatomy).S.normals[face]
    n[crease] = -U[crease]
    return P - r[:, None] * n, r


def execution_plan(plan, rotation: str, zero_bend_direction, anatomy=None) -> dict:
    """The plan dict the loop executes: its steps' rotations steered or the paper's; with
    `anatomy`, every node also carries its lumen "centre" and "radius_mm" (the loop's
    corridor, the steering's path)."""
    from navigator.steering import steered_plan

    import copy

    d = copy.deepcopy(plan) if isinstance(plan, dict) else plan.to_dict()  # ours to change
    if anatomy is not None:
        centres, radii = lumen_centres(anatomy, node_points(d))
        for node, c, r in zip(d["nodes"], centres, radii):
            node["centre"] = [float(x) for x in c]
            node["radius_mm"] = float(r)
    if rotation == "steered":
        d = steered_plan(d, zero_bend_direction, copy=False)
    elif rotation != "paper":
        raise InputError(f"rotation {rotation!r}: use 'steered' or 'paper'")
    if anatomy is not None and d.get("target"):
        d = with_approach(d, anatomy)
    return d


def with_approach(d: dict, anatomy, step_mm: float = 3.0) -> dict:
    """The plan with "approach" nodes and steps appended from its last lumen centre on to the
    target's distal landmark (both tools inserted further, roll unchanged), when that is
    more than `step_mm` on and the straight way there stays in the lumen: the planner stops
    at the first goal face, which on a coarse mesh can lie far short of the goal region the
    loop must see the tip in."""
    from navigator.anatomy.model import canonical_label
    from navigator.anatomy.regions import local_radius

    key = canonical_label(d["target"]) or d["target"]
    if key not in anatomy.landmarks or not d["steps"]:
        return d
    goal = np.asarray(anatomy.landmarks[key][-1], float)
    last = np.asarray(d["nodes"][-1].get("centre") or d["nodes"][-1]["point"], float)
    dist = float(np.linalg.norm(goal - last))
    if dist <= step_mm or path_excursion_mm(anatomy, [last, goal]).max() > MAX_EXCURSION_MM:
        return d
    n = math.ceil(dist / step_mm)
    r = float(local_radius(anatomy, goal))
    r = r if math.isfinite(r) else float(d["nodes"][-1].get("radius_mm", 0.0))
    base = dict(d["steps"][-1]["absolute"])
    follows = (d.get("execution") or {}).get("follow_gap_mm") is not None
    prev = dict(base)
    for i in range(1, n + 1):
        p = last + (goal - last) * i / n
        d["nodes"].append({"point": [float(x) for x in p], "centre": [float(x) for x in p],
                           "radius_mm": r, "normal": [0.0, 0.0, 0.0], "face": -1,
                           "primitive": "approach"})
        ab = dict(base)
        ab["guidewire_insertion_mm"] = base["guidewire_insertion_mm"] + dist * i / n
        if follows:
            ab["catheter_insertion_mm"] = base["catheter_insertion_mm"] + dist * i / n
        d["steps"].append({"index": len(d["steps"]), "primitive": "approach", "absolute": ab,
                           "relative": {a: ab[a] - prev[a] for a in ab}})
        prev = ab
    return d


MAX_PENDING = 6  # frames held back from the recording at most (while the loop coasts)


class _Sinks:
    """Fans loop events and frames out to the recording and the rerun log."""

    def __init__(self, writer, logger, carm, registration, loop_ref: list, clock):
        self.writer, self.logger = writer, logger
        self.carm, self.registration = carm, registration
        self.loop_ref = loop_ref
        self.t0 = clock()
        self.true_errors: list[float] = []
        self.last_truth: dict | None = None
        self.frames = 0
        self.stage_ms: dict[str, list] = {}
        self.pending: list[tuple] = []

    def event(self, ev: dict) -> None:
        if ev.get("type") == "plan":  # queued: the replan's budget is the command's
            self._plan(ev)
            return
        if self.writer is not None:
            self.writer.append_event(ev)
        if self.logger is not None and ev.get("type") in ("state", "decision", "replan",
                                                          "second_view"):
            t = ev["t"] - self.t0
            if ev["type"] == "decision":
                d = ev["decision"]
                text = f"step {d['step']}: {d['kind']}: {d['reason']}"
                level = "WARN" if d["kind"] in ("hold", "replan", "correct") else "INFO"
            elif ev["type"] == "second_view":
                text = f"{ev['why']}: {second_plane_says(ev)}"
                level = "WARN" if ev["verdict"] == "not_goal" else "INFO"
            else:
                text, level = f"{ev['type']}: {ev.get('state', '')} {ev.get('reason', '')}", "INFO"
            self.logger.log_state(t, text, level)
            if ev["type"] == "decision" and math.isfinite(ev["decision"]["deviation_mm"]):
                self.logger.log_scalars(t, {"error/tracking_mm": ev["decision"]["deviation_mm"]})
        if self.logger is not None and ev.get("type") == "command":
            self.logger.log_axes(ev["t"] - self.t0, command=ev["axes"])

    def _plan(self, ev: dict) -> None:
        """A new plan in force ("plan": the loop's, old route spliced in front)."""
        if self.writer is not None:
            self.later(self.writer.append_event, ev)
        if self.logger is not None:
            plan = ev["plan"]
            self.later(self.logger.log_plan, node_points(plan),
                       [n.get("primitive", "") for n in plan["nodes"]], None, None,
                       ev["t"] - self.t0, ev["plan_id"])

    def frame(self, frame, det, track, tip_mm, timings) -> None:
        """Take a frame's results; the recording and rerun work waits for `drain` (after
        the next command is sent: it must not delay the command)."""
        loop = self.loop_ref[0] if self.loop_ref else None
        truth = frame.meta.get("truth")
        node = None if loop is None else loop.state.step + 1
        for k, v in timings.items():
            self.stage_ms.setdefault(k, []).append(v)
        if truth is not None and loop is not None:
            k = min(node, len(loop.points) - 1)
            contact = loop.contacts[k]  # the paper's metric: against the planned contact node
            self.true_errors.append(float(np.linalg.norm(truth["guidewire_tip"] - contact)))
            self.last_truth = truth
        self.frames += 1
        tracker = {"state": track.status, "tip_px": track.position.tolist(),
                   "tip_mm": None if tip_mm is None else list(map(float, tip_mm)),
                   "cov_px2": track.covariance.tolist()}
        self.later(self._log_frame, frame, det, tracker, tip_mm, timings, node, self.frames,
                   0 if loop is None else loop.plan_id,
                   None if loop is None else loop.points_px)
        if len(self.pending) >= MAX_PENDING:  # bounds what a crash (kill -9) can lose
            self.drain()

    def frame_b(self, frame, det) -> None:
        """A frame of the biplane's second plane judged at a look: recorded (`frames_b/`)
        and logged (`fluoro_b`) at the next `drain`."""
        self.later(self._log_frame_b, frame, det)

    def _log_frame_b(self, frame, det) -> None:
        if self.writer is not None:
            self.writer.write_frame(int(frame.meta.get("index", -1)), frame.timestamp,
                                    frame.image, plane="b")
        if self.logger is not None:
            self.logger.log_frame(frame.timestamp - self.t0, frame.image, detection=det,
                                  plane="b")

    def later(self, fn: Callable, *args) -> None:
        """Queue recording/logging work for the next `drain` (kept in order)."""
        self.pending.append((fn, args))

    def drain(self) -> None:
        """Do the work queued since the last drain, in order."""
        while self.pending:
            fn, args = self.pending.pop(0)
            fn(*args)

    def _log_frame(self, frame, det, tracker, tip_mm, timings, node, n, plan_id,
                   plan_px) -> None:
        t = frame.timestamp - self.t0
        truth = frame.meta.get("truth")
        index = frame.meta.get("index", n)
        if self.writer is not None:
            from navigator.recording import frame_event

            rel = self.writer.write_frame(index, frame.timestamp, frame.image)
            self.writer.append_event(frame_event(
                index, frame.timestamp, frame=rel, detection=det, tracker=tracker,
                plan_id=plan_id, node_index=node, latency_ms=timings,
                truth=None if truth is None else truth_json(truth),
                after_motion=frame.meta.get("after_motion")))
        if self.logger is not None:
            self.logger.log_frame(t, frame.image, detection=det, plan_px=plan_px, frame=n,
                                  truth_px=None if truth is None else truth.get("centerline_px"))
            self.logger.log_latency(t, timings, frame=n)
            if tip_mm is not None:
                self.logger.log_tip(t, tip_mm, None, frame=n)
            if truth is not None:
                self.logger.log_true_wire(t, truth["guidewire"], truth["catheter"], frame=n)


class IdleGC:
    """Garbage collection off the frame-to-command path: during the loop automatic collection
    is off (a full pass stalls a frame by up to 50 ms) and `step` collects while the robot
    moves, the youngest generation every call and everything every `full_every` calls.
    Objects made before the loop are frozen out of the scans."""

    def __init__(self, full_every: int = 50):
        self.full_every, self.n, self.was_enabled = full_every, 0, True

    def __enter__(self) -> "IdleGC":
        gc.collect()
        gc.freeze()
        self.was_enabled = gc.isenabled()
        gc.disable()
        return self

    def step(self) -> None:
        self.n += 1
        gc.collect(2 if self.n % self.full_every == 0 else 0)

    def __exit__(self, *exc) -> None:
        gc.unfreeze()
        if self.was_enabled:
            gc.enable()


def warm_up_perception(carm, samples=()) -> None:
    """Segment synthetic frames of the detector's size (8- and 16-bit: empty, a catheter with
    a wire beyond it, the wire's tip at the border, the tool crossing itself) and `samples`
    (real frames, e.g. the twin's first) so compiled kernels load before the first real frame
    is timed (a kernel's first call costs 10-70 ms)."""
    import cv2

    from navigator.imaging.segment import segment_wire, warm_up_branch_search

    warm_up_branch_search()
    w, h = carm.detector_px
    mmpp = float(carm.mm_per_px_at_isocentre)
    r = lambda mm: max(1, int(round(mm / mmpp / 2)))  # noqa: E731 (px radius of a tool)
    base = np.full((h, w), 0.8, np.float32)
    frames = [base]
    for tip in ((w // 2 + w // 10, h // 3), (w // 2 + w // 10, 2), (w // 3, h // 2 + h // 10)):
        f = base.copy()
        cv2.line(f, (w // 2, h - 1), (w // 2, h // 2), 0.3, 2 * r(2.0))
        cv2.line(f, (w // 2, h // 2), tip, 0.45, 2 * r(0.9))
        frames.append(f)
    for f in frames:
        for top, dtype in ((255, np.uint8), (65535, np.uint16)):
            segment_wire((f * top).astype(dtype), mmpp)
    for img in samples:
        segment_wire(img, mmpp)


def run_navigation(cfg: RunConfig, progress=None) -> RunResult:
    """One run from anatomy to outcome; the robot is held on every stop but the goal."""
    from navigator.anatomy import load
    from navigator.imaging.carm import load_carm
    from navigator.perception import Perception
    from navigator.recording import RecordingWriter, anatomy_reference
    from navigator.viz import RunLogger, default_blueprint

    cfg.check()
    say = progress or (lambda msg: None)
    anatomy = load(cfg.anatomy, faces=cfg.faces)
    carm = load_carm()
    view = cfg.view_deg if cfg.view_deg is not None else (
        cfg.twin_view_deg if cfg.source == "sim" else None)
    if view is not None:
        carm = carm.with_view(*map(float, view))
    say(f"planning {cfg.anatomy} -> {cfg.target.upper()}")
    plan0 = first_plan(anatomy, cfg.target, cfg.seed, carm)
    if not plan0.success:
        raise InputError(f"no plan to {cfg.target}: {plan0.reason}")
    carm_uncentred, carm = carm, carm.centred_on(route_view_points(anatomy, plan0, cfg.target))
    twin = None
    sim = cfg.source == "sim"
    if sim:
        from navigator.twin.rig import DigitalTwin

        start = np.asarray(plan0.start_point)
        pre = float(np.linalg.norm(np.asarray(plan0.nodes[0].point) - start))
        twin = DigitalTwin(anatomy, carm, start, np.asarray(plan0.start_direction), pre,
                           replace(cfg.twin, seed=cfg.seed))
        robot, source = twin.robot, twin.source()
        zero_bend = twin.params.zero_bend_direction
    else:
        from navigator.imaging.sources import open_source
        from navigator.robot.base import DryRunRobot, open_robot
        from navigator.twin.params import load_twin_params

        robot = DryRunRobot() if cfg.robot == "none" else open_robot(cfg.robot)
        source = open_source(cfg.source)
        zero_bend = load_twin_params("perfect").zero_bend_direction
    exec_plan = execution_plan(plan0, cfg.rotation, zero_bend, anatomy)
    writer = logger = sinks = view_b = None
    loop_ref: list = []
    try:
        robot.connect()
        if sim:
            registration, pixels = simulated_registration(anatomy, carm, cfg.registration_error_mm,
                                                          cfg.seed)
        else:
            from navigator.registration import read_landmark_pixels, register_from_pixels

            pixels = read_landmark_pixels(cfg.landmarks)
            registration = register_from_pixels(carm, anatomy, pixels)
        view_b = second_plane(cfg, anatomy, carm, twin, shift=np.subtract(
            carm.isocentre_mm, carm_uncentred.isocentre_mm), pixels=pixels)
        config = _config_dict(cfg)
        session = {"anatomy": anatomy_reference(anatomy, cfg.anatomy, cfg.faces),
                   "target": cfg.target.upper(), "calibration": {"carm": carm.to_dict()},
                   "registration": registration.to_dict(),
                   "landmark_pixels": {k: floats_or_none(v) for k, v in pixels.items()},
                   "configuration": config, "plan": exec_plan}
        if view_b is not None:
            session["plane_b"] = view_b.session
        if cfg.record is not None:
            writer = RecordingWriter(cfg.record, session, anatomy=anatomy)
        rrd = cfg.rrd if cfg.rrd is not None else (
            writer.rrd_path if writer is not None else None)
        if rrd is not None or cfg.connect:
            logger = RunLogger(path=None if cfg.connect else rrd, connect_addr=cfg.connect,
                               image_every=cfg.image_every,
                               blueprint=default_blueprint(biplane=view_b is not None))
            logger.log_anatomy(anatomy)
            tree = plan0.tree
            logger.log_plan(node_points(exec_plan), [n["primitive"] for n in exec_plan["nodes"]],
                            tree_points=getattr(tree, "points", None),
                            tree_parents=getattr(tree, "parents", None))
        # the twin's runs are timed on its simulated clock: the same run gives the same frames
        clock = twin.now if twin is not None else time.monotonic
        sinks = _Sinks(writer, logger, carm, registration, loop_ref, clock)
        perception = Perception(source, carm, registration, anatomy, on_frame=sinks.frame,
                                clock=clock)
        warm_up_perception(carm, [twin.render_sample()] if twin is not None else [])
        second_view = None
        if view_b is not None:
            second_view = second_view_checker(anatomy, cfg.target, view_b)
            view_b.on_frame = sinks.frame_b
            if cfg.twin_biplane_tracking:
                perception.plane_b = view_b

        def in_view(p) -> bool:  # the loop must see the tip along the whole new route
            return route_in_view(carm, registration, [n.point for n in p.nodes])

        replan = replanner(anatomy, cfg, zero_bend, accept=in_view)

        limits = cfg.limits if cfg.closed_loop else replace(OPEN_LOOP,
                                                             max_steps=cfg.limits.max_steps)
        collector = IdleGC()
        loop = NavigationLoop(robot, perception, exec_plan,
                              project=lambda P: registration.project(carm, P),
                              mm_per_px=float(carm.mm_per_px_at_isocentre),
                              at_goal=goal_checker(anatomy, cfg.target, registration, carm),
                              replan=replan if cfg.closed_loop else None, limits=limits,
                              sink=sinks.event,
                              observable=observability(carm, limits.min_exposed_mm),
                              node_radius=lambda pts: node_radii(anatomy, pts), clock=clock,
                              in_wrong_branch=wrong_branch_checker(anatomy, cfg.target),
                              idle=lambda: (sinks.drain(), collector.step()),
                              near_edge=near_edge(carm), second_view=second_view,
                              shared_ostium=shared_ostium_of(anatomy, cfg.target))
        loop_ref.append(loop)
        say(f"executing {len(exec_plan['steps'])} steps "
            f"({'closed' if cfg.closed_loop else 'open'} loop, {cfg.rotation} rotation)")
        with collector:
            outcome = loop.run()
        result = RunResult(outcome, exec_plan, config, registration=registration.to_dict(),
                           frames=sinks.frames,
                           stage_ms={k: float(np.median(v)) for k, v in sinks.stage_ms.items()},
                           true_tip_error_mm=sinks.true_errors,
                           record=None if writer is None else str(writer.dir),
                           rrd=None if rrd is None else str(rrd))
        if twin is not None:
            tip = twin.shapes().guidewire_tip
            result.final_true_tip_mm = list(map(float, tip))
            result.true_success = true_in_goal(anatomy, cfg.target, tip)
            result.true_success_faces = true_in_goal_faces(anatomy, cfg.target, tip)
        if writer is not None:
            writer.append_event({"kind": "end", **result.summary()})
            writer.update_session({"outcome": result.summary()})
        return result
    finally:
        if sinks is not None:
            sinks.drain()
        if logger is not None:
            logger.close()
        if writer is not None:
            writer.close()
        try:
            if twin is not None:
                twin.close()
            else:
                robot.close()
        finally:
            source.close()
            if view_b is not None:
                view_b.source.close()


def _config_dict(cfg: RunConfig) -> dict:
    d = asdict(cfg)
    for k, v in d.items():
        if isinstance(v, Path):
            d[k] = str(v)
    d["limits"] = {k: (None if isinstance(v, float) and math.isinf(v) else v)
                   for k, v in d["limits"].items()}
    return d
