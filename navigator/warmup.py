"""Compile the loop's numba kernels before a run, one group per core, once per install.

numba caches compiled kernels beside their sources (`cache=True`), but the first run on a
new install compiles them all in one process, one after another (52-104 s on the 2-core
machines measured). `precompile` compiles the independent groups in parallel processes instead; the run
then loads them from the cache. When the cache is already warm it costs one file check.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Callable

import numpy as np


def warm_planner() -> None:
    """The RRT's compiled loop (both geometry backends), the surface's BVH and the batched
    wall queries the loop's set-up makes (a plan to the classic RCCA, as the demo's)."""
    from navigator.anatomy import load
    from navigator.app import execution_plan, make_plan, node_radii
    from navigator.twin.params import load_twin_params

    anatomy = load("classic")
    p = make_plan(anatomy, "rcca", 0, attempts=1, more_attempts=0)
    execution_plan(p, "steered", load_twin_params("realistic").zero_bend_direction, anatomy)
    node_radii(anatomy, np.asarray([n.point for n in p.nodes], float))


def warm_twin() -> None:
    """The rod solver, the fluoroscopy renderer and the segmenter, on the tools pushed
    60 mm up the classic phantom, in the twin's view."""
    from navigator.anatomy import load
    from navigator.app import RunConfig, warm_up_perception
    from navigator.imaging.carm import load_carm
    from navigator.imaging.render import FluoroRenderer
    from navigator.planning.start import default_start
    from navigator.robot.base import AxisPositions
    from navigator.twin.mechanics import WireMechanics
    from navigator.twin.params import load_twin_params

    anatomy = load("classic")
    params = load_twin_params("realistic")
    sp, sd = default_start(anatomy)
    mech = WireMechanics(anatomy, params, sp, sd)
    sh = mech.update(AxisPositions(guidewire_insertion_mm=60.0, guidewire_rotation_deg=30.0,
                                   catheter_insertion_mm=45.0, catheter_rotation_deg=30.0))
    carm = load_carm().with_view(*RunConfig.twin_view_deg).centred_on(sh.guidewire)
    renderer = FluoroRenderer(anatomy, carm)
    g, c = params.guidewire, params.catheter
    frames = [renderer.render(sh.guidewire, sh.catheter, g.radius_mm, c.radius_mm,
                              noise="medium", seed=0, bits=bits)[0] for bits in (8, 16)]
    warm_up_perception(carm, frames)


GROUPS: tuple[Callable[[], None], ...] = (warm_planner, warm_twin)


def _kernels() -> list:
    """One dispatcher of each group whose cache tells whether the group is compiled."""
    from navigator.planning import rrt
    from navigator.twin import _rod

    return [rrt.grow, _rod.solve_rod]


def is_cold() -> bool:
    """True when a group's kernel has nothing in numba's disk cache for its current source
    (a new install, sources changed, or the cache flushed)."""
    for disp in _kernels():
        index = getattr(getattr(disp, "_cache", None), "_cache_file", None)
        try:
            if not index._load_index():
                return True
        except Exception:  # no cache (read-only install) or an unreadable index
            return True
    return False


def _jobs(jobs: int | None, groups) -> int:
    """Processes for `groups`: `jobs` (default: the cores), at most one per group."""
    return max(1, min(jobs or os.cpu_count() or 1, len(groups)))


def precompile(say: Callable[[str], None] | None = None, jobs: int | None = None,
               groups=GROUPS, force: bool = False) -> float:
    """Compile `groups` in up to `jobs` (default: the cores) spawned processes when the cache
    is cold (or `force`); returns the wall time (s), 0 when nothing was needed."""
    if not force and not is_cold():
        return 0.0
    jobs = _jobs(jobs, groups)
    if say is not None:
        say(f"compiling the kernels on {jobs} core(s) (first run after an install only)")
    t0 = time.perf_counter()
    failed = []
    with ProcessPoolExecutor(jobs, mp_context=get_context("spawn")) as pool:
        for g, f in [(g, pool.submit(g)) for g in groups]:
            try:
                f.result()
            except Exception as e:  # a speed-up only: the run compiles what is missing
                failed.append(f"{g.__name__}: {type(e).__name__}: {e}")
    wall = time.perf_counter() - t0
    if say is not None:
        say(f"compiled in {wall:.0f} s; later runs load them from numba's cache" if not failed
            else f"precompile failed ({'; '.join(failed)}); the run compiles as it goes")
    return wall


_SERIAL = "for m, n in REFS: getattr(importlib.import_module(m), n)()"
_PARALLEL = ("from navigator.warmup import precompile\n"
             "precompile(groups=tuple(getattr(importlib.import_module(m), n) for m, n in REFS),"
             " jobs=JOBS, force=True)")


def _timed_child(body: str, refs: list, jobs: int, cache_dir: str) -> float:
    """Wall time (s) of a fresh interpreter running `body` with numba's cache in `cache_dir`."""
    code = f"import importlib\nREFS = {refs!r}\nJOBS = {jobs}\n{body}"
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir,
           "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"warm-up child failed:\n{done.stderr[-2000:]}")
    return time.perf_counter() - t0


def bench_warmup(groups=None, jobs: int | None = None) -> dict:
    """First-run compile on an empty numba cache (s): the groups one after another in one
    process (what a run does without `precompile`) vs `precompile` on `jobs` cores, then the
    same groups again on the cache `precompile` left (what the run then pays)."""
    groups = GROUPS if groups is None else groups
    refs = [(g.__module__, g.__qualname__) for g in groups]
    jobs = _jobs(jobs, groups)
    with tempfile.TemporaryDirectory(prefix="navigator-numba-") as tmp:
        serial = _timed_child(_SERIAL, refs, jobs, os.path.join(tmp, "serial"))
        parallel = _timed_child(_PARALLEL, refs, jobs, os.path.join(tmp, "parallel"))
        after = _timed_child(_SERIAL, refs, jobs, os.path.join(tmp, "parallel"))
    return {"groups": [n for _m, n in refs], "jobs": jobs, "serial_cold_s": serial,
            "precompile_s": parallel, "run_after_precompile_s": after,
            "first_run_saved_s": serial - parallel - after}
