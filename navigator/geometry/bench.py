"""Per-query latency of the `fast` (BVH) and `reference` (linear scan) kernels.

Each query kind is timed as single calls made from inside a compiled loop (the way the
planner calls them): chunks of distinct random queries, each run once, time / calls per
chunk, median over chunks (robust to a busy machine preempting some chunks). The cost of
one call from Python (boxing the Surface) is timed separately.
"""

from __future__ import annotations

import time

import numpy as np
from numba import njit

QUERIES = ("sample_surface", "closest_point", "ray_first_hit", "contains",
           "adjacent_face_toward")


def aim_us(faces: int) -> float:
    """The latency aim per single query (issue 2): 2 us at ~1k faces, 5 us at ~100k."""
    return 2.0 if faces <= 10_000 else 5.0


def bench_mesh(faces: int):
    """(anatomy, description): the classic phantom at `faces`, or a capped tube fallback."""
    from navigator.geometry.meshes import capped_tube

    try:
        from navigator.anatomy.phantoms import build_phantom
    except ImportError:
        return capped_tube(faces), "capped tube (phantom builder not importable)"
    try:
        return build_phantom("classic", faces=faces), "classic phantom"
    except Exception as err:  # the phantom builder failing must not hide the benchmark
        return capped_tube(faces), f"capped tube (classic phantom failed: {err})"


def make_queries(S, n: int, seed: int = 0) -> dict:
    """Random queries (mm) of the kinds the planner makes, as flat arrays."""
    from navigator.geometry import sample_points

    rng = np.random.default_rng(seed)
    P, F = sample_points(S, n, rng)
    N = S.normals[F]
    inner = P - N * rng.uniform(0.05, 1.0, (n, 1))  # 0.05-1 mm inside the wall
    D = rng.normal(size=(n, 3))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    D = np.where((D * N).sum(axis=1, keepdims=True) > 0, -D, D)  # into the lumen
    lo, hi = S.bounds
    box = lo + (hi - lo) * rng.random((n, 3))
    # contains: every other point within 1 mm of the wall, on either side
    box[1::2] = (P - N * rng.uniform(-1.0, 1.0, (n, 1)))[1::2]
    T = rng.normal(size=(n, 3))
    T -= (T * N).sum(axis=1, keepdims=True) * N
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    return {"R": rng.random((n, 3)), "inner": inner, "surf": P, "face": F.astype(np.int64),
            "dir": D, "box": box, "tangent": T}


# The timing loops are not cached: typed on the kernel passed in, every process would add
# one more entry to the on-disk cache (it grew to 50 and then failed to save).
@njit
def _loop_sample(kernel, S, R):
    acc = 0.0
    for i in range(R.shape[0]):
        p, f = kernel(S, R[i, 0], R[i, 1], R[i, 2])
        acc += p[0] + f
    return acc


@njit
def _loop_closest(kernel, S, P):
    acc = 0.0
    for i in range(P.shape[0]):
        q, f, d = kernel(S, P[i])
        acc += d + f
    return acc


@njit
def _loop_ray(kernel, S, O, D, F):
    acc = 0.0
    for i in range(O.shape[0]):
        t, f, q = kernel(S, O[i], D[i], np.inf, F[i])
        acc += f + (t if f >= 0 else 0.0)
    return acc


@njit
def _loop_contains(kernel, S, P):
    acc = 0
    for i in range(P.shape[0]):
        acc += kernel(S, P[i])
    return acc


@njit
def _loop_adjacent(kernel, S, F, P, T):
    acc = 0
    for i in range(F.shape[0]):
        a, k = kernel(S, F[i], P[i], T[i])
        acc += a + k
    return acc


def _run(name: str, kernel, S, q: dict, n: int, chunk: int) -> float:
    """Seconds per single call of `kernel` from a compiled loop, over n queries."""
    if name == "sample_surface":
        return _timed(chunk, _loop_sample, kernel, S, q["R"][:n])
    if name == "closest_point":
        return _timed(chunk, _loop_closest, kernel, S, q["inner"][:n])
    if name == "ray_first_hit":
        return _timed(chunk, _loop_ray, kernel, S, q["surf"][:n], q["dir"][:n], q["face"][:n])
    if name == "contains":
        return _timed(chunk, _loop_contains, kernel, S, q["box"][:n])
    return _timed(chunk, _loop_adjacent, kernel, S, q["face"][:n], q["surf"][:n],
                  q["tangent"][:n])


def _timed(chunk: int, loop, kernel, S, *arrays) -> float:
    """Seconds per call: the median over chunks of distinct queries, each run once.

    Every query runs once (no re-run warming the caches); the median ignores the chunks
    that a busy machine preempted.
    """
    loop(kernel, S, *(a[:2] for a in arrays))  # compile outside the timing
    n = len(arrays[0])
    rates = []
    for s in range(0, n, chunk):
        part = tuple(a[s:s + chunk] for a in arrays)
        t0 = time.perf_counter()
        loop(kernel, S, *part)
        rates.append((time.perf_counter() - t0) / len(part[0]))
    return float(np.median(rates))


def _python_overhead_us(S, q: dict, calls: int = 2000) -> float:
    """Microseconds per call of fast.closest_point from Python (boxing + dispatch)."""
    from navigator.geometry import fast

    P = q["inner"]
    fast.closest_point(S, P[0])
    rates = []
    for s in range(0, calls, 100):
        t0 = time.perf_counter()
        for i in range(s, s + 100):
            fast.closest_point(S, P[i % len(P)])
        rates.append((time.perf_counter() - t0) / 100)
    return float(np.median(rates)) * 1e6


def bench_geometry(faces: list[int], queries: int = 20000, seed: int = 0) -> dict:
    """Latency table: per mesh size, per query, fast and reference microseconds per call."""
    from navigator.geometry import fast, reference
    from navigator.geometry.surface import build_surface

    out = {"queries": queries, "seed": seed, "meshes": []}
    for n_target in faces:
        anatomy, kind = bench_mesh(n_target)
        t0 = time.perf_counter()
        S = build_surface(anatomy)
        first_build_s = time.perf_counter() - t0  # includes loading the compiled builder
        fresh = type(anatomy)(vertices=anatomy.vertices, faces=anatomy.faces,
                              cap_faces=anatomy.cap_faces)  # no cached normals/adjacency
        t0 = time.perf_counter()
        S = build_surface(fresh)
        build_s = time.perf_counter() - t0
        n_faces = S.n_faces
        # the reference backend is O(F) per query: cap its work at ~4e8 face visits
        n_ref = int(max(20, min(queries, 4e8 // (n_faces * 8))))
        q = make_queries(S, max(queries, n_ref), seed)
        rows = []
        for name in QUERIES:
            t_fast = _run(name, getattr(fast, name), S, q, queries, 250) * 1e6
            t_ref = _run(name, getattr(reference, name), S, q, n_ref,
                         max(1, 50_000 // n_faces)) * 1e6
            rows.append({"query": name, "fast_us": t_fast, "reference_us": t_ref,
                         "ratio": t_ref / t_fast if t_fast > 0 else float("inf"),
                         "fast_meets_aim": t_fast < aim_us(n_faces),
                         "fast_queries": queries, "reference_queries": n_ref})
        out["meshes"].append({"mesh": kind, "faces_requested": n_target, "faces": n_faces,
                              "wall_faces": int(S.wall.sum()), "bvh_nodes": S.n_nodes,
                              "aim_us": aim_us(n_faces),
                              "build_s": build_s, "first_build_s": first_build_s,
                              "python_call_overhead_us": _python_overhead_us(S, q),
                              "rows": rows})
    return out
