"""The closed-loop navigation state machine.

    connect -> register -> plan -> [command -> wait -> observe -> compare -> decide]* -> goal | held

The loop only sees narrow interfaces: a robot (`navigator.robot.base.Robot`), an observer
(`observe() -> Observation`, which wraps frame source, segmentation, tracking and
back-projection) and a planner callable. `decide` is a pure function of the plan, the
observation and the loop state, so `replay` can re-run it on recorded observations and
compare its decisions with the recorded ones.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable, Protocol, Sequence

import numpy as np

AXES = ("guidewire_insertion_mm", "guidewire_rotation_deg",
        "catheter_insertion_mm", "catheter_rotation_deg")

# Why the loop stopped. Every stop but GOAL leaves the robot held.
GOAL = "goal"
TIP_LOST = "tip_lost"
NO_FRAME = "no_frame"
DEVIATION = "deviation"
ROBOT_FAULT = "robot_fault"
USER_INTERRUPT = "user_interrupt"
PLAN_FAILED = "plan_failed"
STEPS_EXHAUSTED = "steps_exhausted"
STOP_REASONS = (GOAL, TIP_LOST, NO_FRAME, DEVIATION, ROBOT_FAULT, USER_INTERRUPT,
                PLAN_FAILED, STEPS_EXHAUSTED)


@dataclass(frozen=True)
class LoopLimits:
    """Thresholds of the loop (mm, s). Deviations are tip errors in the image plane, mm at
    the isocentre (the paper's tracking-error metric)."""

    correct_mm: float = 1.0        # above: re-issue the remaining steps from the real tip
    replan_mm: float = 3.0         # above: replan from the observed tip
    max_deviation_mm: float = 8.0  # above: hold
    goal_mm: float | None = None   # tip within this of the goal point is the goal (None: plan's)
    tip_lost_s: float = 1.5        # tip not seen this long: hold
    no_frame_s: float = 2.0        # no frame this long: hold
    move_timeout_s: float = 30.0
    max_replans: int = 5
    max_corrections: int = 200
    max_steps: int = 400           # commands sent, corrections included

    def __post_init__(self) -> None:
        if not 0 < self.correct_mm <= self.replan_mm <= self.max_deviation_mm:
            raise ValueError("limits need 0 < correct_mm <= replan_mm <= max_deviation_mm")


@dataclass(frozen=True)
class Observation:
    """What perception saw after a motion. tip_px (2,) px, tip_mm (3,) world mm or None."""

    timestamp: float
    found: bool
    tip_px: np.ndarray | None = None
    tip_mm: np.ndarray | None = None
    frame_index: int = -1
    arrival: float = 0.0          # time.monotonic() when the frame arrived
    event: str = ""               # a source event instead of a frame ("lost", "end", ...)
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Decision:
    """One decision of the loop and the inputs it was taken from."""

    kind: str                      # continue | correct | replan | goal | hold
    step: int
    reason: str
    deviation_mm: float = float("nan")
    shortfall_mm: float = 0.0      # along-path lag of the tip behind the plan (+: behind)
    stop: str = ""                 # a STOP_REASONS entry when kind is goal or hold

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class LoopState:
    """Mutable bookkeeping of one run (not shared outside the loop)."""

    step: int = 0                  # index of the plan step to execute next
    insertion_offset_mm: float = 0.0
    base: dict = field(default_factory=lambda: dict.fromkeys(AXES, 0.0))
    replans: int = 0
    corrections: int = 0
    commands: int = 0
    last_seen: float = 0.0         # monotonic time the tip was last found
    last_frame: float = 0.0        # monotonic time of the last frame


class Observer(Protocol):
    def observe(self, after: float) -> Observation:
        """The first observation from a frame that arrived after monotonic time `after`."""


class PlanLike(Protocol):
    nodes: Sequence[Any]
    steps: Sequence[Any]


def node_points(plan) -> np.ndarray:
    """(N, 3) mm contact points of a plan (dict from JSON or Plan object)."""
    nodes = plan["nodes"] if isinstance(plan, dict) else plan.nodes
    return np.array([n["point"] if isinstance(n, dict) else n.point for n in nodes], float)


def plan_steps(plan) -> list[dict]:
    """The plan's steps as dicts with 'absolute' and 'relative' AXES dicts."""
    steps = plan["steps"] if isinstance(plan, dict) else plan.to_dict()["steps"]
    return [s if isinstance(s, dict) else asdict(s) for s in steps]


def deviation_mm(tip_px: np.ndarray, expected_px: np.ndarray, mm_per_px: float) -> float:
    """Image-plane tip error, mm at the isocentre."""
    return float(np.linalg.norm(np.asarray(tip_px, float) - expected_px) * mm_per_px)


def along_path_shortfall_mm(tip_mm: np.ndarray, points: np.ndarray, k: int) -> float:
    """How far (mm) the tip lags behind node k along the path (+: behind, -: ahead)."""
    k = int(np.clip(k, 1, len(points) - 1))
    seg = points[k] - points[k - 1]
    norm = np.linalg.norm(seg)
    if norm < 1e-9:
        return 0.0
    return float(np.dot(points[k] - np.asarray(tip_mm, float), seg / norm))


def decide(obs: Observation, expected_px: np.ndarray, expected_mm: np.ndarray,
           points: np.ndarray, k: int, mm_per_px: float, limits: LoopLimits,
           state: LoopState, now: float, at_goal: bool, last_step: bool) -> Decision:
    """The loop's decision after executing the step that should bring the tip to node k."""
    if not obs.found:
        lost_for = now - state.last_seen
        if obs.event in ("lost", "end") or now - state.last_frame > limits.no_frame_s:
            return Decision("hold", k, f"no frame for {now - state.last_frame:.2f} s"
                            f" ({obs.event or 'timeout'})", stop=NO_FRAME)
        if lost_for > limits.tip_lost_s:
            return Decision("hold", k, f"tip not seen for {lost_for:.2f} s "
                            f"(limit {limits.tip_lost_s} s)", stop=TIP_LOST)
        return Decision("continue", k, "tip not seen this frame; coasting")
    if at_goal:
        return Decision("goal", k, "tip inside the goal region", stop=GOAL)
    dev = deviation_mm(obs.tip_px, expected_px, mm_per_px)
    short = (along_path_shortfall_mm(obs.tip_mm, points, k)
             if obs.tip_mm is not None else 0.0)
    if dev > limits.max_deviation_mm:
        return Decision("hold", k, f"tip {dev:.2f} mm from the plan (limit "
                        f"{limits.max_deviation_mm} mm)", dev, short, stop=DEVIATION)
    if dev > limits.replan_mm:
        if state.replans >= limits.max_replans:
            return Decision("hold", k, f"tip {dev:.2f} mm from the plan after "
                            f"{state.replans} replans", dev, short, stop=DEVIATION)
        return Decision("replan", k, f"tip {dev:.2f} mm from the plan", dev, short)
    if dev > limits.correct_mm and abs(short) > 0.25 * limits.correct_mm:
        if state.corrections >= limits.max_corrections:
            return Decision("hold", k, "too many corrections", dev, short, stop=DEVIATION)
        return Decision("correct", k, f"tip {dev:.2f} mm off, {short:+.2f} mm along the path",
                        dev, short)
    if last_step:
        return Decision("continue", k, "last step done, tip not yet at the goal", dev, short)
    return Decision("continue", k, f"tip {dev:.2f} mm from the plan", dev, short)


def target_axes(step: dict, state: LoopState) -> dict:
    """Absolute axis targets (mm, deg) of a plan step, shifted by the plan base and the
    accumulated insertion correction."""
    out = {a: float(step["absolute"][a]) + state.base[a] for a in AXES}
    out["guidewire_insertion_mm"] += state.insertion_offset_mm
    return out


@dataclass(frozen=True)
class Outcome:
    """The end of a run."""

    stop: str
    reason: str
    steps_executed: int
    corrections: int
    replans: int
    decisions: list[dict]
    duration_s: float
    latencies_ms: list[float]
    replan_ms: list[float]

    @property
    def success(self) -> bool:
        return self.stop == GOAL


class NavigationLoop:
    """Runs a plan on a robot under observation, correcting and replanning.

    robot: navigator.robot.base.Robot; observer: Observer; project: (N,3) mm -> (N,2) px;
    at_goal: (3,) mm or None, (2,) px -> bool; replan: (start_mm (3,), direction (3,)) ->
    plan or None; sink: called with every event dict (recording, rerun).
    """

    def __init__(self, robot, observer: Observer, plan, project: Callable,
                 mm_per_px: float, at_goal: Callable, replan: Callable | None = None,
                 limits: LoopLimits = LoopLimits(), sink: Callable[[dict], None] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.robot, self.observer, self.project = robot, observer, project
        self.mm_per_px, self.at_goal, self.replan_fn = mm_per_px, at_goal, replan
        self.limits, self.sink, self.clock = limits, sink or (lambda e: None), clock
        self.state = LoopState()
        self.decisions: list[dict] = []
        self.latencies_ms: list[float] = []
        self.replan_ms: list[float] = []
        self._set_plan(plan)

    def _set_plan(self, plan) -> None:
        self.plan = plan
        self.points = node_points(plan)
        self.steps = plan_steps(plan)
        self.points_px = np.asarray(self.project(self.points), float)

    def _emit(self, kind: str, **data) -> None:
        self.sink({"type": kind, "t": self.clock(), **data})

    def _hold(self, stop: str, reason: str) -> None:
        try:
            self.robot.hold()
        except Exception as err:  # the hold itself failing must still be reported
            reason = f"{reason}; hold failed: {err}"
        self._emit("state", state="held", stop=stop, reason=reason)

    def run(self) -> Outcome:
        """Execute until the goal or a stop; the robot is held on every stop but the goal."""
        t0 = self.clock()
        self.state.last_seen = self.state.last_frame = t0
        self._emit("state", state="executing", steps=len(self.steps))
        stop, reason = STEPS_EXHAUSTED, "plan steps exhausted before the goal"
        try:
            stop, reason = self._execute()
        except KeyboardInterrupt:
            stop, reason = USER_INTERRUPT, "interrupted by the user (Ctrl-C)"
        except Exception as err:  # robot faults surface as exceptions from the driver
            from navigator.errors import RobotError

            if not isinstance(err, RobotError):
                self._hold(ROBOT_FAULT, f"internal error: {err!r}")
                raise
            stop, reason = ROBOT_FAULT, str(err)
        if stop != GOAL:
            self._hold(stop, reason)
        else:
            self._emit("state", state="goal", reason=reason)
        return Outcome(stop, reason, self.state.step, self.state.corrections,
                       self.state.replans, self.decisions, self.clock() - t0,
                       self.latencies_ms, self.replan_ms)

    def _command(self, axes: dict, move_id: str, arrival: float | None) -> None:
        from navigator.robot.base import AxisPositions

        if arrival is not None:
            self.latencies_ms.append((self.clock() - arrival) * 1e3)
        self._emit("command", move_id=move_id, axes=axes,
                   latency_ms=self.latencies_ms[-1] if arrival is not None else None)
        self.robot.move(AxisPositions(**axes), move_id)
        self.state.commands += 1
        self.robot.wait_idle(self.limits.move_timeout_s)

    def _observe_until_decided(self, t_cmd: float, k: int) -> tuple[Observation, Decision]:
        """Observe after a command until a decision other than 'coast on a missed tip'."""
        st, lim = self.state, self.limits
        while True:
            obs = self.observer.observe(after=t_cmd)
            now = self.clock()
            if obs.event == "" and obs.frame_index >= 0:
                st.last_frame = now
            if obs.found:
                st.last_seen = now
            at_goal = bool(obs.found and self.at_goal(obs.tip_mm, obs.tip_px))
            dec = decide(obs, self.points_px[k], self.points[k], self.points, k,
                         self.mm_per_px, lim, st, now, at_goal, k == len(self.points) - 1)
            self.decisions.append(dec.to_dict())
            self._emit("decision", decision=dec.to_dict(), frame_index=obs.frame_index,
                       tip_px=None if obs.tip_px is None else list(map(float, obs.tip_px)),
                       tip_mm=None if obs.tip_mm is None else list(map(float, obs.tip_mm)),
                       expected_px=list(map(float, self.points_px[k])))
            if obs.found or dec.kind != "continue":
                return obs, dec

    def _execute(self) -> tuple[str, str]:
        st, lim = self.state, self.limits
        arrival = None
        while True:
            if st.step >= len(self.steps):
                return STEPS_EXHAUSTED, "all plan steps executed without reaching the goal"
            if st.commands >= lim.max_steps:
                return STEPS_EXHAUSTED, f"{st.commands} commands sent without reaching the goal"
            k = st.step + 1  # node the step should bring the tip to
            axes = target_axes(self.steps[st.step], st)
            self._command(axes, f"plan{st.replans}-step{st.step}-c{st.commands}", arrival)
            obs, dec = self._observe_until_decided(self.clock(), k)
            arrival = obs.arrival or self.clock()
            if dec.kind in ("goal", "hold"):
                return dec.stop, dec.reason
            if dec.kind == "continue":
                st.step += 1
            elif dec.kind == "correct":
                st.corrections += 1
                st.insertion_offset_mm += dec.shortfall_mm
            elif dec.kind == "replan":
                if not self._replan(obs, axes):
                    return PLAN_FAILED, "replanning from the observed tip found no path"

    def _replan(self, obs: Observation, axes: dict) -> bool:
        """Plan again from the observed tip; the new plan's steps start at the current axes."""
        st = self.state
        if self.replan_fn is None or obs.tip_mm is None:
            return False
        k = min(st.step + 1, len(self.points) - 1)
        direction = self.points[k] - self.points[max(k - 1, 0)]
        t0 = self.clock()
        new = self.replan_fn(np.asarray(obs.tip_mm, float), direction)
        self.replan_ms.append((self.clock() - t0) * 1e3)
        st.replans += 1
        self._emit("replan", success=new is not None, ms=self.replan_ms[-1],
                   start_mm=list(map(float, obs.tip_mm)))
        if new is None or len(plan_steps(new)) == 0:
            return False
        st.base = {a: axes[a] for a in AXES}
        st.base["guidewire_insertion_mm"] -= st.insertion_offset_mm
        st.step = 0
        self._set_plan(new)
        return True


def replace_limits(limits: LoopLimits, **kw) -> LoopLimits:
    """A copy of `limits` with some fields changed (validated)."""
    return replace(limits, **kw)
