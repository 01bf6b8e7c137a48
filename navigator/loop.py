"""The closed-loop navigation state machine.

    connect -> register -> plan -> [command -> wait -> observe -> compare -> decide]* -> goal | held

The loop only sees narrow interfaces: a robot (`navigator.robot.base.Robot`), an observer
(`observe() -> Observation`, which wraps frame source, segmentation, tracking and
back-projection) and a planner callable. `decide` is a pure function of the plan, the
observation and the loop state, so `replay` can re-run it on recorded observations and
compare its decisions with the recorded ones (the clock readings it used are recorded too).

What the tip is compared with (all in the image, mm at the isocentre):
- the route's corridor: the lumen centres beside the planned contacts (`node_centres`) with
  a half width of the vessel radius + lumen_margin_mm. The contacts lie on one wall while
  the tools may ride another; a tip in the corridor is in the right vessel.
- its place along the projected planned contacts near node k (the path the steps'
  insertions are computed on: the centres beside them jump back and forth where the local
  radius does, at an ostium or on a coarse wall): behind by more than correct_mm is
  corrected by inserting more (once per step, up to final_corrections at the last step,
  where a tip past the route's end is pulled back);
  ahead by more than skip_mm, the remaining steps resume from the node it has reached
  (skip); short of the route's end it is never pulled back for being ahead. So they do
  from a later node in a narrower vessel whose lumen holds the back-projected tip, clear
  of the route's wider lumens (`branch_entered_node`): the tip has entered the vessel the
  route turns into ahead of the plan (a route may pass an ostium and turn back into it).
Leaving the corridor starts a closed-loop roll search (retry), and so does a tip whose
back-projection lies in a wrong branch, wrong_branch_mm outside the route's 3D corridor
(its image may still lie in the corridor): both tools are pulled back behind the last step
that was in the corridor, then further until the tip is seen back in it (and out of the
branch), turned by the next RETRY_ROLLS_DEG offset (nearest first), and advanced step by
step; after max_retries the loop replans from the tip pulled back into the route (a tip off
the route is planned from only when no step of the plan has had it in the route: its
back-projection may take the route's vessel for the branch it is in, and the new route then
leads where the tip is not); when no route leaves from there either, the roll search starts
over from a turned base, up to max_replans. From the fifth retry on, the following
catheter comes CATHETER_LEAD_MM closer behind the wire. With lead_after_replans set, once
that many replans are done a retry whose tip is off the route but in no wrong branch is
wire-led: both tools are pulled back lead_back_mm further and the wire alone advances
again, the catheter parked where the pull-back left it (pushed together, the tools slide
past the ostium into the vessel that goes on). A tip that does not advance with the
wire fed (stall_mm) is retried the same way, its useless insertion taken back, except within
park_within_mm of the route's end: there the following catheter is taken back to where it
was sent when the tip was last on schedule and stays there, the wire held, and the wire
alone goes on (park; both pushed together bow into the arch), and goes on again at a
further stall there (a retry's pull-back lets the buckled wire spring the tip back out of
the target vessel), the catheter first brought up park_catch_up_mm over the held wire
while its tip is seen in the route's last vessel (the wire pushed alone drags it back
out; from the aorta, pushed, it loops there), max_catch_ups times per run, and the wire
alone pulled back the length it was fed there without advancing the tip, at most
park_slack_mm (out of its buckle in the arch; off by default), max_slack_pulls times per
run. At most max_blind_steps steps in a row run without seeing the tip. A wire the
segmenter sees folded back on itself (obs.meta["folded"]: its path ends at the fold's apex)
is retried at once, and held once the retries are spent. A tip on schedule in a narrow
vessel (radius <= align_radius_mm) but more than align_mm across the route from the step's
planned wall contact (the paper's tracking error) is aligned: both tools are turned in
place through ALIGN_ROLLS_DEG, the tip looked at after each turn, and the roll that brought
it nearest the contact is kept if it halves the distance (the paper's rotations, eq.
wire_rotation, are angles of incidence, not the direction the pre-bent tip points to in
the vessel); a retry takes that turn back before its roll search. A tip in the goal region
(`at_goal`; the wire's own tip, not the catheter's end seen in its place: `goal_seen`)
is at the goal only within goal_mm of the route's end along the projected
route (a target running along the beam projects a tip short of it inside its ball), or
once goal_stall_mm more wire has been fed there than it advanced (the wall holds it short;
pushed on, it springs past the goal); else its lag is corrected on. Every target is
clamped to the start configuration before it is sent, split into moves of bounded size,
and never sent twice in a row; move ids are unique. A plan step sent as several moves has
the tip looked at between them (watch_steps): once it is seen off the route, or run into
the image border, the rest of the step is not sent and the step is decided from there.
Before an ostium the route's branch shares with another (`shared_ostium`; bovine: the BCA
and the LCCA, which part out of one view's plane), a tip seen aim_near_mm to aim_far_mm
from it has the roll aimed with the second view: both tools turned through AIM_ROLLS_DEG,
the tip's direction triangulated after each turn, the roll kept whose tip points most into
the route's branch rather than the other (`_aim`), once per approach, max_aims per run.
On such a route (probe_at_shared_ostium) a retry whose tip went on past the ostium in no
wrong branch is first an ostium probe (`_probe`) from the first retry on, as with
probe_after_replans 0.
"""

from __future__ import annotations

import math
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
OVERFEED = "overfeed"
STOP_REASONS = (GOAL, TIP_LOST, NO_FRAME, DEVIATION, ROBOT_FAULT, USER_INTERRUPT,
                PLAN_FAILED, STEPS_EXHAUSTED, OVERFEED)


@dataclass(frozen=True)
class LoopLimits:
    """Thresholds of the loop (mm, s). Deviations are tip errors in the image plane, mm at
    the isocentre (the paper's tracking-error metric)."""

    correct_mm: float = 2.0        # along-path lag above this: corrected by insertion
    skip_mm: float = 4.0           # tip this far ahead: the steps resume from its node
    branch_narrow: float = 0.6     # a back-projected tip clear of the route's wider
                                   # lumens but inside that of a later node in a vessel at
                                   # most this fraction as wide as node k's has entered the
                                   # route's next branch early: the steps resume from there
    replan_mm: float = 3.0         # above: replan from the observed tip
    max_deviation_mm: float = 35.0  # this far outside the route's corridor: hold (lost);
                                    # closer, retract and rotate (20 mm held 2 of 36 bench
                                    # runs that a retry from 21-25 mm off brought to the goal)
    goal_mm: float = 2.0           # a tip in the goal region (at_goal) is at the goal when it
                                   # is no further than this behind the route's end along the
                                   # projected route (where the target runs along the beam, a
                                   # tip short of the goal can project inside its ball)
    goal_stall_mm: float = 8.0     # ... or, in the goal region, when this much more wire has
                                   # been fed than the tip advanced since it was last on
                                   # schedule: held there by the wall, pushed on it only
                                   # buckles until it springs past the goal
    tip_lost_s: float = 1.5        # tip not seen this long: hold
    no_frame_s: float = 2.0        # no frame this long: hold
    move_timeout_s: float = 30.0
    max_replans: int = 10          # 5 ended 7 of 324 bench runs (bovine LCCA) before
                                   # each replan had its own seeds (benchmark notes)
    max_retries: int = 11          # retract-and-rotate attempts at one trouble spot
    max_blind_steps: int = 4       # steps in a row run open loop (tip not observable): hold
    max_looks: int = 2             # turns of the wire to show a tip hidden along the beam
    max_hidden_retries: int = 1    # then retries (retract and rotate) while it stays unseen
                                   # in the view, before the hold (vertebral LCCA 124, 170:
                                   # the wire hooked back along the catheter)
    look_roll_deg: float = 90.0
    retract_mm: float = 8.0        # how far behind the last good node a retry pulls back
                                   # both tools (out of the wrong branch's ostium)
    pull_back_only: bool = False   # a retry's pull-back never advances a tool (it aims at
                                   # the last good step's axes less retract_mm, which can
                                   # lie ahead of where a tool is: after a park the
                                   # catheter's lie 50-96 mm ahead, classic LCCA 186)
    retract_step_mm: float = 5.0   # then further, this much at a time, while the tip is
    retract_max_mm: float = 40.0   # seen outside the route (at most this much further)
    max_rotation_step_deg: float = 90.0  # larger rotations are sent as several moves
    max_insertion_step_mm: float = 20.0  # and so are larger insertions
    watch_steps: bool = True       # a plan step sent in several moves has the tip looked at
                                   # after each ("watch"): seen off the route (outside its
                                   # corridor, deep in a wrong branch) or run into the image
                                   # border, the rest is not sent (a replanned launch of
                                   # 100 mm pushed the wire 83 mm into the RCCA unseen)
    radius_fraction: float = 1.0   # sideways tolerance: this fraction of the vessel radius
    lumen_margin_mm: float = 2.0   # ... plus this (registration error, wire on the far wall)
    max_corrections: int = 200
    max_correction_mm: float = 10.0  # largest insertion change of one correction
    correction_gain: float = 0.6   # fraction of the along-path lag corrected at once
    corrections_per_step: int = 1  # then the loop moves on (a lag that one correction does
                                   # not remove is the route's length, not slip)
    final_corrections: int = 12    # at the last step: the tip still lags (slip, a longer
                                   # route than planned) and the goal lies just ahead
    stall_mm: float = 25.0         # wire fed beyond what the tip advanced along the route
                                   # since it was last on schedule: the tip stalls (its hook
                                   # caught, the wire buckling behind it): retract and rotate
                                   # instead of pushing on; replan once the retries are
                                   # spent, hold once the replans are too
    max_steps: int = 1000          # commands sent, corrections included (500 held 10 of
                                   # 288 benchmark runs, 9 of them LCCA roll searches; given
                                   # 1000, 7 reached the goal, by 741; 400 held 7 of 180)
    max_overfeed_mm: float = 100.0  # no wire insertion sent this far beyond the route's full
                                    # insertion (its last step's): hold, the extra length
                                    # only buckles behind the tip (failed twin runs fed
                                    # 138-165 mm beyond it; one reached the goal with 106)
    min_insertion_mm: float = 0.0  # no insertion target below this (the start configuration;
                                   # the robot's travel starts there and it refuses below)
    park_within_mm: float = 40.0   # a tip that stalls this close to the route's end (along
                                   # the projected route): the following catheter stays
                                   # (taken back, park_take_back) and the wire alone goes on
                                   # (the two pushed together buckle in the arch; 100 mm lost
                                   # classic LCCA 96, 97 and 103)
    park_catch_up_mm: float = 20.0  # at a further stall, parked, with the catheter's tip
                                    # seen catch_up_depth_mm into the route's last vessel:
                                    # it first catches up this far over the wire (`_park`)
    catch_up_depth_mm: float = 10.0  # (pushed from the aorta, it loops there)
    park_take_back: bool = True    # parking, the catheter goes back to where it was sent when
                                   # the tip was last on schedule, the wire held: what it was
                                   # fed since only bowed it into the arch with the wire
                                   # (classic LCCA 6, 138, 139 and 159 gained; classic LCCA
                                   # 116 and vertebral LCCA 114 lost, README)
    max_catch_ups: int = 1         # catch-ups per run: each pulls the wire's tip back
                                   # 5-10 mm on the twin
    park_slack_mm: float = 0.0     # at a further stall, parked, the wire alone is first
                                   # pulled back what it was fed there without advancing
                                   # the tip, at most this far (0: never; `_pull_slack`),
    max_slack_pulls: int = 2       # this many times per run (20 mm: classic LCCA 116 and
                                   # held-out 170 gained, 130, 201 and 202 lost; README)
    lead_after_replans: int | None = None  # None: never. From this many replans on (a
                                   # roll search spent), a retry with the tip off the route
                                   # in no wrong branch is wire-led: both tools pulled back
    lead_back_mm: float = 10.0     # this much further, then the wire alone advances, the
                                   # catheter parked (stEVE RCCA: pushed together, the tools
                                   # slide past the BCA's ostium into the ascending aorta).
                                   # 1 gains stEVE RCCA runs and loses 3 of the 288 phantom
                                   # runs (`bench loop --modes closed,closed-wire-led`, README)
    probe_after_replans: int | None = None  # None: never. From this many replans on, a
                                   # retry with the tip off the route in no wrong branch is
                                   # first an ostium probe (`_probe`; 0 brings stEVE RCCA
                                   # from 2 to 5 of 18 and loses 5 of 144 phantom runs,
                                   # `bench loop --modes closed-probe-early`, README):
                                   # both tools pulled back
    probe_back_mm: float = 20.0    # this far from where they are, then at each turn of
                                   # PROBE_ROLLS_DEG the wire alone advanced up to
    probe_advance_mm: float = 25.0  # this far in steps of
    probe_step_mm: float = 5.0     # this, looking after each (stEVE RCCA, `navigator
                                   # whatif`: from the first retry, 20 mm back and turned
                                   # 120-240 deg, 25 mm of wire in 5 mm steps goes up the
                                   # BCA in seeds 0, 3, 13; in 10 mm steps, in 0 not)
    probe_at_shared_ostium: bool = True  # probe_after_replans None: on a route through an
                                   # ostium its branch shares with another (`shared_ostium`;
                                   # bovine-type arches) probes from the first retry on, as
                                   # 0 (the 288's bovine runs: LCCA 103 gained, none lost;
                                   # `bench loop --modes closed,closed-no-ostium-probe`, README)
    max_probes: int = 2            # per ostium (`_probes_at`)
    probe_reach_mm: float = 50.0   # only for an ostium at most this far along the route
                                   # beyond the route node nearest the tip (stEVE RCCA: every
                                   # probe that found the branch had it within 47 mm; 14 of
                                   # 26 that did not, 56-200 mm away)
    wrong_branch_mm: float = 1.0   # a back-projected tip in a wrong branch (an avoid region)
                                   # this far outside the route's 3D corridor (vessel radius
                                   # + lumen_margin_mm) is off the route, though its image
                                   # may lie in the route's corridor (branches sharing an
                                   # ostium overlap in one view): retract and rotate
    align_mm: float = 2.0          # tip this far across the route from the step's planned
                                   # wall contact (in the image: the paper's tracking error)
    align_radius_mm: float = 8.0   # in a vessel no wider than this radius: both tools are
                                   # turned through ALIGN_ROLLS_DEG and kept at the roll that
                                   # brings the tip nearest the contact (once per step)
    max_aligns: int = 12           # alignments per run
    splice: bool = True            # a new plan keeps the old route behind its start
                                   # (`splice_plan`)
    min_exposed_mm: float = 8.0    # a new plan starts with at least this much wire out of
                                   # a following catheter (a wire pulled back into it by the
                                   # retractions can be neither seen nor steered)
    max_second_looks: int = 8      # a biplane's second plane is asked at most this often
                                   # per run (`second_view`: confirm a goal, or find it when
                                   # the steps run out)
    refuted_mm: float = 2.0        # a goal the second plane refuted is not claimed again
                                   # while the tip's image stays this close to where it was
    goal_lag_min_mm: float = 1.0   # a tip the second plane triangulates short of (or past)
                                   # the goal's centre by more than this along the route's
                                   # end, and not inside the goal by its margin, is moved
                                   # that way (`goal_lag_correction_mm`) instead of being
                                   # claimed or left
    aim_far_mm: float = 24.0       # a tip seen (triangulated) between aim_near_mm and this
    aim_near_mm: float = 17.0      # far from an ostium the route's branch shares with
                                   # another (bovine: BCA and LCCA), before it: both tools
                                   # are turned through AIM_ROLLS_DEG and kept at the roll
                                   # whose tip points most into the route's branch rather
                                   # than the other (`_aim`; the twin's replays: nearer, no
                                   # roll enters the LCCA; farther, the tip falls into the
                                   # LSA)
    max_aims: int = 4              # per run; once per approach (a retry or replan re-arms)
    aim_keep_mm: float = 24.0      # after an aim, no alignment turns a tip seen this close
                                   # to the shared ostium (the turns threw a tip just in the
                                   # LCCA back out; 36 mm, the branch's first 15 mm, gained
                                   # bovine LCCA 103 and lost 44 and 202: README)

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
    arrival: float = 0.0          # time.monotonic() when the frame arrived (real time)
    event: str = ""               # a source event instead of a frame ("lost", "end", ...)
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Decision:
    """One decision of the loop and the inputs it was taken from."""

    kind: str                      # continue | correct | skip | retry | replan | look | park
                                   # | align | goal | hold
    step: int
    reason: str
    deviation_mm: float = float("nan")
    shortfall_mm: float = 0.0      # along-path lag of the tip behind the plan (+: behind)
    stop: str = ""                 # a STOP_REASONS entry when kind is goal or hold
    node: int = -1                 # skip: the node the tip has reached
    lag_mm: float = float("nan")   # the along-path lag as observed (correct: before the gain)
    stall_mm: float = 0.0          # retry on a stalled tip: inserted without advancing it
    sheathe: bool = False          # retry on a tip hidden after its looks: the wire drawn
                                   # into the catheter before the turn

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class LoopState:
    """Mutable bookkeeping of one run (not shared outside the loop)."""

    step: int = 0                  # index of the plan step to execute next
    insertion_offset_mm: float = 0.0
    base: dict = field(default_factory=lambda: dict.fromkeys(AXES, 0.0))
    catheter_floor_mm: float = 0.0  # a following catheter never goes behind where it was
                                    # when the plan started (absolute, mm)
    replans: int = 0
    corrections: int = 0
    step_corrections: int = 0      # corrections at the current step
    feed_mm: float = 0.0           # guidewire insertion sent since the stall window opened
    window_arc_mm: float = float("nan")  # the tip's place along the route then (nan: closed)
    window_catheter_mm: float = float("nan")  # the catheter's insertion sent then (mm)
    looks: int = 0                 # wire turns since the tip was last seen
    hidden_retries: int = 0        # retries since then, the looks spent
    blind_steps: int = 0           # steps in a row where the tip could not be observed
    lost_at_edge: int = 0          # 1: the tip was last seen near the image border
    commands: int = 0
    last_seen: float = 0.0         # monotonic time the tip was last found
    last_frame: float = 0.0        # monotonic time of the last frame
    good_step: int = -1            # last step after which the tip was on the plan
    retries: int = 0               # retract-and-rotate attempts at the current trouble spot
    trouble_step: int = -1         # the step where the tip left the plan
    roll_offset_deg: float = 0.0   # added to both rolls: what the roll search found
    search_base_deg: float = 0.0   # the roll offset that failed at the current trouble spot
    last_axes: dict | None = None  # the last target sent
    catheter_follows: bool = False # corrections move the catheter with the wire
    catheter_lead_mm: float = 0.0  # the catheter this much closer behind the wire (retries)
    exposed_mm: float = 0.0        # ... but never nearer the wire's tip than this
                                   # (LoopLimits.min_exposed_mm)
    catheter_parked_mm: float = float("nan")  # a parked catheter's insertion (nan: it follows)
    aligns: int = 0                # roll alignments onto the planned wall so far
    align_offset_deg: float = 0.0  # the part of roll_offset_deg the alignments turned
    step_aligns: int = 0           # ... at the current step
    catch_ups: int = 0             # the parked catheter brought up over the held wire
    slack_pulls: int = 0           # the parked wire pulled back out of its buckle
    aims: int = 0                  # roll sweeps aimed at a shared ostium (`_aim`)
    aim_armed: bool = True         # an aim is due on this approach to the ostium
    near_aim: bool = False         # the tip seen within aim_keep_mm of the shared ostium
                                   # after an aim: the aimed roll is kept (no alignment)
    probed: list = field(default_factory=list)  # ostium probes made (`_probe`): the
                                   # (centre (3,) mm, radius mm) of each one's ostium node
    second_looks: int = 0          # the second plane asked so far
    refuted_px: np.ndarray | None = None  # where the tip was when it refuted a goal (px)


def floats_or_none(v) -> list[float] | None:
    """A vector as a JSON list of floats (None stays None)."""
    return None if v is None else [float(x) for x in v]


# the events the loop logs on a fresh frame it looked at (what a replay must solve for)
LOOK_EVENTS = ("decision", "retract_check", "align_check", "look_again", "catch_up", "take_back",
               "slack", "watch", "second_view", "probe_check", "aim_check")
# roll offsets (deg, both tools, from the roll that failed) tried one after the other when
# the tip leaves the route: nearest first, then the whole turn
RETRY_ROLLS_DEG = (15.0, -15.0, 30.0, -30.0, 45.0, -45.0, 90.0, -90.0, 135.0, -135.0, 180.0)
# roll offsets (deg, both tools, from the present roll) an aim at a shared ostium looks at
AIM_ROLLS_DEG = tuple(float(a) for a in range(30, 360, 30))
CATHETER_LEAD_MM, LEAD_AFTER_RETRIES = 6.0, 4
PROBE_ROLLS_DEG = tuple(float(r) for r in range(0, 360, 30))  # an ostium probe's turns
# roll offsets (deg, both tools, from the present roll) an alignment looks at, in order
ALIGN_ROLLS_DEG = (60.0, 120.0, 180.0, 240.0, 300.0)
ALIGN_GAIN = 0.5  # a new roll is kept only when it brings the tip at least this much nearer
SPLICE_BEHIND_MM = 0.5  # an old plan's step kept behind a new one ends at least this far back
ROLL_WRAP_DEG = 540.0  # a roll offset beyond this is taken back by whole turns (the robot's
                       # rotation travel is a few turns; the tip's roll repeats every turn)


def wrap_roll(offset_deg: float) -> float:
    """The roll offset (deg), less whole turns once it is beyond ROLL_WRAP_DEG: within
    (-180, 180] then, the same tip orientation."""
    if abs(offset_deg) <= ROLL_WRAP_DEG:
        return offset_deg
    return offset_deg - 360.0 * round(offset_deg / 360.0)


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


def node_centres(plan) -> np.ndarray:
    """(N, 3) mm: the lumen centre beside each plan node ("centre" of an execution plan's
    node, see `navigator.app.lumen_centres`), else the contact point itself. The loop's
    corridor is built on these: the planned contacts lie on one wall while the tools may
    ride another, in the right vessel all the same."""
    nodes = plan["nodes"] if isinstance(plan, dict) else plan.nodes
    return np.array([(n.get("centre") or n["point"]) if isinstance(n, dict) else n.point
                     for n in nodes], float)


def node_radii_of(plan) -> np.ndarray | None:
    """(N,) mm vessel radius per node when the execution plan carries it ("radius_mm")."""
    nodes = plan["nodes"] if isinstance(plan, dict) else plan.nodes
    r = [n.get("radius_mm") if isinstance(n, dict) else None for n in nodes]
    return None if any(v is None for v in r) else np.asarray(r, float)


def plan_steps(plan) -> list[dict]:
    """The plan's steps as dicts with 'absolute' and 'relative' AXES dicts."""
    steps = plan["steps"] if isinstance(plan, dict) else plan.to_dict()["steps"]
    return [s if isinstance(s, dict) else asdict(s) for s in steps]


def splice_plan(old: dict, keep: int, new: dict, shift: dict) -> dict:
    """The plan `new` behind the first `keep` steps of `old` and their nodes: old's steps
    with their absolute axes shifted by `shift` (AXES dict: old plan base - new plan base),
    then a bridge step to new's start node (all axes 0: where the new plan was planned
    from), then new's steps. So the route the tip came along stays in the loop's corridor
    after a replan: a retry pulls back into it and re-advances along it, as it would have
    on the old plan (the new plan's own route starts at the tip)."""
    old_steps, new_steps = plan_steps(old), plan_steps(new)
    steps = []
    for s in old_steps[:keep]:
        steps.append({**s, "absolute": {a: float(s["absolute"][a]) + shift[a] for a in AXES}})
    steps.append({"index": keep, "primitive": "bridge", "absolute": dict.fromkeys(AXES, 0.0)})
    steps += new_steps
    prev = dict.fromkeys(AXES, 0.0) if keep == 0 else steps[keep - 1]["absolute"]
    steps[keep]["relative"] = {a: -prev[a] for a in AXES}
    steps = [{**s, "index": i} for i, s in enumerate(steps)]
    out = {k: v for k, v in new.items() if k not in ("nodes", "steps")}
    out["nodes"] = list(old["nodes"][:keep + 1]) + list(new["nodes"])
    out["steps"] = steps
    out["spliced_steps"] = keep  # the bridge's index
    return out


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


def closest_on_polyline(p: np.ndarray, path: np.ndarray,
                         open_start: bool = False) -> tuple[float, float]:
    """(distance, arc length of the closest point) of p to the polyline path (N, d).
    open_start: the first segment goes on behind the first point (arc length < 0 there)."""
    if len(path) == 1:
        return float(np.linalg.norm(p - path[0])), 0.0
    a, b = path[:-1], path[1:]
    ab = b - a
    seg = np.linalg.norm(ab, axis=1)
    t_raw = np.einsum("ij,ij->i", p - a, ab) / np.maximum(seg ** 2, 1e-12)
    t = np.clip(t_raw, 0.0, 1.0)
    if open_start:
        t[0] = min(t_raw[0], 1.0)
    d = np.linalg.norm(a + t[:, None] * ab - p, axis=1)
    i = int(np.argmin(d))
    return float(d[i]), float(seg[:i].sum() + t[i] * seg[i])


def lateral_px(tip_px: np.ndarray, path_px: np.ndarray) -> float:
    """Distance (px) from the tip to the projected path polyline (N, 2)."""
    return closest_on_polyline(np.asarray(tip_px, float), np.asarray(path_px, float))[0]


SHORTFALL_WINDOW = 6  # nodes either side of k searched for the tip's place along the path


def beside_contact_mm(tip_px: np.ndarray, contact_px: np.ndarray, path_px: np.ndarray, k: int,
                      mm_per_px: float) -> float:
    """mm at the isocentre the tip (2,) px lies across the route from node k's planned wall
    contact (2,) px: its distance to the contact less the part along the projected path
    `path_px` (N,2) (the lag or lead that a correction or skip deals with)."""
    off = deviation_mm(tip_px, contact_px, mm_per_px)
    short = along_path_shortfall_px(tip_px, path_px, k) * mm_per_px
    return float(np.sqrt(max(off * off - short * short, 0.0)))


def along_path_shortfall_px(tip_px: np.ndarray, path_px: np.ndarray, k: int) -> float:
    """How far (px) the tip's image lags behind node k along the projected path, its place
    searched within SHORTFALL_WINDOW nodes of k (a plan may wander back over itself); a tip
    behind the route's start lags by its distance behind it too (the first segment carried
    on backwards: the tools start short of the first planned contact)."""
    path = np.asarray(path_px, float)
    i0 = max(0, k - SHORTFALL_WINDOW)
    sub = path[i0:k + SHORTFALL_WINDOW + 1]
    if len(sub) < 2:
        return 0.0
    _d, s_tip = closest_on_polyline(np.asarray(tip_px, float), sub, open_start=i0 == 0)
    s_k = float(np.linalg.norm(np.diff(path[i0:k + 1], axis=0), axis=1).sum())
    return s_k - s_tip


def _end_direction(path: np.ndarray) -> np.ndarray | None:
    """(2,) unit direction of a polyline's (N,2) last segment; None without one."""
    if len(path) < 2:
        return None
    d = path[-1] - path[-2]
    n = float(np.linalg.norm(d))
    return d / n if n > 1e-9 else None


def past_end_mm(tip_px: np.ndarray, path_px: np.ndarray, mm_per_px: float) -> float:
    """mm at the isocentre the tip (2,) px lies beyond the projected route's end, along its
    last segment (path_px (N,2)); <= 0: not past it (the polyline's own measures stop there)."""
    P = np.asarray(path_px, float)
    u = _end_direction(P)
    return 0.0 if u is None else float(np.dot(np.asarray(tip_px, float) - P[-1], u)) * mm_per_px


def extended_route(path_px: np.ndarray, radius_mm, extra_px: float):
    """(path (N+1,2) px, radii (N+1,) mm): the projected route `path_px` (N,2) and its radii
    (per node or one for all) with the last segment carried on `extra_px` beyond its end at
    the last node's radius; unchanged when extra_px is 0 or the route has no segment."""
    P = np.asarray(path_px, float)
    r = np.broadcast_to(np.asarray(radius_mm, float), (len(P),))
    u = _end_direction(P)
    if extra_px <= 0 or u is None:
        return P, r
    return np.vstack([P, P[-1] + u * extra_px]), np.append(r, r[-1])


def tip_arc_mm(path_px: np.ndarray, k: int, lag_mm: float, mm_per_px: float) -> float:
    """The tip's place along the projected route (mm from its first node): node k's arc
    length less the tip's lag behind it."""
    P = np.asarray(path_px, float)[: k + 1]
    return float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum()) * mm_per_px - lag_mm


def cumulative_arc(points: np.ndarray) -> np.ndarray:
    """(N,) arc length along a polyline (N, D) from its first point, in its units."""
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]


def short_way(roll_deg: float, from_deg: float) -> float:
    """deg: `roll_deg` or a whole turn either side of it, whichever is nearest `from_deg`
    (the tools turn on to a chosen roll the short way round)."""
    return min((roll_deg + w for w in (-360.0, 0.0, 360.0)), key=lambda o: abs(o - from_deg))


def node_reached(tip_px: np.ndarray, path_px: np.ndarray, k: int) -> int:
    """The node (index) the tip's image has reached: the last node at or behind the tip's
    place along the projected path, searched from k - 1 to k + SHORTFALL_WINDOW."""
    path = np.asarray(path_px, float)
    i0 = max(0, k - 1)
    sub = path[i0:k + SHORTFALL_WINDOW + 1]
    if len(sub) < 2:
        return k
    _d, s_tip = closest_on_polyline(np.asarray(tip_px, float), sub)
    s = cumulative_arc(sub)
    return i0 + int(np.searchsorted(s, s_tip + 1e-9, side="right")) - 1


def buckled_mm(state: LoopState, arc_mm: float) -> float:
    """mm of guidewire fed since the stall window opened beyond the tip's advance along the
    projected route to `arc_mm` (`tip_arc_mm`); nan while no window is open."""
    return state.feed_mm - (arc_mm - state.window_arc_mm)


def corridor_half_width_mm(radius_mm, limits: LoopLimits):
    """The route corridor's half width (mm) about a vessel of radius `radius_mm` (mm,
    scalar or array): radius_fraction of it + lumen_margin_mm, at least replan_mm."""
    return np.maximum(limits.replan_mm, limits.radius_fraction * np.asarray(radius_mm, float)
                      + limits.lumen_margin_mm)


def corridor_excess_mm(tip_px: np.ndarray, path_px: np.ndarray, radii_mm: np.ndarray,
                       mm_per_px: float, limits: LoopLimits) -> tuple[float, float, float]:
    """(excess, lateral, tolerance) mm: how far the tip lies outside the corridor of the whole
    projected route (half width radius_fraction * r + lumen_margin_mm, at least replan_mm,
    r the vessel radius interpolated along each segment), its distance to the nearest
    segment and that segment's half width. excess <= 0: the tip is in the route's vessels."""
    p = np.asarray(tip_px, float)
    P = np.asarray(path_px, float)
    r = np.broadcast_to(np.asarray(radii_mm, float), (len(P),))
    if len(P) == 1:
        d = float(np.linalg.norm(p - P[0])) * mm_per_px
        tol = float(corridor_half_width_mm(r[0], limits))
        return d - tol, d, tol
    a, ab = P[:-1], np.diff(P, axis=0)
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum((ab ** 2).sum(1), 1e-12), 0, 1)
    d = np.linalg.norm(a + t[:, None] * ab - p, axis=1) * mm_per_px
    rad = (1 - t) * r[:-1] + t * r[1:]
    tol = corridor_half_width_mm(rad, limits)
    i = int(np.argmin(d - tol))
    return float(d[i] - tol[i]), float(d[i]), float(tol[i])


def wrong_branch_excess_mm(tip_mm, in_wrong_branch: Callable, centres: np.ndarray,
                           radii_mm: np.ndarray, limits: LoopLimits) -> float:
    """mm the back-projected tip (3,) lies outside the route's 3D corridor (`centres` (N,3),
    `radii_mm` (N,) or one for all: `corridor_excess_mm` in the world) when
    `in_wrong_branch(tip_mm)`; nan when it is not in a wrong branch or has no 3D estimate."""
    if tip_mm is None or not in_wrong_branch(np.asarray(tip_mm, float)):
        return float("nan")
    return corridor_excess_mm(tip_mm, centres, radii_mm, 1.0, limits)[0]


def branch_entered_node(tip_mm, centres: np.ndarray, radii_mm, k: int,
                        limits: LoopLimits) -> int:
    """The node j > k + 1 nearest the back-projected tip (3,) mm whose lumen (centre
    `centres[j]` (N,3), radius `radii_mm[j]` + lumen_margin_mm, the radius at most
    branch_narrow times node k's) holds it while it lies clear of every wider lumen of the
    route (2 lumen_margin_mm outside): the tip has entered the narrower vessel the route
    turns into there, ahead of the plan; -1: none (or no 3D estimate). Near an ostium the
    ray's depth is ambiguous: on the twin, tips in the aorta beside the LCCA's ostium were
    back-projected into the LCCA, up to 2.9 mm outside the aorta's lumen."""
    r = np.atleast_1d(np.asarray(radii_mm, float))
    if tip_mm is None or len(r) != len(centres) or k >= len(centres):
        return -1
    d = np.linalg.norm(np.asarray(centres, float) - np.asarray(tip_mm, float), axis=1)
    m = limits.lumen_margin_mm
    narrow = r <= limits.branch_narrow * r[k]
    # clear of every wider lumen of the route: at an ostium the ray's depth is ambiguous
    if np.any(~narrow & (d <= r + 2.0 * m)):
        return -1
    ahead = (np.arange(len(d)) > k + 1) & narrow & (d <= r + m)
    return int(np.argmin(np.where(ahead, d, np.inf))) if ahead.any() else -1


def target_vessel_node(radii_mm, narrow: float) -> int:
    """The first node of the route's last vessel: the last node whose radius (`radii_mm`
    (N,) mm) is at most `narrow` times its predecessor's (an ostium); 0 when none is, or
    the radius is one for all."""
    r = np.atleast_1d(np.asarray(radii_mm, float))
    drops = np.flatnonzero(r[1:] <= narrow * r[:-1])
    return int(drops[-1]) + 1 if len(drops) else 0


def goal_seen(obs: Observation, at_goal: Callable) -> bool:
    """The wire's own tip seen in the goal region (`at_goal`): not the catheter's end that
    perception puts in its place when only the catheter is seen (its jump back reads as
    wire held in the goal: held-out vertebral RCCA 217's false goal)."""
    return bool(obs.found and obs.meta.get("tip_from") != "catheter_end"
                and at_goal(obs.tip_mm, obs.tip_px))


def decide(obs: Observation, expected_px: np.ndarray, expected_mm: np.ndarray,
           points: np.ndarray, k: int, mm_per_px: float, limits: LoopLimits,
           state: LoopState, now: float, at_goal: bool, last_step: bool,
           path_px: np.ndarray | None = None, radius_mm: float | np.ndarray = 0.0,
           wrong_branch_mm: float = float("nan"),
           contact_px: np.ndarray | None = None,
           arc_px: np.ndarray | None = None) -> Decision:
    """The loop's decision after executing the step that should bring the tip to node k.

    "In the right vessel" is judged in the image against the corridor of the whole planned
    route (`corridor_excess_mm`; points/path_px are the lumen centres beside the planned
    contacts, `radius_mm` the vessel radius per node or one for all): the planned contacts
    lie on one wall while the tools may ride another, and a plan may wander back over
    itself. A tip in the corridor but behind or ahead of node k by more than correct_mm along
    the path (`arc_px` (N,2) px: the projected contacts, whose steps the insertions are;
    None: path_px) is corrected by insertion; a tip outside the corridor is retried (retract
    and rotate) and then replanned; one more than max_deviation_mm outside the corridor holds.
    So is a tip whose back-projection lies in a wrong branch, `wrong_branch_mm` outside the
    route's 3D corridor (`wrong_branch_excess_mm`), though its image is in the corridor.
    A tip on schedule but more than align_mm (and at most the vessel's diameter + the
    lumen margin) across the route from the step's planned wall contact (`contact_px` (2,)
    px, `beside_contact_mm`) in a vessel of radius <= align_radius_mm is aligned (turned
    onto that wall), once per step. At the last step a tip more than goal_mm past the
    route's end (`past_end_mm`; the corridor carried on along the last segment) is pulled
    back by a damped part of the overshoot. A wire seen folded (obs.meta["folded"]) is
    retried, held once the retries are spent. A tip in the goal region (`at_goal`) is at the
    goal within goal_mm of the route's end, or when goal_stall_mm more wire has been fed
    than it advanced along the route since the stall window opened (held short by the wall)."""
    if not obs.found:
        lost_for = now - state.last_seen
        if obs.event in ("lost", "end") or now - state.last_frame > limits.no_frame_s:
            return Decision("hold", k, f"no frame for {now - state.last_frame:.2f} s"
                            f" ({obs.event or 'timeout'})", stop=NO_FRAME)
        if obs.meta.get("folded"):  # the fold's apex would pass for the tip: pull it back
            fold = "wire folded back on itself (its image loops at the tip)"
            if state.retries < limits.max_retries:
                return Decision("retry", k, f"{fold}: retract and rotate (attempt "
                                f"{state.retries + 1} of {limits.max_retries})")
            return Decision("hold", k, f"{fold} after {state.retries} retries", stop=DEVIATION)
        if lost_for > limits.tip_lost_s:
            if state.lost_at_edge and state.retries < limits.max_retries:
                return Decision("retry", k, f"tip not seen for {lost_for:.2f} s, last seen at "
                                "the image border (it left the view): retract and rotate "
                                f"(attempt {state.retries + 1} of {limits.max_retries})")
            if state.looks < limits.max_looks:
                return Decision("look", k, f"tip not seen for {lost_for:.2f} s: turn the wire "
                                f"by {limits.look_roll_deg:g} deg to show its tip (look "
                                f"{state.looks + 1} of {limits.max_looks})")
            if (state.hidden_retries < limits.max_hidden_retries
                    and state.retries < limits.max_retries):
                return Decision("retry", k, f"tip not seen for {lost_for:.2f} s after "
                                f"{state.looks} looks: retract and rotate (attempt "
                                f"{state.retries + 1} of {limits.max_retries})", sheathe=True)
            return Decision("hold", k, f"tip not seen for {lost_for:.2f} s "
                            f"(limit {limits.tip_lost_s} s)", stop=TIP_LOST)
        return Decision("continue", k, "tip not seen this frame; coasting")
    along = path_px if arc_px is None or path_px is None else np.asarray(arc_px, float)
    to_end = (along_path_shortfall_px(obs.tip_px, along, len(along) - 1) * mm_per_px
              if path_px is not None and at_goal else 0.0)
    if at_goal and to_end <= limits.goal_mm:
        return Decision("goal", k, "tip inside the goal region", stop=GOAL)
    if at_goal and path_px is not None:
        held = buckled_mm(state, tip_arc_mm(along, len(along) - 1, to_end, mm_per_px))
        if held > limits.goal_stall_mm:  # nan (no window open): False
            return Decision("goal", k, f"tip inside the goal region, {to_end:.1f} mm short of "
                            f"the route's end and held there: {state.feed_mm:.1f} mm of wire "
                            f"fed, the tip advanced {state.feed_mm - held:.1f} mm", stop=GOAL,
                            shortfall_mm=to_end)
    dev = deviation_mm(obs.tip_px, expected_px, mm_per_px)
    beyond = 0.0  # mm past the route's end, at the last step
    if path_px is not None:  # in the image: immune to the depth ambiguity of one view
        short = along_path_shortfall_px(obs.tip_px, along, k) * mm_per_px
        beyond = past_end_mm(obs.tip_px, along, mm_per_px) if last_step else 0.0
        # past the end, the target vessel goes on: so does the corridor, along the last segment
        cor, rad = extended_route(path_px, radius_mm, max(beyond, 0.0) / mm_per_px)
        excess, side, tol = corridor_excess_mm(obs.tip_px, cor, rad, mm_per_px, limits)
    else:
        short = (along_path_shortfall_mm(obs.tip_mm, points, k)
                 if obs.tip_mm is not None else 0.0)
        r = float(np.max(np.atleast_1d(radius_mm)))
        side = dev
        tol = float(corridor_half_width_mm(r, limits))
        excess = side - tol
    if excess > limits.max_deviation_mm:
        return Decision("hold", k, f"tip {excess:.2f} mm outside the route's corridor (limit "
                        f"{limits.max_deviation_mm} mm; {dev:.2f} mm from node {k})",
                        dev, short, stop=DEVIATION)
    if excess > 0 or wrong_branch_mm > limits.wrong_branch_mm:
        where = (f"tip {side:.2f} mm beside the route (corridor {tol:.1f} mm)" if excess > 0
                 else f"tip in a wrong branch, {wrong_branch_mm:.1f} mm outside the route's "
                 "3D corridor")
        if state.retries < limits.max_retries:
            return Decision("retry", k, f"{where}: retract and rotate "
                            f"(attempt {state.retries + 1} of {limits.max_retries})", dev, short)
        if state.replans >= limits.max_replans:
            return Decision("hold", k, f"{where} after {state.replans} replans", dev, short,
                            stop=DEVIATION)
        return Decision("replan", k, where, dev, short)
    j = branch_entered_node(obs.tip_mm, points, radius_mm, k, limits)
    if j > k and not last_step:
        return Decision("skip", k, f"tip inside the lumen of node {j}, in the narrower vessel "
                        f"the route turns into there: continue from node {j}", dev, short,
                        node=j)
    arc_mm = tip_arc_mm(along, k, short, mm_per_px) if path_px is not None else float("nan")
    buckled = buckled_mm(state, arc_mm)
    if buckled > limits.stall_mm and short > limits.correct_mm:
        stall = (f"tip stalls: {state.feed_mm:.1f} mm of wire fed, the tip advanced "
                 f"{arc_mm - state.window_arc_mm:.1f} mm")
        if state.retries >= limits.max_retries:  # never push a caught wire on and on
            why = (f"{stall} after {state.retries} retries: the wire does not advance "
                   "(caught or buckling)")
            if state.replans < limits.max_replans:
                return Decision("replan", k, f"{why}; replan from the observed tip", dev, short,
                                lag_mm=short)
            return Decision("hold", k, f"{why}, {state.replans} replans done", dev, short,
                            stop=DEVIATION, lag_mm=short)
        if state.catheter_follows:  # parked already: the wire goes on again (no retry)
            # a stall needs the tip's place along the projected route: path_px is given
            to_end = tip_arc_mm(along, len(along) - 1, 0.0, mm_per_px) - arc_mm
            if to_end <= limits.park_within_mm:
                return Decision("park", k, f"{stall}, {to_end:.1f} mm before the route's end: "
                                "the catheter stays, the wire alone goes on", dev, short,
                                lag_mm=short, stall_mm=min(buckled, state.feed_mm))
        # only wire fed can be taken back: a tip seen behind where the window opened (the
        # advance negative) gives back all of it, no more (the steps would end behind the start)
        return Decision("retry", k, f"{stall}: retract and rotate (attempt {state.retries + 1}"
                        f" of {limits.max_retries})", dev, short, lag_mm=short,
                        stall_mm=min(buckled, state.feed_mm))
    # a tip ahead is never pulled back (that loses the gained route): when it has passed
    # later nodes, the remaining steps are re-issued from there (skip)
    if short < -limits.skip_mm and path_px is not None and not last_step:
        j = node_reached(obs.tip_px, along, k)
        if j > k:
            return Decision("skip", k, f"tip {-short:.2f} mm ahead of node {k} along the path: "
                            f"continue from node {j}", dev, short, node=j)
    budget = limits.final_corrections if last_step else limits.corrections_per_step
    past = beyond > limits.goal_mm
    if (past or short > limits.correct_mm) and state.step_corrections < budget:
        if state.corrections >= limits.max_corrections:
            return Decision("hold", k, "too many corrections", dev, short, stop=DEVIATION)
        if past:  # the goal behind the tip: the one place a tip is pulled back
            back = float(min(limits.correction_gain * beyond, limits.max_correction_mm))
            return Decision("correct", k, f"tip {beyond:.2f} mm past the route's end: pull "
                            f"the wire back {back:.2f} mm", dev, -back, lag_mm=-beyond)
        lag = short
        short = float(np.clip(limits.correction_gain * short, -limits.max_correction_mm,
                              limits.max_correction_mm))
        return Decision("correct", k, f"tip {dev:.2f} mm off, {short:+.2f} mm along the path",
                        dev, short, lag_mm=lag)
    if contact_px is not None and path_px is not None:
        off = beside_contact_mm(obs.tip_px, contact_px, along, k, mm_per_px)
        r_k = float(np.atleast_1d(radius_mm)[min(k, np.size(radius_mm) - 1)])
        beside = limits.align_mm < off <= 2.0 * r_k + limits.lumen_margin_mm  # on the far wall
        if (beside and r_k <= limits.align_radius_mm and state.step_aligns == 0
                and state.aligns < limits.max_aligns and not state.near_aim):
            return Decision("align", k, f"tip {off:.2f} mm beside the planned wall contact of "
                            f"node {k} (limit {limits.align_mm} mm): turn onto that wall",
                            dev, short)
    if last_step:
        return Decision("continue", k, "last step done, tip not yet at the goal", dev, short)
    return Decision("continue", k, f"tip {dev:.2f} mm from node {k}, in the route's corridor",
                    dev, short)


def second_plane_says(seen: dict) -> str:
    """A second plane's report (`NavigationLoop` second_view) in words."""
    d = seen.get("goal_distance_mm")
    where = f", the tip {d:.1f} mm from the goal's centre" if d is not None else ""
    why = f" ({seen['reason']})" if seen.get("reason") else ""
    return f"second plane: {seen['verdict']}{where}{why}"


ROUTE_END_MM = 10.0  # the route's end direction: over its last this many mm


def route_end_direction(route_mm: np.ndarray, back_mm: float = ROUTE_END_MM):
    """(3,) unit direction of the route (N,3) mm over its last `back_mm` (the whole route
    when shorter); None without length."""
    P = np.asarray(route_mm, float)
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    behind = np.cumsum(seg[::-1])  # length from the end back to each earlier point
    i = len(P) - 2 - int(np.searchsorted(behind, back_mm)) if len(seg) else -1
    d = P[-1] - P[max(i, 0)]
    n = float(np.linalg.norm(d))
    return d / n if n > 1e-9 else None


def goal_lag_correction_mm(seen: dict, route_mm: np.ndarray,
                           limits: LoopLimits) -> tuple[float, float]:
    """(insertion change mm, lag mm): how far the tip the second plane triangulated
    (seen["tip_mm"] (3,)) lies behind the goal's centre (seen["goal_mm"] (3,)) along the
    route's end (`route_end_direction`, route_mm (N,3) mm; +: short, -: past), and the
    correction_gain part of it to insert (at most max_correction_mm). 0 within
    goal_lag_min_mm, for a tip more than the goal's radius (seen["goal_radius_mm"]) off the
    line through the goal's centre along the route's end (another vessel: insertion does
    not bring it there), inside the goal by its margin, or none triangulated."""
    tip, goal = seen.get("tip_mm"), seen.get("goal_mm")
    u = route_end_direction(route_mm)
    if tip is None or goal is None or u is None or seen.get("verdict") == "goal":
        return 0.0, float("nan")
    to_goal = np.asarray(goal, float) - np.asarray(tip, float)
    lag = float(np.dot(to_goal, u))
    beside = float(np.linalg.norm(to_goal - lag * u))
    if abs(lag) <= limits.goal_lag_min_mm or not beside <= seen.get("goal_radius_mm", 0.0):
        return 0.0, lag
    push = limits.correction_gain * lag
    return float(np.clip(push, -limits.max_correction_mm, limits.max_correction_mm)), lag


def goal_lag_correction(seen: dict, k: int, why: str, route_mm: np.ndarray,
                        limits: LoopLimits) -> Decision | None:
    """A correction by `goal_lag_correction_mm` on the second plane's report `seen`; None
    where there is nothing to correct."""
    push, lag = goal_lag_correction_mm(seen, route_mm, limits)
    if not push:
        return None
    move = "push the wire on" if push > 0 else "pull the wire back"
    return Decision("correct", k, f"{why}; {second_plane_says(seen)}, {abs(lag):.1f} mm "
                    f"{'short of' if lag > 0 else 'past'} it along the route: {move} "
                    f"{abs(push):.2f} mm", shortfall_mm=push, lag_mm=lag)


def second_plane_decision(dec: Decision, seen: dict, route_mm: np.ndarray,
                          limits: LoopLimits) -> Decision | None:
    """The decision on a goal the main plane claims (`dec`) once the second plane has
    looked (`seen`; {}: no look): a correction towards the goal's centre where the
    triangulated tip lies short of or past it (`goal_lag_correction`), else the goal kept;
    None where the second plane refutes it (decide again, no goal there)."""
    if not seen:
        return dec
    moved = goal_lag_correction(seen, dec.step, dec.reason, route_mm, limits)
    if moved is not None:
        return moved
    if seen.get("verdict") == "not_goal":
        return None
    return replace(dec, reason=f"{dec.reason}; {second_plane_says(seen)}")


def decide_blind(k: int, blind_steps: int, limits: LoopLimits) -> Decision:
    """The decision after a step whose tip cannot be observed (its node outside the view or
    the wire inside the catheter): open loop, for at most max_blind_steps steps in a row."""
    if blind_steps > limits.max_blind_steps:
        return Decision("hold", k, f"tip not observable for {blind_steps} steps in a row "
                        f"(outside the view or inside the catheter; limit "
                        f"{limits.max_blind_steps})", stop=TIP_LOST)
    return Decision("continue", k, "tip not observable here (outside the view or inside the "
                    "catheter): open loop")


def rolled(axes: dict, deg: float, catheter: bool) -> dict:
    """A copy of `axes` with the guidewire (and the catheter, if `catheter`) turned `deg`."""
    out = dict(axes)
    out["guidewire_rotation_deg"] += deg
    if catheter:
        out["catheter_rotation_deg"] += deg
    return out


def target_axes(step: dict, state: LoopState) -> dict:
    """Absolute axis targets (mm, deg) of a plan step, shifted by the plan base and the
    accumulated insertion correction."""
    out = {a: float(step["absolute"][a]) + state.base[a] for a in AXES}
    out["guidewire_insertion_mm"] += state.insertion_offset_mm
    if state.catheter_follows:  # but never behind the start configuration
        cath = out["catheter_insertion_mm"] + state.insertion_offset_mm
        # nor, for the retries' lead or that floor, nearer the wire's tip than exposed_mm
        # (a tip inside the catheter cannot be seen): the plan's own gap is the plan's
        most = max(cath, out["guidewire_insertion_mm"] - state.exposed_mm)
        out["catheter_insertion_mm"] = min(max(cath + state.catheter_lead_mm,
                                               state.catheter_floor_mm), most)
    if np.isfinite(state.catheter_parked_mm):
        out["catheter_insertion_mm"] = state.catheter_parked_mm
    return rolled(out, state.roll_offset_deg, state.catheter_follows)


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
    commands: int = 0              # moves sent (split parts, retries and corrections included)
    catch_ups: int = 0             # parked catheter brought up over the held wire
    slack_pulls: int = 0           # parked wire pulled back out of its buckle
    aims: int = 0                  # roll sweeps aimed at a shared ostium

    @property
    def success(self) -> bool:
        return self.stop == GOAL


class NavigationLoop:
    """Runs a plan on a robot under observation, correcting and replanning.

    robot: navigator.robot.base.Robot; observer: Observer; project: (N,3) mm -> (N,2) px;
    at_goal: (3,) mm or None, (2,) px -> bool; replan: (start_mm (3,), direction (3,)) ->
    plan or None; sink: called with every event dict (recording, rerun); observable:
    (expected_px (2,), axes dict) -> bool, whether the tip can be seen there at all (inside
    the field of view, wire out of the catheter): where not, the step runs open loop.
    clock: the time decisions are taken on (the frames' clock: monotonic for live sources,
    the twin's simulated time); wall: real time, for latencies and durations. idle: work
    that must not delay a command (writing and logging frames), called after each move is
    sent, while the robot moves, after each frame of a coast on a missed tip, and once at
    the end. near_edge: (2,) px -> bool, a tip seen
    there and then lost has left the view: the loop retracts instead of turning the wire.
    in_wrong_branch: (3,) mm -> bool, the tip lies in a branch off the route (no route
    starts there): when replanning fails there, the tools are pulled back until it is out.
    second_view: Observation -> dict, a biplane's second plane on the tip seen in the
    observation: its "verdict" ("goal", "not_goal" or "unsure") and what it was taken from.
    A goal the main plane sees is claimed unless the second plane refutes it; when the
    steps run out, the second plane is asked whether the tip is at the goal after all.
    Where its triangulated tip ("tip_mm") lies short of or past the goal's centre
    ("goal_mm") along the route, the wire is moved that way first
    (`goal_lag_correction_mm`). shared_ostium: (point (3,), route_dir (3,), other_dirs
    (K, 3)) mm / unit, an ostium the route's branch shares with K others
    (`phantoms.shared_ostium`): with a second view, the roll is aimed before it (`_aim`).
    """

    def __init__(self, robot, observer: Observer, plan, project: Callable,
                 mm_per_px: float, at_goal: Callable, replan: Callable | None = None,
                 limits: LoopLimits = LoopLimits(), sink: Callable[[dict], None] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 wall: Callable[[], float] = time.monotonic,
                 observable: Callable[[np.ndarray, dict], bool] | None = None,
                 node_radius: Callable[[np.ndarray], np.ndarray] | None = None,
                 idle: Callable[[], None] | None = None,
                 near_edge: Callable[[np.ndarray], bool] | None = None,
                 in_wrong_branch: Callable[[np.ndarray], bool] | None = None,
                 second_view: Callable[[Observation], dict] | None = None,
                 shared_ostium: tuple | None = None):
        self.idle = idle or (lambda: None)
        self.shared_ostium = shared_ostium
        self.second_view = second_view
        self.in_wrong_branch = in_wrong_branch or (lambda tip_mm: False)
        self.near_edge = near_edge or (lambda px: False)
        self.observable = observable or (lambda px, axes: True)
        self.node_radius = node_radius or (lambda pts: np.zeros(len(pts)))
        self.robot, self.observer, self.project = robot, observer, project
        self.mm_per_px, self.at_goal, self.replan_fn = mm_per_px, at_goal, replan
        self.limits, self.sink, self.clock = limits, sink or (lambda e: None), clock
        self.wall = wall
        self.state = LoopState(exposed_mm=limits.min_exposed_mm)
        self.decisions: list[dict] = []
        self.latencies_ms: list[float] = []
        self.replan_ms: list[float] = []
        self.fresh_arrival: float | None = None
        self.plan_id = 0  # the plan in force: 0 the first, then the replans count it came at
        self._set_plan(plan)

    def _set_plan(self, plan) -> None:
        self.plan = plan
        ex = plan.get("execution", {}) if isinstance(plan, dict) else {}
        self.state.catheter_follows = ex.get("follow_gap_mm") is not None
        self.follow_gap_mm = float(ex.get("follow_gap_mm") or 0.0)
        # step indices belong to a plan: no step of this one has had its tip in the route
        # yet, and its roll search starts afresh
        self.state.good_step, self.state.trouble_step, self.state.retries = -1, -1, 0
        self.state.catheter_parked_mm = float("nan")
        self.points = node_centres(plan)
        self.contacts = node_points(plan)
        self.contacts_px = np.asarray(self.project(self.contacts), float)
        self.steps = plan_steps(plan)
        self.points_px = np.asarray(self.project(self.points), float)
        radii = node_radii_of(plan)
        self.radii = np.asarray(self.node_radius(self.points) if radii is None else radii, float)

    def _counters(self) -> dict:
        """The state a decision depends on besides the observation (for replay)."""
        st = self.state
        return {"retries": st.retries, "replans": st.replans, "corrections": st.corrections,
                "step_corrections": st.step_corrections, "looks": st.looks,
                "hidden_retries": st.hidden_retries,
                "blind_steps": st.blind_steps, "lost_at_edge": st.lost_at_edge,
                "feed_mm": st.feed_mm, "window_arc_mm": st.window_arc_mm,
                "catheter_follows": st.catheter_follows,
                "catheter_parked_mm": st.catheter_parked_mm, "aligns": st.aligns,
                "step_aligns": st.step_aligns, "slack_pulls": st.slack_pulls,
                "near_aim": st.near_aim}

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
        t0, w0 = self.clock(), self.wall()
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
        self.idle()
        return Outcome(stop, reason, self.state.step, self.state.corrections,
                       self.state.replans, self.decisions, self.wall() - w0,
                       self.latencies_ms, self.replan_ms, self.state.commands,
                       self.state.catch_ups, self.state.slack_pulls, self.state.aims)

    def _command(self, axes: dict, move_id: str, arrival: float | None,
                 watch: bool = False) -> dict:
        """Send one target (split into moves of at most max_rotation_step_deg and
        max_insertion_step_mm) and wait for each; returns the axes sent (limits applied).
        watch (with watch_steps): after each move but the last that inserts the wire, look at
        the tip (`_watched`) and stop there when it has left the route."""
        from navigator.robot.base import AxisPositions

        st = self.state
        if arrival is not None:
            self.latencies_ms.append((self.wall() - arrival) * 1e3)
        axes = dict(axes)
        for a in ("guidewire_insertion_mm", "catheter_insertion_mm"):  # limits before sending
            axes[a] = max(axes[a], self.limits.min_insertion_mm)
        # the catheter never leads the wire (its tip would lose the wire's support)
        axes["catheter_insertion_mm"] = min(axes["catheter_insertion_mm"],
                                            axes["guidewire_insertion_mm"])
        prev = st.last_axes or dict.fromkeys(AXES, 0.0)
        if all(abs(axes[a] - prev[a]) < 1e-6 for a in AXES) and st.last_axes is not None:
            self._emit("skipped", move_id=move_id, reason="same target as the last move")
            return st.last_axes
        turn = max(abs(axes[a] - prev[a]) for a in AXES if a.endswith("_deg"))
        push = max(abs(axes[a] - prev[a]) for a in AXES if a.endswith("_mm"))
        parts = max(1, int(np.ceil(turn / self.limits.max_rotation_step_deg)),
                    int(np.ceil(push / self.limits.max_insertion_step_mm)))
        feeds = axes["guidewire_insertion_mm"] > prev["guidewire_insertion_mm"]
        watch = watch and feeds and self.limits.watch_steps
        for i in range(1, parts + 1):
            target = {a: prev[a] + (axes[a] - prev[a]) * i / parts for a in AXES}
            mid = move_id if i == parts else f"{move_id}-part{i}"
            self._emit("command", move_id=mid, axes=target,
                       latency_ms=self.latencies_ms[-1] if arrival is not None else None)
            self.robot.move(AxisPositions(**target), mid)
            st.commands += 1
            self.idle()
            self.robot.wait_idle(self.limits.move_timeout_s)
            if watch and i < parts and not self._watched(mid, i, parts):
                axes = target
                break
        st.feed_mm += axes["guidewire_insertion_mm"] - prev["guidewire_insertion_mm"]
        st.last_axes = dict(axes)
        return st.last_axes

    def _watched(self, move_id: str, part: int, parts: int) -> bool:
        """Look at the tip between the moves of a step sent in parts ("watch"): False when it
        is seen off the route (`_on_route`) or lost at the image border."""
        obs = self.observer.observe(after=self.clock())
        on = self._on_route(obs) if obs.found else not obs.meta.get("at_border", False)
        self._emit("watch", frame_index=obs.frame_index, move_id=move_id, part=part,
                   parts=parts, tip_px=floats_or_none(obs.tip_px if obs.found else None),
                   on_route=bool(on))
        return bool(on)

    def _observe_until_decided(self, t_cmd: float, k: int,
                               axes: dict) -> tuple[Observation, Decision]:
        """Observe after a command until a decision other than 'coast on a missed tip'.
        The lost-tip and no-frame clocks run from the end of the motion."""
        st, lim = self.state, self.limits
        st.last_seen = max(st.last_seen, t_cmd)
        st.last_frame = max(st.last_frame, t_cmd)
        expect = bool(self.observable(self.points_px[k], axes))
        while True:
            obs = self.observer.observe(after=t_cmd)
            now = self.clock()
            if obs.event == "" and obs.frame_index >= 0:
                st.last_frame = now
            if obs.found or not expect:
                st.last_seen = now
            if obs.found:
                st.looks = st.hidden_retries = 0
                st.lost_at_edge = int(bool(self.near_edge(np.asarray(obs.tip_px, float))))
            elif obs.meta.get("at_border"):  # the segmenter saw the tools run into the edge
                st.lost_at_edge = 1
            if not expect and not obs.found and obs.event == "":
                st.blind_steps += 1
                dec = decide_blind(k, st.blind_steps, lim)
                self.decisions.append(dec.to_dict())
                self._emit("decision", decision=dec.to_dict(), frame_index=obs.frame_index,
                           tip_px=None, tip_mm=None,
                           expected_px=list(map(float, self.points_px[k])),
                           state=self._counters(), observable=False)
                return obs, dec
            st.blind_steps = 0
            st.near_aim = bool(st.aims and obs.found
                               and self._ostium_mm(obs.tip_mm) <= lim.aim_keep_mm)
            at_goal = goal_seen(obs, self.at_goal)
            refuted = at_goal and self._refuted_here(obs)
            wrong = (wrong_branch_excess_mm(obs.tip_mm, self.in_wrong_branch, self.points,
                                            self.radii, lim) if obs.found else float("nan"))
            dec = self._decide(obs, k, now, at_goal and not refuted, wrong)
            if dec.kind == "goal":
                seen = self._second_look(obs, "confirm")
                dec = second_plane_decision(dec, seen, self.points, lim)
                if dec is None:
                    st.refuted_px, refuted = np.asarray(obs.tip_px, float), True
                    dec = self._decide(obs, k, now, False, wrong)
            self.decisions.append(dec.to_dict())
            self._emit("decision", decision=dec.to_dict(), frame_index=obs.frame_index,
                       tip_px=floats_or_none(obs.tip_px),
                       tip_mm=floats_or_none(obs.tip_mm),
                       expected_px=list(map(float, self.points_px[k])), state=self._counters(),
                       radius_mm=float(self.radii[k]), wrong_branch_mm=wrong,
                       goal_refuted=bool(refuted),
                       clock={"now": now, "last_seen": st.last_seen, "last_frame": st.last_frame})
            # without a lost-tip limit (the open loop) nothing waits for the tip to reappear
            if obs.found or dec.kind != "continue" or not np.isfinite(lim.tip_lost_s):
                return obs, dec
            self.idle()  # no command waits on a coast: the logging queued so far is done now

    def _decide(self, obs: Observation, k: int, now: float, at_goal: bool,
                wrong: float) -> Decision:
        return decide(obs, self.points_px[k], self.points[k], self.points, k, self.mm_per_px,
                      self.limits, self.state, now, at_goal, k == len(self.points) - 1,
                      self.points_px, self.radii, wrong, self.contacts_px[k], self.contacts_px)

    def _refuted_here(self, obs: Observation) -> bool:
        """The second plane refuted a goal with the tip's image within refuted_mm of here."""
        at = self.state.refuted_px
        if at is None:
            return False
        off_mm = float(np.linalg.norm(np.asarray(obs.tip_px, float) - at)) * self.mm_per_px
        return off_mm <= self.limits.refuted_mm

    def _second_look(self, obs: Observation | None, why: str) -> dict:
        """The second plane's report (logged) on the tip seen in `obs` (None: in a fresh
        frame of the main plane); {} without a second plane or looks left
        (max_second_looks), or with the tip not seen in the main plane."""
        st = self.state
        if self.second_view is None or st.second_looks >= self.limits.max_second_looks:
            return {}
        obs = self.observer.observe(after=self.clock()) if obs is None else obs
        st.second_looks += 1
        seen = self.second_view(obs) if obs.found else {"verdict": "unsure",
                                                        "reason": "tip not seen"}
        self._emit("second_view", why=why, frame_index=obs.frame_index,
                   tip_px=floats_or_none(obs.tip_px), **seen)
        return {**seen, "frame_index": obs.frame_index}

    def _end_correction(self, seen: dict, why: str) -> bool:
        """With the steps run out: the last step sent again, corrected towards the goal by
        the second plane's look (`goal_lag_correction`); False where it gives no correction."""
        st = self.state
        dec = goal_lag_correction(seen, len(self.points) - 1, why, self.points, self.limits)
        if dec is None:
            return False
        self.decisions.append(dec.to_dict())
        self._emit("decision", decision=dec.to_dict(), frame_index=seen["frame_index"],
                   end_look=True, state=self._counters())
        st.step = len(self.steps) - 1
        st.corrections += 1
        st.insertion_offset_mm += dec.shortfall_mm
        return True

    def _execute(self) -> tuple[str, str]:
        st, lim = self.state, self.limits
        arrival = None
        while True:
            if st.step >= len(self.steps) or st.commands >= lim.max_steps:
                why = ("all plan steps executed" if st.step >= len(self.steps)
                       else f"{st.commands} commands sent")
                seen = self._second_look(None, "end")
                if seen.get("verdict") == "goal":
                    return GOAL, f"{why}; {second_plane_says(seen)}"
                if st.commands >= lim.max_steps or not self._end_correction(seen, why):
                    return STEPS_EXHAUSTED, f"{why} without reaching the goal"
                arrival = None
                continue
            k = st.step + 1  # node the step should bring the tip to
            axes = target_axes(self.steps[st.step], st)
            if (over := self._overfeed_mm(axes)) > lim.max_overfeed_mm:
                return OVERFEED, (f"the next step would put the wire {over:.1f} mm beyond the "
                                  f"route's full insertion (limit {lim.max_overfeed_mm:g} mm):"
                                  " the extra length buckles behind the tip")
            sent = self._command(axes, f"plan{st.replans}-step{st.step}-c{st.commands}",
                                 arrival, watch=True)
            obs, dec = self._observe_until_decided(self.clock(), k, sent)
            arrival = obs.arrival or self.wall()
            if dec.kind in ("goal", "hold"):
                return dec.stop, dec.reason
            if st.step > st.trouble_step and dec.kind == "continue":
                st.retries = 0
            if dec.kind == "continue":
                if obs.found:  # in the route's corridor (else the decision is no continue)
                    st.good_step = st.step
                st.step += 1
                st.step_corrections = st.step_aligns = 0
                if self._aim_due(obs) and self._aim(obs):
                    arrival = None
            elif dec.kind == "align":  # the next pass sends the same step at the roll found
                self._align(obs, k)
                arrival = None
            elif dec.kind == "look":
                self._look(axes)  # the next pass sends the same step, turned
            elif dec.kind == "park":  # from this step on the wire alone goes on
                if self._park(obs, sent, dec.stall_mm):
                    arrival = None  # the catch-up came between that frame and the next
            elif dec.kind == "retry":
                st.insertion_offset_mm -= dec.stall_mm  # take back what only buckled the wire
                st.hidden_retries += int(dec.sheathe)
                if not (self._probe_due(obs) and self._probe()):
                    self._retry(axes, self._wire_led(obs), sheathe=dec.sheathe)
                arrival = None  # the retry's own moves came between that frame and the next
            elif dec.kind == "skip":
                self._skip_to(dec.node)
            elif dec.kind == "correct":
                st.corrections += 1
                st.step_corrections += 1
                st.insertion_offset_mm += dec.shortfall_mm
            elif dec.kind == "replan":
                if self.replan_fn is None:
                    return DEVIATION, f"{dec.reason}: no planner to replan with"
                if not self._replan(obs, axes):
                    self.fresh_arrival = None
                    if st.replans >= lim.max_replans:
                        return PLAN_FAILED, "replanning from the observed tip found no path"
                    # no route from here: search the rolls again on the current plan, from
                    # a base turned by a quarter turn (the replans count bounds this)
                    st.roll_offset_deg = wrap_roll(st.roll_offset_deg + 90.0)
                    st.retries = 0
                    self._emit("search_again", roll_offset_deg=st.roll_offset_deg,
                               replans=st.replans)
                    self._retry(axes, self._wire_led(obs))
                    arrival = None
                if self.fresh_arrival is not None:
                    arrival, self.fresh_arrival = self.fresh_arrival, None
            self._stall_window(obs, dec, k)

    def _overfeed_mm(self, axes: dict) -> float:
        """mm: how far `axes` insert the wire beyond the plan's last step (base included)."""
        end = self.steps[-1]["absolute"]["guidewire_insertion_mm"]
        full = float(end) + self.state.base["guidewire_insertion_mm"]
        return axes["guidewire_insertion_mm"] - full

    def _stall_window(self, obs: Observation, dec: Decision, k: int) -> None:
        """The window over which fed wire is compared with the tip's advance (stall_mm): it
        restarts wherever the tip is seen on schedule or has skipped ahead, and closes on a
        retry, replan, look or park (reopened at the next tip seen). An alignment keeps it:
        it turns the tools in place, and a wire buckling behind a caught tip must not have
        its fed length forgotten at every turn."""
        st = self.state
        if dec.kind in ("retry", "replan", "look", "park"):
            st.window_arc_mm, st.feed_mm = float("nan"), 0.0
            return
        on_time = dec.kind == "continue" and abs(dec.shortfall_mm) <= self.limits.correct_mm
        if obs.found and obs.tip_px is not None and (
                on_time or dec.kind == "skip" or not np.isfinite(st.window_arc_mm)):
            lag = dec.lag_mm if np.isfinite(dec.lag_mm) else dec.shortfall_mm  # as decided
            st.window_arc_mm = tip_arc_mm(self.contacts_px, k, lag, self.mm_per_px)
            st.feed_mm = 0.0
            st.window_catheter_mm = float(st.last_axes["catheter_insertion_mm"])

    def _park(self, obs: Observation, sent: dict, stall_mm: float) -> bool:
        """Park the following catheter (`_take_back_slack`: where it was sent when the tip was
        last on schedule, at most its insertion in `sent`, the axes of the step that
        stalled). Parked already, with its tip seen in `obs` catch_up_depth_mm into the
        route's last vessel, it first catches up park_catch_up_mm over the held wire
        (`_catch_up`), and the wire's `stall_mm` (mm fed without advancing the tip) is
        pulled back (`_pull_slack`); True when a tool moved. On the twin a catheter pushed
        from the aorta loops there and pulls the wire back (classic LCCA 2 and 4: the tip
        from 94 to 78 mm into the LCCA, and out of the view)."""
        st = self.state
        moved, depth = False, self._catheter_depth_mm(obs)
        if not np.isfinite(st.catheter_parked_mm):
            moved = self._take_back_slack(sent)
        else:
            if (depth >= self.limits.catch_up_depth_mm
                    and st.catch_ups < self.limits.max_catch_ups):
                moved = self._catch_up(self.limits.park_catch_up_mm)
            moved = self._pull_slack(stall_mm) or moved
        self._emit("park", catheter_insertion_mm=st.catheter_parked_mm,
                   catheter_depth_mm=depth if np.isfinite(depth) else None)
        return moved

    def _take_back_slack(self, sent: dict) -> bool:
        """Park the catheter where it was sent when the stall window opened, the wire held
        at `sent`: the catheter fed since only bowed into the arch with the wire. True when
        it moved back (sent as a move of its own, and looked at: "take_back")."""
        st = self.state
        cath = stalled = float(sent["catheter_insertion_mm"])
        if self.limits.park_take_back and np.isfinite(st.window_catheter_mm):
            cath = max(min(cath, st.window_catheter_mm), self.limits.min_insertion_mm)
        st.catheter_parked_mm = cath
        if cath >= stalled - 0.5:
            return False
        self._move_and_look("take_back", {"catheter_insertion_mm": st.catheter_parked_mm})
        return True

    def _catheter_depth_mm(self, obs: Observation) -> float:
        """mm along the projected route (lumen centres) from the first node of its last
        vessel (`target_vessel_node`) to the catheter tip seen in `obs`, within that
        vessel's corridor; -inf: not seen, outside it, or a route with no such vessel."""
        c = obs.meta.get("catheter_tip_px")
        first = target_vessel_node(self.radii, self.limits.branch_narrow)
        if c is None or not np.all(np.isfinite(c)) or first == 0:
            return -math.inf
        d, s = closest_on_polyline(np.asarray(c, float), self.points_px[first:])
        tol = float(corridor_half_width_mm(np.max(self.radii[first:]), self.limits))
        return s * self.mm_per_px if d * self.mm_per_px <= tol else -math.inf

    def _catch_up(self, mm: float) -> bool:
        """Advance the parked catheter `mm` over the wire, held (never nearer the wire's
        insertion than twice the plan's follow gap), and look ("catch_up"): the wire pushed
        alone drags a parked catheter back out of the target vessel (classic LCCA 99 on the
        twin: its tip from 53 mm into the LCCA back to the aorta, and the wire's tip caught
        89 mm in; from its second park, 20 mm of catheter first reached the goal)."""
        st = self.state
        here = dict(st.last_axes)
        cath = min(st.catheter_parked_mm + mm, here["guidewire_insertion_mm"]
                   - 2.0 * self.follow_gap_mm)
        if cath <= st.catheter_parked_mm:
            return False
        st.catheter_parked_mm = cath
        st.catch_ups += 1
        self._move_and_look("catch_up", {"catheter_insertion_mm": st.catheter_parked_mm})
        return True

    def _pull_slack(self, stall_mm: float) -> bool:
        """Pull the parked wire back `stall_mm` (at most park_slack_mm, never nearer the
        parked catheter than twice the plan's follow gap), the catheter held, and look
        ("slack"); the steps go on from there. True when it moved. On the twin the wire
        pushed on alone against its stalled tip buckles in the arch and drags the parked
        catheter out of the target vessel (classic LCCA 116: its tip held 38 mm short of the
        goal while 100 mm more wire went in); pulled back 20 mm first, then pushed, it
        reached the goal from that state (`navigator whatif`)."""
        st, lim = self.state, self.limits
        wire = st.last_axes["guidewire_insertion_mm"]
        room = wire - st.catheter_parked_mm - 2.0 * self.follow_gap_mm
        slack = min(stall_mm, lim.park_slack_mm, room)
        if st.slack_pulls >= lim.max_slack_pulls or slack < 0.5:
            return False
        st.slack_pulls += 1
        st.insertion_offset_mm -= slack
        self._move_and_look("slack", {"guidewire_insertion_mm": wire - slack}, slack_mm=slack)
        return True

    def _move_and_look(self, event: str, changed: dict, **data) -> None:
        """Send the axes last sent with `changed` (AXES keys, mm / deg) as a move of its own,
        the other axes held, and look: logged as `event` (a LOOK_EVENTS entry) with
        `changed` and `data`."""
        st = self.state
        self._command(dict(st.last_axes, **changed),
                      f"plan{st.replans}-{event.replace('_', '-')}-c{st.commands}", None)
        seen = self.observer.observe(after=self.clock())
        self._emit(event, frame_index=seen.frame_index, **changed, **data,
                   tip_px=floats_or_none(seen.tip_px if seen.found else None))

    def _look(self, axes: dict) -> None:
        """The tip is hidden (a hook pointing along the beam looks like the catheter's end):
        add look_roll_deg to the tools' roll, so the step is sent again turned in place and
        the tip is looked for anew; the turn stays for the next steps."""
        st = self.state
        st.looks += 1
        st.roll_offset_deg = wrap_roll(st.roll_offset_deg + self.limits.look_roll_deg)
        self._emit("look", attempt=st.looks, roll_offset_deg=st.roll_offset_deg)

    def _align(self, obs: Observation, k: int) -> None:
        """Turn both tools in place through ALIGN_ROLLS_DEG from the present roll (toward a
        zero roll offset, so the tools unwind), observing the tip after each turn, and keep
        the offset whose tip came nearest node k's planned wall contact in the image if that
        at least halves (ALIGN_GAIN) the present roll's distance, else the present roll.
        Every look is logged ("align_check") with its inputs, the choice as "align"."""
        st = self.state
        st.aligns += 1
        st.step_aligns += 1
        base = st.roll_offset_deg

        def look(off: float) -> float:
            seen = self.observer.observe(after=self.clock())
            tip = seen.tip_px if seen.found else None
            error = self._contact_error(tip, k)
            self._emit("align_check", frame_index=seen.frame_index, roll_offset_deg=off,
                       tip_px=floats_or_none(tip), contact_error_mm=error)
            return error

        errors = {0.0: self._contact_error(obs.tip_px, k),
                  **self._turn_through(ALIGN_ROLLS_DEG, f"align{st.aligns}", look)}
        best = min(errors, key=lambda o: errors[o])
        if not errors[best] <= ALIGN_GAIN * errors[0.0]:  # no clear gain: keep the roll it had
            best = 0.0
        turn = short_way(best, list(errors)[-1])
        st.roll_offset_deg = wrap_roll(base + turn)
        st.align_offset_deg += turn
        self._emit("align", attempt=st.aligns, node=k, roll_offset_deg=st.roll_offset_deg,
                   turned_deg=best, errors_mm={f"{o:g}": e for o, e in errors.items()})

    def _turn_through(self, rolls_deg, tag: str, look: Callable[[float], float]) -> dict:
        """Turn both tools (the catheter when it follows) in place from the last target
        through each of `rolls_deg`, signed toward a zero roll offset (the tools unwind),
        calling look(offset) after each turn: {offset: what it returned}, in turn order."""
        st = self.state
        here = dict(st.last_axes)
        sign = 1.0 if st.roll_offset_deg <= 0 else -1.0
        out = {}
        for off in (sign * o for o in rolls_deg):
            self._command(rolled(here, off, st.catheter_follows),
                          f"plan{st.replans}-{tag}-r{off:g}-c{st.commands}", None)
            out[off] = look(off)
        return out

    def _aim_due(self, obs: Observation) -> bool:
        """An aim at the shared ostium is armed, aims are left, a second view is there, and
        the tip is seen within aim_far_mm of the ostium, in the lumen of the route's parent
        vessel (its nodes wider than branch_narrow times the first's) and in no wrong
        branch: it has not entered a branch yet."""
        st, lim = self.state, self.limits
        if (self.shared_ostium is None or self.second_view is None or not st.aim_armed
                or st.aims >= lim.max_aims or not obs.found or obs.tip_mm is None):
            return False
        tip = np.asarray(obs.tip_mm, float)
        r = np.asarray(self.radii, float)
        wide = r > lim.branch_narrow * r[0]  # the route's parent vessel (the aorta)
        in_parent = np.any(wide & (np.linalg.norm(self.points - tip, axis=1)
                                   <= r + lim.lumen_margin_mm))
        return bool(in_parent and not self.in_wrong_branch(tip)
                    and self._ostium_mm(tip) <= lim.aim_far_mm)

    def _ostium_mm(self, tip_mm) -> float:
        """mm from a tip (3,) mm to the shared ostium (inf: none, or no tip)."""
        if self.shared_ostium is None or tip_mm is None:
            return math.inf
        return float(np.linalg.norm(np.asarray(tip_mm, float) - self.shared_ostium[0]))

    def _aim_score(self, seen: dict) -> float:
        """How much more the triangulated tip direction points along the route's branch
        than along the nearest other branch sharing its ostium (-inf: no direction)."""
        d = seen.get("tip_direction")
        if not seen.get("found") or d is None:
            return -math.inf
        d = np.asarray(d, float)
        _point, route_dir, others = self.shared_ostium
        return float(d @ np.asarray(route_dir, float)
                     - np.max(np.asarray(others, float).reshape(-1, 3) @ d))

    def _aim(self, obs: Observation) -> bool:
        """Aim the roll before a shared ostium (one view cannot tell branches that part out
        of its plane): with the tip triangulated aim_near_mm to aim_far_mm from the
        ostium, turn both tools in place through AIM_ROLLS_DEG, triangulating the tip's
        direction after each turn ("aim_check"), and keep the roll whose tip points most
        into the route's branch (`_aim_score`; "aim"). False where the second view puts
        the tip outside that window (nothing moved; the aim stays armed)."""
        st, lim = self.state, self.limits
        seen = self.second_view(obs)
        gap = self._ostium_mm(seen.get("tip_mm") if seen.get("found") else None)
        if not lim.aim_near_mm <= gap <= lim.aim_far_mm:
            self._emit("aim_skipped", frame_index=obs.frame_index, ostium_mm=gap)
            return False
        st.aims += 1
        st.aim_armed = False
        here, base = dict(st.last_axes), st.roll_offset_deg

        def look(off: float) -> float:
            seen_a = self.observer.observe(after=self.clock())
            seen_b = self.second_view(seen_a) if seen_a.found else {"found": False}
            score = self._aim_score(seen_b)
            self._emit("aim_check", frame_index=seen_a.frame_index, roll_offset_deg=off,
                       tip_px=floats_or_none(seen_a.tip_px if seen_a.found else None),
                       tip_mm=seen_b.get("tip_mm"), tip_direction=seen_b.get("tip_direction"),
                       score=score)
            return score

        scores = {0.0: self._aim_score(seen),
                  **self._turn_through(AIM_ROLLS_DEG, f"aim{st.aims}", look)}
        best = max(scores, key=lambda o: scores[o])
        turn = short_way(best, list(scores)[-1])
        self._command(rolled(here, turn, st.catheter_follows),
                      f"plan{st.replans}-aim{st.aims}-c{st.commands}", None)
        st.roll_offset_deg = wrap_roll(base + turn)
        self._emit("aim", attempt=st.aims, ostium_mm=gap, turned_deg=best,
                   roll_offset_deg=st.roll_offset_deg,
                   scores={f"{o:g}": v for o, v in scores.items()})
        return True

    def _contact_error(self, tip_px, k: int) -> float:
        """`beside_contact_mm` of a tip (2,) px at node k (inf: unseen)."""
        if tip_px is None:
            return float("inf")
        return beside_contact_mm(np.asarray(tip_px, float), self.contacts_px[k],
                                 self.contacts_px, k, self.mm_per_px)

    def _back_axes(self, axes: dict, extra_mm: float = 0.0) -> dict:
        """The target `retract_mm` behind the last step whose tip was in the route (both
        tools when the catheter follows; the catheter not behind its floor), at the rolls the
        tools have now; a wire-led retry pulls both `extra_mm` (mm) further, past the floor."""
        st, lim = self.state, self.limits
        g, floor = st.good_step, lim.min_insertion_mm
        back = target_axes(self.steps[g], st) if g >= 0 else dict(axes)
        back["guidewire_insertion_mm"] = max(back["guidewire_insertion_mm"] - lim.retract_mm
                                             - extra_mm, floor)
        if st.catheter_follows:
            back["catheter_insertion_mm"] = max(
                max(back["catheter_insertion_mm"] - lim.retract_mm, st.catheter_floor_mm)
                - extra_mm, floor)
        back["catheter_insertion_mm"] = min(back["catheter_insertion_mm"],
                                            back["guidewire_insertion_mm"])
        prev = st.last_axes or axes
        for a in ("guidewire_rotation_deg", "catheter_rotation_deg"):
            back[a] = prev[a]
        return back

    def _wire_led(self, obs: Observation) -> bool:
        """A retry from `obs` is wire-led: the catheter follows, lead_after_replans replans
        are done and the tip is seen off the route but in no wrong branch (it went on past
        the ostium; in a wrong branch the catheter's angled tip is what turns the wire out:
        wire-led there too, bovine LCCA lost 15 of its 30 runs that replan)."""
        return self._gone_on(obs, self.limits.lead_after_replans)

    def _gone_on(self, obs: Observation, after: int | None) -> bool:
        """`after` replans done (None: never), the catheter following and the tip of this
        retry seen in no wrong branch: it went on past an ostium."""
        st = self.state
        return bool(st.catheter_follows and after is not None and st.replans >= after
                    and obs.found and obs.tip_mm is not None
                    and not self.in_wrong_branch(np.asarray(obs.tip_mm, float)))

    def _probe_due(self, obs: Observation) -> bool:
        """An ostium probe instead of this retry (`_gone_on` from probe_after_replans on, or
        from the first retry on a route through a shared ostium, probe_at_shared_ostium):
        an ostium ahead of the last good step (`_ostium_ahead`) with probes left
        (`_probes_at`), within probe_reach_mm of the tip along the route."""
        lim = self.limits
        after = lim.probe_after_replans
        if after is None and lim.probe_at_shared_ostium and self.shared_ostium is not None:
            after = 0
        if not self._gone_on(obs, after):
            return False
        j = self._ostium_ahead()
        tip = np.asarray(obs.tip_mm, float)
        return (j > 0 and self._probes_at(j) < lim.max_probes
                and self._arc_to_node_mm(tip, j) <= lim.probe_reach_mm)

    def _probes_at(self, j: int) -> int:
        """Probes made at the ostium of route node j: those whose ostium node's lumen
        (centre, radius) meets node j's (a replan moves the nodes; the BCA's and the
        RCCA's ostia on stEVE, 13 mm apart, have lumens 6.8 and 2.9 mm in radius)."""
        c, r = self.points[j], float(self.radii[j])
        return sum(np.linalg.norm(c - p) <= r + rp for p, rp in self.state.probed)

    def _arc_to_node_mm(self, p_mm: np.ndarray, j: int) -> float:
        """mm along the route's node centres from the node nearest `p_mm` (3,) to node j
        (negative: j lies behind it)."""
        arc = cumulative_arc(self.points)
        k = int(np.argmin(np.linalg.norm(self.points - p_mm, axis=1)))
        return float(arc[j] - arc[k])

    def _ostium_ahead(self) -> int:
        """The first node from the last good step on whose radius is at most branch_narrow
        times the widest from the node before that step on (the route enters a narrower
        vessel there: the tip seen at its ostium, in the wide vessel's corridor, has not
        entered it; a node at the ostium's mouth can have a radius between the two, stEVE
        RCCA: aorta 12.8, 9.6, BCA 6.8 mm), and so is the node after it (one narrow node
        is a radius measured across a crease of the wall: stEVE RCCA, 0.07 mm among 3.4);
        -1: none."""
        r = np.asarray(self.radii, float)
        g = max(self.state.good_step, 1)
        narrow = r[g:] <= self.limits.branch_narrow * np.maximum.accumulate(r[g - 1:-1])
        stays = narrow & np.append(narrow[1:], True)
        drops = np.flatnonzero(stays) + g
        return int(drops[0]) if len(drops) else -1

    def _probe(self) -> bool:
        """Ostium probe: both tools pulled back probe_back_mm from where they are (the
        angled catheter before the ostium the wire slid past), then for each turn of
        PROBE_ROLLS_DEG both turned and the wire alone advanced probe_step_mm at a time, up
        to probe_advance_mm, looked at after each ("probe_check"); a tip out of the route's
        corridor (or unseen) ends that turn's try, the wire pulled back. The first tip seen
        in the corridor beyond the ostium keeps its roll, the catheter parked: the loop
        goes on from the node reached (True). None: the wire back at the start (False)."""
        st, lim = self.state, self.limits
        j = self._ostium_ahead()
        st.probed.append((self.points[j].copy(), float(self.radii[j])))
        attempt = len(st.probed)
        if st.commands >= lim.max_steps:
            return False
        start = dict(st.last_axes)
        for a in ("guidewire_insertion_mm", "catheter_insertion_mm"):
            start[a] = max(start[a] - lim.probe_back_mm, lim.min_insertion_mm)
        start["catheter_insertion_mm"] = min(start["catheter_insertion_mm"],
                                             start["guidewire_insertion_mm"])
        self._emit("probe", attempt=attempt, ostium_node=j, back_mm=lim.probe_back_mm)
        tag = f"plan{st.replans}-probe{attempt}"
        self._command(start, f"{tag}-back-c{st.commands}", None)
        self._probe_check(j, 0.0, 0.0)  # the tools settle there (the twin: one solve a look)
        for off in PROBE_ROLLS_DEG:
            turned = rolled(start, off, catheter=True)
            self._command(turned, f"{tag}-r{off:g}-c{st.commands}", None)
            fed, node = 0.0, self._probe_check(j, off, 0.0)
            while fed < lim.probe_advance_mm and node == -1 and st.commands < lim.max_steps:
                fed = min(fed + lim.probe_step_mm, lim.probe_advance_mm)
                on = dict(turned, guidewire_insertion_mm=turned["guidewire_insertion_mm"] + fed)
                self._command(on, f"{tag}-r{off:g}-f{fed:g}-c{st.commands}", None)
                node = self._probe_check(j, off, fed)
            if node >= 0:
                st.roll_offset_deg = wrap_roll(st.roll_offset_deg - st.align_offset_deg + off)
                st.align_offset_deg, st.retries = 0.0, 0
                st.catheter_parked_mm = float(start["catheter_insertion_mm"])
                self._skip_to(node)
                self._emit("probe_found", roll_offset_deg=st.roll_offset_deg, node=node,
                           fed_mm=fed)
                return True
            self._command(turned, f"{tag}-r{off:g}-back-c{st.commands}", None)
        self._command(start, f"{tag}-end-c{st.commands}", None)
        return False

    def _probe_check(self, j: int, off: float, fed: float) -> int:
        """A look during a probe: the node (> j + 1) the tip is seen at in the route's
        corridor beyond the ostium node j, -1 in the corridor short of that, -2 out of it
        or unseen."""
        obs = self.observer.observe(after=self.clock())
        node = -2
        if self._on_route(obs):
            reached = node_reached(obs.tip_px, self.points_px, j)
            node = reached if reached > j + 1 else -1  # a node into the branch
        self._emit("probe_check", frame_index=obs.frame_index, roll_offset_deg=off, fed_mm=fed,
                   tip_px=floats_or_none(obs.tip_px if obs.found else None), node=node)
        return node

    def _retry(self, axes: dict, wire_led: bool = False, sheathe: bool = False) -> None:
        """Closed-loop roll search: pull both tools back `retract_mm` behind where the tip was
        last in the route (out of the wrong branch's ostium), turn both by the next offset of
        RETRY_ROLLS_DEG from the roll that failed, and advance again step by step, observing
        after each: the first roll whose tip stays in the route past the trouble step is kept
        (the retries count restarts there). Wire-led (`_wire_led`): pulled back lead_back_mm
        further, and the catheter stays there while the wire advances. `sheathe` (a tip
        hidden after its looks): the wire is then drawn into the catheter before the turn,
        which straightens a tip hooked back along it."""
        st, lim = self.state, self.limits
        st.catheter_parked_mm = float("nan")  # both tools are pulled back: it follows again
        # pulled back out of where it was aligned: the search turns from the roll before
        st.roll_offset_deg = wrap_roll(st.roll_offset_deg - st.align_offset_deg)
        st.align_offset_deg = 0.0
        if st.retries == 0:
            st.search_base_deg = st.roll_offset_deg
        st.trouble_step = max(st.trouble_step, st.step)
        st.roll_offset_deg = wrap_roll(
            st.search_base_deg + RETRY_ROLLS_DEG[st.retries % len(RETRY_ROLLS_DEG)])
        st.catheter_lead_mm = CATHETER_LEAD_MM if st.retries >= LEAD_AFTER_RETRIES else 0.0
        st.retries += 1
        st.aim_armed = True  # pulled back: the tip comes to the ostium again
        g = st.good_step
        back = self._back_axes(axes, lim.lead_back_mm if wire_led else 0.0)
        if lim.pull_back_only and st.last_axes is not None:
            for a in ("guidewire_insertion_mm", "catheter_insertion_mm"):
                back[a] = min(back[a], st.last_axes[a])
        self._emit("retry", attempt=st.retries, roll_offset_deg=st.roll_offset_deg,
                   back_to_step=g, retract_mm=lim.retract_mm, wire_led=wire_led)
        self._command(back, f"plan{st.replans}-retry{st.retries}-back-c{st.commands}", None)
        back = self._retract_into_route(back)
        turned = dict(back)  # then turn where the tools are free to turn
        if sheathe and back["guidewire_insertion_mm"] > back["catheter_insertion_mm"]:
            turned["guidewire_insertion_mm"] = back["catheter_insertion_mm"]
            self._command(turned, f"plan{st.replans}-retry{st.retries}-sheathe-c{st.commands}",
                          None)
        j = g if g >= 0 else st.step
        ref = target_axes(self.steps[max(j, 0)], st)
        turned["guidewire_rotation_deg"] = ref["guidewire_rotation_deg"]
        if st.catheter_follows:
            turned["catheter_rotation_deg"] = ref["catheter_rotation_deg"]
        self._command(turned, f"plan{st.replans}-retry{st.retries}-turn-c{st.commands}", None)
        if wire_led:  # the wire alone advances; the next retry, or a new plan, frees it
            st.catheter_parked_mm = float(turned["catheter_insertion_mm"])
        # re-advance from the first step beyond the retracted insertion, observing each
        ins = [target_axes(s, st)["guidewire_insertion_mm"] for s in self.steps]
        nxt = next((i for i, v in enumerate(ins) if v > back["guidewire_insertion_mm"] + 0.5),
                   g + 1)
        st.step = min(max(nxt, 0), g + 1) if g >= 0 else max(nxt, 0)
        st.step_corrections = 0

    def _skip_to(self, j: int) -> None:
        """The tip has reached node j ahead of the plan: resume with the step to node j + 1,
        its insertion taken from where the wire is now (the offset absorbs the difference)."""
        st = self.state
        j = int(min(j, len(self.steps) - 1))
        plan_at_j = float(self.steps[j - 1]["absolute"]["guidewire_insertion_mm"]) if j > 0 else 0.0
        now_ins = (st.last_axes or {}).get("guidewire_insertion_mm", 0.0)
        st.insertion_offset_mm = now_ins - st.base["guidewire_insertion_mm"] - plan_at_j
        st.step = j
        st.step_corrections = 0
        st.good_step = j - 1
        self._emit("skip", to_node=j, insertion_offset_mm=st.insertion_offset_mm)

    def _retract_into_route(self, back: dict, leave_branch: bool = False) -> dict:
        """Keep pulling both tools back by `retract_step_mm` while the observed tip is still
        outside the route's corridor (a tip left in a wrong branch's ostium turns into it
        again) or deep in a wrong branch (`wrong_branch_excess_mm`), or with `leave_branch`
        (replanning: no route starts there) anywhere in a wrong branch, at most
        `retract_max_mm` more; stops at the start or when the tip is not seen. Every look is
        logged ("retract_check") with its inputs."""
        st, lim = self.state, self.limits
        extra = 0.0
        while extra < lim.retract_max_mm:
            obs = self.observer.observe(after=self.clock())
            if not obs.found or obs.tip_px is None:
                self._emit("retract_check", frame_index=obs.frame_index, tip_px=None,
                           extra_mm=extra)
                break
            excess, _side, tol = corridor_excess_mm(obs.tip_px, self.points_px, self.radii,
                                                   self.mm_per_px, lim)
            if leave_branch:
                wrong = obs.tip_mm is not None and bool(self.in_wrong_branch(obs.tip_mm))
            else:  # deep in a wrong branch, its image may still lie in the corridor
                wrong = self._deep_in_wrong_branch(obs)
            self._emit("retract_check", frame_index=obs.frame_index,
                       tip_px=list(map(float, obs.tip_px)), excess_mm=excess,
                       corridor_mm=tol, extra_mm=extra, wrong_branch=wrong)
            at_start = back["guidewire_insertion_mm"] <= lim.min_insertion_mm
            if (excess <= 0 and not wrong) or at_start:
                break
            nxt = dict(back)
            for a in ("guidewire_insertion_mm", "catheter_insertion_mm"):
                if a == "guidewire_insertion_mm" or st.catheter_follows:
                    nxt[a] = max(back[a] - lim.retract_step_mm, lim.min_insertion_mm)
            nxt["catheter_insertion_mm"] = min(nxt["catheter_insertion_mm"],
                                               nxt["guidewire_insertion_mm"])
            extra += lim.retract_step_mm
            self._command(nxt, f"plan{st.replans}-retry{st.retries}-back{int(extra)}"
                          f"-c{st.commands}", obs.arrival or None)
            back = nxt
        return back

    def _replan(self, obs: Observation, axes: dict) -> bool:
        """Plan again from the observed tip if it is on the route (`_on_route`) or no step of
        the plan has been; else, or when no route leaves from there, pull the tools back
        into the route (as a retry does) and plan from the tip seen there; when that fails
        with the tip in a wrong branch, pull back until it is out (`in_wrong_branch`) and
        plan once more. The new plan's steps start at the axes it was planned at."""
        st = self.state
        self.fresh_arrival = None
        if ((st.good_step < 0 or self._on_route(obs))
                and self._replan_from(obs, axes, st.step + 1)):
            return True
        if st.good_step < 0 or st.replans >= self.limits.max_replans:
            return False
        back = self._back_axes(axes)
        self._command(back, f"plan{st.replans}-replan-back-c{st.commands}", None)
        back = self._retract_into_route(back)
        again = self._look_again()
        if again.found and self._replan_from(again, back, st.good_step + 1):
            return True
        # still no route: a tip left in a wrong branch is pulled out of it, once
        if (not again.found or again.tip_mm is None or not self.in_wrong_branch(again.tip_mm)
                or st.replans >= self.limits.max_replans):
            return False
        back = self._retract_into_route(back, leave_branch=True)
        again = self._look_again()
        return bool(again.found) and self._replan_from(again, back, st.good_step + 1)

    def _on_route(self, obs: Observation) -> bool:
        """The observed tip lies in the route's corridor and not deep in a wrong branch: its
        back-projection can start a plan (off the route, the ray's wall crossing nearest the
        last estimate is often on the route's vessel while the tip is in the branch)."""
        if not obs.found or obs.tip_px is None:
            return False
        excess, _side, _tol = corridor_excess_mm(obs.tip_px, self.points_px, self.radii,
                                                 self.mm_per_px, self.limits)
        return bool(excess <= 0) and not self._deep_in_wrong_branch(obs)

    def _deep_in_wrong_branch(self, obs: Observation) -> bool:
        """The tip's back-projection lies in a wrong branch, more than wrong_branch_mm
        outside the route's 3D corridor (`wrong_branch_excess_mm`)."""
        return bool(wrong_branch_excess_mm(obs.tip_mm, self.in_wrong_branch, self.points,
                                           self.radii, self.limits)
                    > self.limits.wrong_branch_mm)

    def _look_again(self) -> Observation:
        """A frame after the retraction; the next command is decided on it."""
        again = self.observer.observe(after=self.clock())
        self.fresh_arrival = again.arrival or None
        self._emit("look_again", frame_index=again.frame_index,
                   tip_px=floats_or_none(again.tip_px))
        return again

    def _replan_from(self, obs: Observation, axes: dict, k: int) -> bool:
        """Plan from the observed tip along the route's direction at node k."""
        st = self.state
        if obs.tip_mm is None:  # (only called with a planner: `_execute` holds without one)
            return False
        k = int(np.clip(k, 1, len(self.points) - 1))
        direction = self.points[k] - self.points[max(k - 1, 0)]
        t0 = self.wall()
        new = self.replan_fn(np.asarray(obs.tip_mm, float), direction)
        self.replan_ms.append((self.wall() - t0) * 1e3)
        st.replans += 1
        self._emit("replan", success=new is not None, ms=self.replan_ms[-1],
                   start_mm=list(map(float, obs.tip_mm)))
        if new is None or len(plan_steps(new)) == 0:
            return False
        old, old_base, good = self.plan, dict(st.base), st.good_step
        self._set_plan(new)
        # the new steps start where the tools are: target_axes adds the offsets back
        st.base = {a: axes[a] for a in AXES}
        st.base["guidewire_insertion_mm"] -= st.insertion_offset_mm
        st.base["guidewire_rotation_deg"] -= st.roll_offset_deg
        if st.catheter_follows:  # with the wire out of it (retractions may have pulled it in)
            lim = self.limits
            out = min(axes["catheter_insertion_mm"],
                      axes["guidewire_insertion_mm"] - lim.min_exposed_mm)
            st.catheter_floor_mm = max(out, lim.min_insertion_mm)
            st.base["catheter_insertion_mm"] = (st.catheter_floor_mm - st.insertion_offset_mm
                                                - st.catheter_lead_mm)
            st.base["catheter_rotation_deg"] -= st.roll_offset_deg
        st.step = 0
        st.step_corrections = 0
        st.aim_armed = True
        keep = self._steps_behind(old, new, old_base, good) if self.limits.splice else 0
        if keep > 0:  # the route behind stays the loop's: see splice_plan
            shift = {a: old_base[a] - st.base[a] for a in AXES}
            self._set_plan(splice_plan(old, keep, new, shift))
            st.step, st.good_step = keep + 1, keep  # the bridge ends where the tip was seen
        self.plan_id = st.replans
        plan = self.plan if isinstance(self.plan, dict) else self.plan.to_dict()
        self._emit("plan", plan_id=self.plan_id, plan=plan, spliced_steps=keep)
        return True

    def _steps_behind(self, old, new, old_base: dict, good: int) -> int:
        """How many of the old plan's first steps, up to its last good one, end behind the
        wire's insertion now (st.base: the new plan's start); 0 without a good step (or
        with plans that are not dicts)."""
        if good < 0 or not isinstance(old, dict) or not isinstance(new, dict):
            return 0
        st, ins = self.state, "guidewire_insertion_mm"
        keep = 0
        for s in plan_steps(old)[:good + 1]:
            if float(s["absolute"][ins]) + old_base[ins] - st.base[ins] >= -SPLICE_BEHIND_MM:
                break
            keep += 1
        return keep
