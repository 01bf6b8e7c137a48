"""Benchmark of the wire mechanics: time per `update` along a plan-like command sequence.

The guidewire is pushed from the descending aorta in equal steps while its rotation swings
+-30 deg and the catheter follows 40 mm behind; both parameter sets run on the same
anatomy, and the per-update times are printed next to the loop's 50 ms budget.
"""

from __future__ import annotations

import math
import time

import numpy as np

BUDGET_MS = 50.0  # per-frame budget of the closed loop (issue 6)


def _anatomy(spec: str, faces: int):
    if spec in ("tube", "bend"):
        from navigator.anatomy import shapes

        a = (shapes.straight_tube(300.0, 12.5, faces) if spec == "tube"
             else shapes.bend(40.0, 12.5, 90.0, 40.0, faces=faces))
        return a, np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, 1.0])
    from navigator.anatomy.phantoms import build_phantom

    a = build_phantom(spec, faces=faces)
    return a, a.landmarks["descending_aorta"][0] + [0.0, 0.0, 1.0], np.array([0.0, 0.0, 1.0])


def run_bench(anatomy: str = "classic", steps: int = 60, step_mm: float = 5.0,
              faces: int = 1000, sets=("perfect", "realistic")) -> dict:
    """{set: {median_ms, p90_ms, max_ms, total_s, mean_iterations, unconverged, ...}}."""
    from navigator.robot.base import AxisPositions
    from navigator.twin.mechanics import WireMechanics
    from navigator.twin.params import load_twin_params

    a, entry, direction = _anatomy(anatomy, faces)
    out = {}
    for name in sets:
        m = WireMechanics(a, load_twin_params(name), entry, direction)
        m.update(AxisPositions(0.5, 0.0, 0.0, 0.0))  # compile outside the timing
        ts, its, bad = [], [], 0
        for k in range(1, steps + 1):
            L = step_mm * k
            cmd = AxisPositions(L, 30.0 * math.sin(k / 5.0), max(0.0, L - 40.0), 0.0)
            t0 = time.perf_counter()
            sh = m.update(cmd)
            ts.append(time.perf_counter() - t0)
            its.append(sh.iterations)
            bad += not sh.converged
        t = np.array(ts) * 1e3
        out[name] = {"anatomy": anatomy, "faces": int(a.n_faces), "updates": steps,
                     "step_mm": step_mm, "median_ms": float(np.median(t)),
                     "p90_ms": float(np.percentile(t, 90)), "max_ms": float(t.max()),
                     "total_s": float(t.sum() / 1e3), "mean_iterations": float(np.mean(its)),
                     "unconverged": int(bad),
                     "tip_mm": [round(float(v), 2) for v in sh.guidewire_tip]}
    return out


def format_table(res: dict) -> str:
    head = (f"{'set':<10} {'median ms':>9} {'p90 ms':>8} {'max ms':>8} {'total s':>8} "
            f"{'iter':>5} {'unconv':>6}   vs budget {BUDGET_MS:.0f} ms/update")
    lines = [head]
    for name, r in res.items():
        verdict = "within" if r["median_ms"] <= BUDGET_MS else "OVER"
        lines.append(f"{name:<10} {r['median_ms']:9.1f} {r['p90_ms']:8.1f} {r['max_ms']:8.1f} "
                     f"{r['total_s']:8.2f} {r['mean_iterations']:5.1f} {r['unconverged']:6d}"
                     f"   median {verdict} budget")
    r0 = next(iter(res.values()))
    lines.append(f"({r0['updates']} updates of {r0['step_mm']} mm on {r0['anatomy']}, "
                 f"{r0['faces']} faces)")
    return "\n".join(lines)
