"""`navigator bench loop`: closed loop vs the paper's open loop on the digital twin."""

from __future__ import annotations

import math
import tempfile
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

MODES = {
    # name: (closed_loop, rotation, LoopLimits changed from the defaults[, RunConfig changed])
    "closed": (True, "steered", {}),
    "closed-no-align": (True, "steered", {"align_mm": math.inf}),  # never onto the planned wall
    "closed-wire-led": (True, "steered", {"lead_after_replans": 1}),
    "closed-probe": (True, "steered", {"probe_after_replans": 1}),  # ostium probes
    "closed-probe-early": (True, "steered", {"probe_after_replans": 0}),
    # no probes before a shared ostium (the default before 2026-12-25's thirteenth session)
    "closed-no-ostium-probe": (True, "steered", {"probe_at_shared_ostium": False}),
    "closed-pull-back-only": (True, "steered", {"pull_back_only": True}),  # retries never push
    "closed-park-slack": (True, "steered", {"park_slack_mm": 20.0}),  # parked wire unbuckled
    "closed-no-aim": (True, "steered", {"max_aims": 0}),  # no roll aimed at a shared ostium
    "closed-one-plane": (True, "steered", {}, {"twin_plane_b_deg": None}),  # no second plane
    "closed-biplane": (True, "steered", {}, {"twin_biplane_tracking": True}),  # every tip 3D
    "open-steered": (False, "steered", {"align_mm": math.inf}),
    "open-paper": (False, "paper", {"align_mm": math.inf}),
}


def registration_error_mm(seed: int) -> float:
    """1-2 mm, drawn per seed."""
    return float(np.random.default_rng(10_000 + seed).uniform(1.0, 2.0))


# Replans in the benchmark are bounded by iterations, not by the wall-time deadline, so the
# runs repeat exactly (the twin runs on a simulated clock) and two versions can be compared
# run by run. Two seeds of this many iterations took 19 ms median, 40 ms p90 on the 2-core
# machine (two runs at a time); each replan's wall time is still reported.
REPEATABLE_REPLAN_ITERATIONS = 6000


def one_run(anatomy: str, target: str, seed: int, mode: str, out: str,
            max_steps: int | None = None) -> dict:
    """One twin run with a recording under `out`; its summary plus the paper's tracking error."""
    from dataclasses import replace

    from navigator.analysis.cli import run_analysis
    from navigator.app import RunConfig, run_navigation
    from navigator.errors import NavigatorError
    from navigator.loop import LoopLimits
    from navigator.recording import Recording

    closed, rotation, changed, *rest = MODES[mode]
    config = rest[0] if rest else {}
    rec = Path(out) / run_dir_name(anatomy, target, seed, mode)
    limits = LoopLimits(**changed)
    limits = limits if max_steps is None else replace(limits, max_steps=max_steps)
    cfg = RunConfig(anatomy=anatomy, target=target, seed=seed, record=rec, closed_loop=closed,
                    rotation=rotation, registration_error_mm=registration_error_mm(seed),
                    limits=limits, image_every=10, replan_budget_s=None,
                    replan_iterations=REPEATABLE_REPLAN_ITERATIONS, **config)
    row = {"anatomy": anatomy, "target": target.upper(), "seed": seed, "mode": mode}
    try:
        res = run_navigation(cfg)
    except NavigatorError as err:
        row.update(error=str(err), true_success=False)
        return row
    s = res.summary()
    an = run_analysis([rec], out=rec / "analysis").summary["pooled"]
    row.update({k: s[k] for k in ("stop", "true_success", "true_success_faces", "duration_s",
                                  "corrections", "replans", "aligns",
                                  "catch_ups", "slack_pulls", "aims", "commands",
                                  "latency_ms_median", "latency_ms_max", "replan_ms_max",
                                  "latency_over_budget",
                                  "true_tip_error_mm_max", "steps", "frames")})
    row["stage_ms"] = s["stage_ms"]
    events = list(Recording.open(rec).events())
    looks = [e for e in events if e.get("type") == "second_view"]
    row["second_looks"] = [[e["why"], e["verdict"], e.get("goal_distance_mm")] for e in looks]
    row["second_plane_corrections"] = sum(
        e.get("type") == "decision" and "second plane" in e["decision"]["reason"]
        and e["decision"]["kind"] == "correct" for e in events)
    row["second_plane_refuted"] = sum(e["verdict"] == "not_goal" and e["why"] == "confirm"
                                      for e in looks)
    row["second_plane_goal_at_end"] = sum(e["verdict"] == "goal" and e["why"] == "end"
                                          for e in looks)
    row["probes"] = [sum(e.get("type") == kind for e in events)  # made, wire got in
                     for kind in ("probe", "probe_found")]
    row["ended_in"] = ended_in(anatomy, res.final_true_tip_mm)
    depth = wrong_branch_depths_mm(anatomy, target, _true_tips(rec))
    row["wrong_branch_depth_mm_max"] = round(float(depth.max()), 1) if depth.size else None
    row["wrong_branch_frames_over_10mm"] = int((depth > WRONG_BRANCH_DEEP_MM).sum())
    for key in ("tracking_error_mm", "tracking_error_nearest_mm"):
        for stat in ("max", "mean", "median"):
            row[f"{key}_{stat}"] = an[key].get(stat)
    return row


def run_dir_name(anatomy: str, target: str, seed: int, mode: str) -> str:
    """The run's recording directory under --out: a mesh path by its file's stem (joined as
    it is, an absolute path would put the recording beside the mesh)."""
    return f"{Path(anatomy).stem}-{target}-s{seed}-{mode}"


def ended_in(anatomy: str, tip_mm) -> str | None:
    """Where the twin's true tip ended: "LSA 32 mm" (vessel, mm past its ostium; see
    `phantoms.vessel_at`), None for a mesh or without ground truth."""
    from navigator.anatomy.phantoms import PHANTOMS, vessel_at

    if anatomy not in PHANTOMS or tip_mm is None:
        return None
    name, depth = vessel_at(anatomy, tip_mm)
    return f"{name} {depth:.0f} mm"


WRONG_BRANCH_DEEP_MM = 10.0  # a frame with the true tip this deep in a wrong branch counts
WRONG_BRANCH_FAR_MM = 20.0   # ... and a run whose tip went this deep


def _true_tips(recording: Path) -> np.ndarray:
    """(N, 3) mm: the twin's true guidewire tip in every recorded frame."""
    from navigator.recording import Recording

    tips = [(e.get("truth") or {}).get("guidewire_tip")
            for e in Recording.open(recording).events("frame")]
    return np.asarray([t for t in tips if t is not None], float).reshape(-1, 3)


def wrong_branch_depths_mm(anatomy: str, target: str, tips_mm: np.ndarray) -> np.ndarray:
    """(N,) mm: how deep each true tip (N, 3) lies past the ostium of a phantom branch
    that is neither the target nor on its way (0 elsewhere; empty for a mesh): the wire
    where it should not go, as `phantoms.vessel_at` places it."""
    from navigator.anatomy.phantoms import PHANTOMS, vessel_at
    from navigator.anatomy.regions import ON_THE_WAY

    if anatomy not in PHANTOMS:
        return np.zeros(0)
    t = target.upper()
    ok = {"aorta", t, *ON_THE_WAY.get(t, ())}
    out = np.zeros(len(tips_mm))
    for i, p in enumerate(tips_mm):
        name, depth = vessel_at(anatomy, p)
        out[i] = 0.0 if name in ok else depth
    return out


def _failures_ended_in(rows: list[dict]) -> dict:
    """vessel -> how many runs that missed the goal ended with the true tip in it."""
    n = Counter(r["ended_in"].split()[0] for r in rows
                if not r.get("true_success") and r.get("ended_in"))
    return dict(sorted(n.items()))


def _agg(rows: list[dict]) -> dict:
    ok = [r for r in rows if r.get("true_success")]

    def stat(key, fn):
        v = [r[key] for r in rows if r.get(key) is not None and math.isfinite(r[key])]
        return round(float(fn(v)), 3) if v else None

    ok_faces = [r for r in rows if r.get("true_success_faces")]
    return {"runs": len(rows), "success_rate": round(len(ok) / max(len(rows), 1), 3),
            "success_rate_goal_faces": round(len(ok_faces) / max(len(rows), 1), 3),
            "loop_says_goal": sum(r.get("stop") == "goal" for r in rows),
            "goals_claimed_not_there": sum(r.get("stop") == "goal" and not r.get("true_success")
                                           for r in rows),
            "goals_there_unclaimed": sum(r.get("stop") != "goal" and bool(r.get("true_success"))
                                         for r in rows),
            "second_plane_refuted": stat("second_plane_refuted", sum),
            "second_plane_goal_at_end": stat("second_plane_goal_at_end", sum),
            "second_plane_corrections": stat("second_plane_corrections", sum),
            "time_to_target_s_mean": (round(float(np.mean([r["duration_s"] for r in ok])), 2)
                                      if ok else None),
            "tracking_error_mm_max": stat("tracking_error_mm_max", max),
            "tracking_error_mm_mean": stat("tracking_error_mm_mean", np.mean),
            "tracking_error_mm_median_of_runs": stat("tracking_error_mm_median", np.median),
            # each node against the frame of its plan that came nearest (analysis docstring)
            "tracking_error_nearest_mm_max": stat("tracking_error_nearest_mm_max", max),
            "tracking_error_nearest_mm_mean": stat("tracking_error_nearest_mm_mean", np.mean),
            "tracking_error_nearest_mm_median_of_runs": stat("tracking_error_nearest_mm_median",
                                                             np.median),
            "true_tip_error_mm_max": stat("true_tip_error_mm_max", max),
            "corrections_mean": stat("corrections", np.mean),
            "replans_mean": stat("replans", np.mean),
            "aligns_mean": stat("aligns", np.mean),
            "catch_ups_mean": stat("catch_ups", np.mean),
            "latency_ms_median": stat("latency_ms_median", np.median),
            "latency_ms_max": stat("latency_ms_max", max),
            "commands_over_latency_budget": stat("latency_over_budget", sum),
            "replan_ms_max": stat("replan_ms_max", max),
            "commands_mean": stat("commands", np.mean),
            "failures_ended_in": _failures_ended_in(rows),
            "wrong_branch_depth_mm_max": stat("wrong_branch_depth_mm_max", max),
            "wrong_branch_frames_over_10mm": stat("wrong_branch_frames_over_10mm", sum),
            "runs_over_20mm_into_a_wrong_branch": sum(
                (r.get("wrong_branch_depth_mm_max") or 0) > WRONG_BRANCH_FAR_MM for r in rows),
            **{f"{k}_median": _stage(rows, k) for k in STAGES}}


STAGES = ("segment_ms", "track_ms", "backproject_ms", "perception_ms")


def _stage(rows: list[dict], key: str) -> float | None:
    """Median over runs of each run's median per-frame time of one perception stage (ms)."""
    v = [r["stage_ms"][key] for r in rows if (r.get("stage_ms") or {}).get(key) is not None]
    return round(float(np.median(v)), 2) if v else None


def run_bench(seeds: int, anatomies: list[str], targets: list[str], jobs: int,
              out: Path | None, modes=("closed", "open-paper"),
              max_steps: int | None = None, first_seed: int = 0) -> dict:
    """Every (anatomy, target, seed, mode), seeds first_seed .. first_seed + seeds - 1;
    rows and per-mode aggregates."""
    from navigator.app import LATENCY_BUDGET_MS

    tmp = None
    if out is None:
        tmp = tempfile.TemporaryDirectory(prefix="navigator-bench-loop-")
        out = Path(tmp.name)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = [(a, t, s, m) for a in anatomies for t in targets
             for s in range(first_seed, first_seed + seeds) for m in modes]
    probe = stall_probe()
    try:
        if jobs > 1 and len(tasks) > 1:
            with ProcessPoolExecutor(max_workers=jobs) as ex:
                rows = list(ex.map(one_run, *zip(*tasks), [str(out)] * len(tasks),
                                   [max_steps] * len(tasks)))
        else:
            rows = [one_run(a, t, s, m, str(out), max_steps) for a, t, s, m in tasks]
    finally:
        if tmp is not None:
            tmp.cleanup()
    return {"rows": rows, "modes": {m: _agg([r for r in rows if r["mode"] == m]) for m in modes},
            "comparisons": mode_comparisons(rows, modes),
            "aim": {"success_rate": 1.0, "tracking_error_mm_max": 0.64,
                    "latency_ms_max": LATENCY_BUDGET_MS,
                    "replan_ms_max": 50.0},
            "recordings": None if tmp is not None else str(out), "machine": probe}


def registration_bench(anatomies: list[str], seeds: int, first_seed: int = 0,
                       error_mm: float = 1.5) -> dict:
    """anatomy -> the registration's 3D error (mm) at the carotid goals (the LCCA's and
    RCCA's distal landmarks) over the seeds' landmark picks (`error_mm` each): one plane
    (what the loop's main plane registers) vs the twin's biplane. The view is the runs'
    (LAO 45) centred on the goals and the ascending aorta."""
    from navigator.anatomy import load
    from navigator.app import RunConfig, simulated_biplane_registration, simulated_registration
    from navigator.imaging.carm import load_carm

    out = {}
    for name in anatomies:
        a = load(name)
        goals = np.vstack([a.landmarks[k][-1] for k in ("LCCA", "RCCA")])
        carm = load_carm().with_view(*RunConfig.twin_view_deg).centred_on(
            np.vstack([goals, a.landmarks["ascending_aorta"][:1]]))
        plane_b = carm.with_view(*RunConfig.twin_plane_b_deg)
        errs = {"one_plane": [], "biplane": []}
        for seed in range(first_seed, first_seed + seeds):
            one, _px = simulated_registration(a, carm, error_mm, seed)
            two = simulated_biplane_registration(a, carm, plane_b, error_mm, seed)
            for key, reg in (("one_plane", one), ("biplane", two)):
                errs[key].extend(np.linalg.norm(reg.to_world(goals) - goals, axis=1))
        out[Path(name).stem] = {k: {"median": round(float(np.median(v)), 2),
                                    "p90": round(float(np.percentile(v, 90)), 2),
                                    "max": round(float(np.max(v)), 2)} for k, v in errs.items()}
    return out


def stall_probe(seconds: float = 3.0) -> dict:
    """How often and how long this machine stops a busy Python loop (VM steal, scheduling):
    the gaps of over 10 ms between consecutive clock reads over `seconds`, before the runs.
    Such a stop inside a run shows as a frame-to-command latency over budget (the VM's
    stops count as CPU time too, so no clock inside the guest can tell them apart)."""
    t_end = time.perf_counter() + seconds
    last, gaps = time.perf_counter(), []
    while last < t_end:
        now = time.perf_counter()
        if now - last > 0.010:
            gaps.append((now - last) * 1e3)
        last = now
    return {"probe_s": seconds, "stops_over_10_ms": len(gaps),
            "longest_stop_ms": round(max(gaps), 1) if gaps else 0.0}


def print_table(res: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    c = Console()
    t = Table(title="bench loop: runs")
    cols = ("anatomy", "target", "seed", "mode", "stop", "ended_in", "true_success",
            "duration_s", "commands", "corrections", "replans", "aligns", "tracking_error_mm_max",
            "true_tip_error_mm_max", "latency_ms_max")
    for col in cols:
        t.add_column(col)
    for r in res["rows"]:
        t.add_row(*[str(r.get(col, r.get("error", "")) if col != "stop" else
                        r.get("stop", r.get("error", ""))) for col in cols])
    c.print(t)
    t = Table(title="bench loop: closed loop vs open loop (aim: 100%, <0.64 mm, <50 ms)")
    keys = list(next(iter(res["modes"].values())).keys())
    t.add_column("metric")
    for m in res["modes"]:
        t.add_column(m)
    for k in keys:
        t.add_row(k, *[str(res["modes"][m][k]) for m in res["modes"]])
    c.print(t)
    m = res.get("machine")
    if m:
        c.print(f"machine: a busy loop of {m['probe_s']:g} s before the runs was stopped "
                f"{m['stops_over_10_ms']} times for over 10 ms, the longest "
                f"{m['longest_stop_ms']} ms")
    for name, cmp in (res.get("comparisons") or mode_comparisons(res["rows"],
                                                                 list(res["modes"]))).items():
        print_comparison(cmp, *name.split(" vs "))


def mode_comparisons(rows: list[dict], modes) -> dict:
    """"FIRST vs MODE" -> `paired_comparison` of each later mode's runs with the first's."""
    modes = list(modes)
    of = lambda m: [r for r in rows if r["mode"] == m]  # noqa: E731
    return {f"{modes[0]} vs {m}": paired_comparison(of(modes[0]), of(m)) for m in modes[1:]}


def _run_name(key: tuple) -> str:
    return " ".join(str(k) for k in key)


def paired_comparison(rows_a: list[dict], rows_b: list[dict], by_mode: bool = False) -> dict:
    """Run-for-run comparison of two sets of `bench loop` rows (A: before, B: the change),
    paired by (anatomy, target, seed[, mode]). Success: runs gained and lost, and McNemar's
    exact p (two-sided binomial test on the discordant pairs). Tracking error: the runs'
    mean paper's error (mm) over pairs where both reached the target, with the Wilcoxon
    signed-rank p of the paired differences."""
    from scipy.stats import binomtest, wilcoxon

    def keyed(rows):
        cols = ("anatomy", "target", "seed") + (("mode",) if by_mode else ())
        return {tuple(r[c] for c in cols): r for r in rows}

    a, b = keyed(rows_a), keyed(rows_b)
    keys = sorted(set(a) & set(b), key=str)
    if not keys:
        from navigator.errors import InputError

        raise InputError("no run is in both benchmark results: compare results of the same "
                         "anatomies, targets and seeds (bench loop --json)")
    won = lambda r: bool(r.get("true_success"))  # noqa: E731
    gained = [_run_name(k) for k in keys if won(b[k]) and not won(a[k])]
    lost = [_run_name(k) for k in keys if won(a[k]) and not won(b[k])]
    changed = sum(any(a[k].get(c) != b[k].get(c) for c in ("stop", "commands", "true_success"))
                  for k in keys)
    discordant = len(gained) + len(lost)
    p_success = binomtest(len(gained), discordant).pvalue if discordant else 1.0
    both = [(a[k]["tracking_error_mm_mean"], b[k]["tracking_error_mm_mean"]) for k in keys
            if won(a[k]) and won(b[k]) and a[k].get("tracking_error_mm_mean") is not None
            and b[k].get("tracking_error_mm_mean") is not None]
    ta, tb = (np.asarray(v, float) for v in zip(*both)) if both else (np.zeros(0),) * 2
    diff = tb - ta
    p_error = float(wilcoxon(diff).pvalue) if np.any(diff != 0) else 1.0
    total = lambda rows, c: int(sum(rows[k].get(c) or 0 for k in keys))  # noqa: E731
    return {"pairs": len(keys), "only_in_a": len(set(a) - set(b)),
            "only_in_b": len(set(b) - set(a)),
            "success_a": sum(won(a[k]) for k in keys), "success_b": sum(won(b[k]) for k in keys),
            "gained": gained, "lost": lost, "runs_changed": int(changed),
            "p_success": float(p_success),
            "tracking_pairs": len(both),
            "tracking_error_mm_mean_a": round(float(ta.mean()), 3) if both else None,
            "tracking_error_mm_mean_b": round(float(tb.mean()), 3) if both else None,
            "tracking_error_mm_change": round(float(diff.mean()), 3) if both else None,
            "p_tracking_error": p_error,
            "commands_a": total(a, "commands"), "commands_b": total(b, "commands")}


def print_comparison(cmp: dict, name_a: str = "A", name_b: str = "B") -> None:
    """The paired comparison as a few lines."""
    from rich.console import Console

    c = Console()
    c.print(f"{name_a} vs {name_b}: {cmp['pairs']} paired runs, {cmp['runs_changed']} changed")
    c.print(f"  reached the target: {cmp['success_a']} -> {cmp['success_b']} "
            f"({len(cmp['gained'])} gained, {len(cmp['lost'])} lost; McNemar exact "
            f"p = {cmp['p_success']:.3g})")
    for what in ("gained", "lost"):
        if runs := cmp[what]:
            more = f" and {len(runs) - 8} more" if len(runs) > 8 else ""
            c.print(f"    {what}: {', '.join(runs[:8])}{more}")
    if cmp["tracking_pairs"]:
        c.print(f"  paper's tracking error, mean of the {cmp['tracking_pairs']} runs both reach: "
                f"{cmp['tracking_error_mm_mean_a']} -> {cmp['tracking_error_mm_mean_b']} mm "
                f"(Wilcoxon p = {cmp['p_tracking_error']:.3g})")
    c.print(f"  commands in all: {cmp['commands_a']} -> {cmp['commands_b']}")
