"""Numerical validation of the planner (paper, section V-A): success rate vs iterations.

For each anatomy, `trials` seeded random start points in the descending aorta; for each
target one planner run per start point (planner seed = trial index) records the iteration
at which the goal was first reached. A subset of the trials also runs on the linear-scan
reference backend (same seeds: the same trees) to measure both per-iteration times in the
same run, and each anatomy grows one goal-less tree for a fixed number of iterations on both
backends (per-iteration time at a known tree growth, where the reference's linear scans over
the tree and the faces show). Times are wall clock (the contract's time_s) and CPU time
(robust to other load on the machine). Writes planner_trials.csv, planner_success.png, planner_summary.json to `out`.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

PAPER = {"ms_per_iteration": 0.439, "iterations_to_100pct_worst": 52_000,
         "seconds_to_100pct_worst": 22.8, "physics_planner_ms_per_iteration": 10.7}
CSV_FIELDS = ("anatomy", "target", "trial", "backend", "seed", "success", "iterations",
              "time_s", "cpu_s", "us_per_iteration", "tree_size", "path_nodes", "glide", "rebound",
              "launch", "start_x", "start_y", "start_z", "dir_x", "dir_y", "dir_z")

_ANATOMIES: dict = {}
WARNINGS: list[str] = []


def _anatomy(spec: str, faces: int | None):
    key = (spec, faces)
    if key not in _ANATOMIES:
        from navigator.anatomy import load
        from navigator.errors import InputError

        try:
            _ANATOMIES[key] = load(spec, faces=faces)
        except InputError as err:
            if spec not in ("classic", "bovine", "vertebral"):
                raise
            # a phantom that fails validation at this resolution (e.g. a few degenerate
            # faces at 100k): benchmark the builder's mesh anyway and say so
            from navigator.anatomy.phantoms import build_phantom

            _ANATOMIES[key] = build_phantom(spec, faces=faces or 1000)
            WARNINGS.append(f"{spec} at {faces} faces failed validation ({err}); "
                            "benchmarked the phantom builder's mesh as is")
    return _ANATOMIES[key]


def _catheter_for(spec: str, faces, target: str, catheter: str, theta_paper: float):
    """(name, theta_deg) of the catheter used for one anatomy-target pair."""
    if catheter == "paper":
        return "paper", float(theta_paper)
    from navigator.planning.inventory import choose_catheter, load_inventory, route_takeoffs

    inv = load_inventory()
    if catheter == "auto":
        c, _ = choose_catheter(inv, route_takeoffs(_anatomy(spec, faces), target.upper()))
    else:
        c = inv.catheter(catheter)
    return c.name, float(c.theta_deg)


def start_points(spec: str, faces: int | None, trials: int, seed: int):
    """(points (n,3), directions (n,3)) of the benchmark for one anatomy."""
    from navigator.planning.start import random_starts

    return random_starts(_anatomy(spec, faces), trials, seed=seed)


def run_chunk(spec: str, faces: int | None, target: str, trials: list[int], P: np.ndarray,
              D: np.ndarray, params_dict: dict, backend: str) -> list[dict]:
    """Plan from each start point in the chunk; one CSV row per trial."""
    from navigator.planning.planner import PlannerParams, plan

    an = _anatomy(spec, faces)
    rows = []
    for k, i in enumerate(trials):
        params = replace(PlannerParams(**params_dict), seed=int(i))
        p = plan(an, target, start_point=P[k], start_direction=D[k], params=params,
                 backend=backend)
        c = p.primitive_counts
        rows.append({"anatomy": spec, "target": p.target, "trial": int(i), "backend": backend,
                     "seed": int(i), "success": int(p.success), "iterations": p.iterations,
                     "time_s": p.time_s, "cpu_s": p.stats["cpu_s"], "us_per_iteration": 1e6 * p.time_s / max(p.iterations, 1),
                     "tree_size": p.tree_size, "path_nodes": len(p.nodes),
                     "glide": c["glide"], "rebound": c["rebound"], "launch": c["launch"],
                     "start_x": P[k][0], "start_y": P[k][1], "start_z": P[k][2],
                     "dir_x": D[k][0], "dir_y": D[k][1], "dir_z": D[k][2]})
    return rows


def fixed_budget(spec: str, faces: int | None, iterations: int, params_dict: dict,
                 backend: str, seed: int = 0) -> dict:
    """Grow a tree for exactly `iterations` iterations (no goal) from the default start:
    per-iteration wall and CPU time of one backend at a known tree growth."""
    from navigator.planning.planner import (PlannerParams, context, grow_tree,
                                            root_direction)
    from navigator.planning.start import default_start, start_node

    an = _anatomy(spec, faces)
    ctx = context(an)
    S = ctx.S
    params = replace(PlannerParams(**params_dict), max_iterations=int(iterations), seed=seed)
    sp, sd = default_start(an, S)
    q0, f0, n0 = start_node(S, sp, sd, backend=backend)
    no_goal = np.zeros(an.n_faces, dtype=np.bool_)
    _goal, avoid = ctx.masks_for(an, "LCCA", None)
    v0 = root_direction(sd, n0, params.tau_bend_deg)
    T, st, dt = grow_tree(S, no_goal, avoid, (q0, f0, n0, v0), params, backend)
    return {"anatomy": spec, "backend": backend, "iterations": int(iterations),
            "tree_size": T.n, "us_per_iteration": 1e6 * dt / max(iterations, 1),
            "cpu_us_per_iteration": 1e6 * T.cpu_s / max(iterations, 1)}


def wilson(k: np.ndarray, n: int, z: float = 1.959964) -> tuple[np.ndarray, np.ndarray]:
    """95% Wilson score interval (lo, hi) of k successes out of n."""
    k = np.asarray(k, dtype=float)
    if n == 0:
        return np.zeros_like(k), np.ones_like(k)
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return np.clip(c - h, 0, 1), np.clip(c + h, 0, 1)


def success_curve(iters: np.ndarray, success: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Number of trials that reached the goal within each iteration budget of `grid`."""
    reached = np.sort(np.asarray(iters)[np.asarray(success, bool)])
    return np.searchsorted(reached, grid, side="right")


def summarise(rows: list[dict], anatomies, targets, iterations: int) -> dict:
    """Per anatomy-target: rate, iterations/seconds to 100%, us/iteration fast vs reference."""
    out = {}
    for a in anatomies:
        for t in targets:
            tgt = t.upper()
            fast = [r for r in rows if r["anatomy"] == a and r["target"] == tgt
                    and r["backend"] == "fast"]
            ref = [r for r in rows if r["anatomy"] == a and r["target"] == tgt
                   and r["backend"] == "reference"]
            if not fast:
                continue
            n = len(fast)
            ok = [r for r in fast if r["success"]]
            all_ok = len(ok) == n
            it_f = sum(r["iterations"] for r in fast)
            us_fast = 1e6 * sum(r["time_s"] for r in fast) / max(it_f, 1)
            cpu_fast = 1e6 * sum(r["cpu_s"] for r in fast) / max(it_f, 1)
            entry = {"trials": n, "success_rate": len(ok) / n,
                     "iterations_to_100pct": max(r["iterations"] for r in ok) if all_ok else None,
                     "seconds_to_100pct": max(r["time_s"] for r in ok) if all_ok else None,
                     "median_iterations": float(np.median([r["iterations"] for r in ok])) if ok else None,
                     "mean_us_per_iteration_fast": us_fast,
                     "mean_cpu_us_per_iteration_fast": cpu_fast}
            if ref:
                same = {r["trial"] for r in ref}
                fs = [r for r in fast if r["trial"] in same]
                us_ref = 1e6 * sum(r["time_s"] for r in ref) / max(sum(r["iterations"] for r in ref), 1)
                us_fs = 1e6 * sum(r["time_s"] for r in fs) / max(sum(r["iterations"] for r in fs), 1)
                cpu_ref = 1e6 * sum(r["cpu_s"] for r in ref) / max(sum(r["iterations"] for r in ref), 1)
                identical = all(
                    any(f["trial"] == r["trial"] and f["iterations"] == r["iterations"]
                        and f["success"] == r["success"] for f in fs) for r in ref)
                entry.update({"reference_trials": len(ref),
                              "mean_us_per_iteration_reference": us_ref,
                              "mean_cpu_us_per_iteration_reference": cpu_ref,
                              "mean_us_per_iteration_fast_same_trials": us_fs,
                              "speedup_reference_over_fast": us_ref / us_fs if us_fs > 0 else None,
                              "reference_same_result": identical})
            out[f"{a}/{tgt}"] = entry
    return out


def plot(rows: list[dict], anatomies, targets, iterations: int, path: Path) -> Path:
    """Success vs iterations, 95% Wilson bands, one panel per anatomy (paper's figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = np.linspace(0, iterations, 301)
    fig, axes = plt.subplots(1, len(anatomies), figsize=(4.2 * len(anatomies), 3.6),
                             sharey=True, squeeze=False)
    colours = {"LCCA": "tab:blue", "RCCA": "tab:red"}
    for ax, a in zip(axes[0], anatomies):
        for t in targets:
            tgt = t.upper()
            rs = [r for r in rows if r["anatomy"] == a and r["target"] == tgt
                  and r["backend"] == "fast"]
            if not rs:
                continue
            n = len(rs)
            k = success_curve([r["iterations"] for r in rs], [r["success"] for r in rs], grid)
            lo, hi = wilson(k, n)
            c = colours.get(tgt)
            ax.plot(grid, 100 * k / n, color=c, label=f"{tgt} (n={n})")
            ax.fill_between(grid, 100 * lo, 100 * hi, color=c, alpha=0.2, linewidth=0)
        ax.set_title(a)
        ax.set_xlabel("iterations")
        ax.set_xlim(0, iterations)
        ax.set_ylim(0, 101)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
    axes[0][0].set_ylabel("success rate (%)")
    fig.suptitle("Contact-aware RRT: success vs iterations (95% Wilson intervals)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run_bench(trials: int = 100, iterations: int = 60_000,
              anatomies=("classic", "bovine", "vertebral"), targets=("lcca", "rcca"),
              jobs: int | None = None, faces: int | None = None, out: Path = Path("/tmp/navigator_bench_planner"),
              reference_trials: int | None = None, seed: int = 0, params=None,
              progress: bool = True, fixed_iterations: int = 10_000,
              catheter: str = "paper") -> dict:
    """Run the benchmark; returns the JSON summary (also written with CSV and PNG to out).

    catheter: "paper" (params.theta_deg, 30 degrees as in the paper), "auto" (per anatomy
    and target, the inventory catheter the failure bound picks) or an inventory name.
    """
    from navigator.planning.planner import PlannerParams

    params = replace(params or PlannerParams(), max_iterations=int(iterations))
    base_pdict = asdict(params)
    jobs = jobs or max(1, os.cpu_count() or 1)
    if reference_trials is None:
        reference_trials = max(1, min(trials, math.ceil(trials / 20)))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    starts = {a: start_points(a, faces, trials, seed) for a in anatomies}
    tasks = []
    chunk = max(1, math.ceil(trials / (4 * jobs)))
    tools = {}
    for a in anatomies:
        P, D = starts[a]
        for t in targets:
            name, theta = _catheter_for(a, faces, t, catheter, params.theta_deg)
            tools[f"{a}/{t.upper()}"] = {"catheter": name, "theta_deg": theta}
            pdict = asdict(replace(params, theta_deg=theta))
            for j in range(0, trials, chunk):
                ids = list(range(j, min(trials, j + chunk)))
                tasks.append((a, faces, t, ids, P[ids], D[ids], pdict, "fast"))
            for i in range(min(reference_trials, trials)):
                tasks.append((a, faces, t, [i], P[[i]], D[[i]], pdict, "reference"))
    rows: list[dict] = []
    total = sum(len(t[3]) for t in tasks)
    bar = None
    if progress:
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                   TimeElapsedColumn, TimeRemainingColumn)

        bar = Progress(TextColumn("planner bench"), BarColumn(), MofNCompleteColumn(),
                       TimeElapsedColumn(), TimeRemainingColumn(), transient=True)
        bar.start()
        job = bar.add_task("runs", total=total)
    try:
        if jobs == 1:
            for task in tasks:
                rows += run_chunk(*task)
                if bar:
                    bar.advance(job, len(task[3]))
        else:
            with ProcessPoolExecutor(max_workers=jobs) as pool:
                futs = {pool.submit(run_chunk, *task): len(task[3]) for task in tasks}
                for f in as_completed(futs):
                    rows += f.result()
                    if bar:
                        bar.advance(job, futs[f])
    finally:
        if bar:
            bar.stop()
    rows.sort(key=lambda r: (r["anatomy"], r["target"], r["backend"], r["trial"]))
    fixed = {}
    if fixed_iterations > 0:
        for a in anatomies:
            f = fixed_budget(a, faces, fixed_iterations, base_pdict, "fast", seed)
            r = fixed_budget(a, faces, fixed_iterations, base_pdict, "reference", seed)
            fixed[a] = {"iterations": fixed_iterations, "tree_size": f["tree_size"],
                        "same_tree": f["tree_size"] == r["tree_size"],
                        "us_per_iteration_fast": f["us_per_iteration"],
                        "us_per_iteration_reference": r["us_per_iteration"],
                        "cpu_us_per_iteration_fast": f["cpu_us_per_iteration"],
                        "cpu_us_per_iteration_reference": r["cpu_us_per_iteration"],
                        "speedup_reference_over_fast": (r["us_per_iteration"]
                                                        / max(f["us_per_iteration"], 1e-9))}
    with open(out / "planner_trials.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        w.writeheader()
        w.writerows(rows)
    png = plot(rows, list(anatomies), list(targets), iterations, out / "planner_success.png")
    summary = {"trials": trials, "iterations": iterations, "jobs": jobs, "faces": faces,
               "faces_actual": {a: _anatomy(a, faces).n_faces for a in anatomies},
               "reference_trials": reference_trials, "params": base_pdict,
               "wall_time_s": time.perf_counter() - t_start, "paper": PAPER,
               "catheter": catheter, "tools": tools, "warnings": sorted(set(WARNINGS)),
               "pairs": summarise(rows, anatomies, targets, iterations),
               "fixed_budget": fixed,
               "files": {"csv": str(out / "planner_trials.csv"), "png": str(png),
                         "json": str(out / "planner_summary.json")}}
    pairs = summary["pairs"].values()
    fast = [p["mean_us_per_iteration_fast"] for p in pairs]
    ref = [p["mean_us_per_iteration_reference"] for p in pairs if "mean_us_per_iteration_reference" in p]
    fs = [p["mean_us_per_iteration_fast_same_trials"] for p in pairs
          if "mean_us_per_iteration_fast_same_trials" in p]
    worst_s = [p["seconds_to_100pct"] for p in pairs]
    worst_it = [p["iterations_to_100pct"] for p in pairs]
    summary["overall"] = {
        "all_pairs_100pct": all(s is not None for s in worst_s),
        "worst_seconds_to_100pct": max(worst_s) if all(s is not None for s in worst_s) else None,
        "worst_iterations_to_100pct": max(worst_it) if all(s is not None for s in worst_it) else None,
        "mean_us_per_iteration_fast": float(np.mean(fast)) if fast else None,
        "mean_cpu_us_per_iteration_fast": (float(np.mean([p["mean_cpu_us_per_iteration_fast"]
                                                          for p in pairs])) if fast else None),
        "mean_us_per_iteration_reference": float(np.mean(ref)) if ref else None,
        "speedup_reference_over_fast": (float(np.mean(ref)) / float(np.mean(fs))
                                        if ref and fs else None),
        "speedup_over_paper_ms": (PAPER["ms_per_iteration"] * 1e3 / float(np.mean(fast))
                                  if fast else None)}
    (out / "planner_summary.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    return summary
