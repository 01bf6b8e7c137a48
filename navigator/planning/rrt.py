"""Contact-aware RRT on the vessel surface (Algorithm 1), one compiled loop.

`grow` runs every iteration in numba (no Python per iteration). The geometry backend is a
flag: `use_reference=False` calls `navigator.geometry.fast` (spatial index) and finds
q_near in an incremental bucket k-d tree; `use_reference=True` calls
`navigator.geometry.reference` (linear scans) and finds q_near by a linear scan over the
tree, as the paper did. Both follow exactly the same algorithm and, for a seed, draw the
same random numbers, so they build the same tree.

Why a flag and not a function argument or a factory closure: numba 0.68 compiles either,
but neither is cached to disk (measured: a dispatcher passed as an argument and a closure
both recompile in every process), while a branch on a flag costs nothing and caches.

Per iteration (Algorithm 1 with the decisions of `primitives`):
  q_sample ~ area-uniform on the wall; q_near = nearest node (Euclidean, eq. 1);
  u_steer (eq. 2); bend check against the node's arrival direction (eq. 3);
  kappa with the face across the edge the tangent ray leaves q_near's face through (eq. 4);
  glide: closest wall point to q_near + delta u; else launch: q_tip = q_near + lam u
  (closed-form lam), if q_tip is in the lumen cast a ray q_tip -> q_sample; else (or no hit)
  rebound: ray from q_near along u. Rays leaving through a cap hit nothing. A new node in an
  avoid face is dropped; the first new node on a goal face ends the search.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from navigator.geometry import fast as _fast
from navigator.geometry import reference as _ref
from navigator.planning.primitives import (
    GLIDE, LAUNCH, REBOUND, START, bend_ok, concavity, dot3, glide_target, is_glide,
    launch_lambda, norm3, steer_vector, unit3,
)  # START, REBOUND, dot3 re-exported for callers

# indices of the int64 statistics vector returned by `grow`
ST_NODES, ST_GOAL, ST_ITER, ST_GLIDE, ST_REBOUND, ST_LAUNCH = 0, 1, 2, 3, 4, 5
ST_BEND_REJECT, ST_NO_HIT, ST_AVOID, ST_DEGENERATE = 6, 7, 8, 9
N_STATS = 10


# ----------------------------------------------------------------------------- backend
@njit(cache=True)
def _sample(S, r1, r2, r3, use_ref):
    if use_ref:
        return _ref.sample_surface(S, r1, r2, r3)
    return _fast.sample_surface(S, r1, r2, r3)


@njit(cache=True)
def _closest(S, p, use_ref):
    if use_ref:
        return _ref.closest_point(S, p)
    return _fast.closest_point(S, p)


@njit(cache=True)
def _ray(S, o, d, t_max, skip, use_ref):
    if use_ref:
        return _ref.ray_first_hit(S, o, d, t_max, skip)
    return _fast.ray_first_hit(S, o, d, t_max, skip)


@njit(cache=True)
def _contains(S, p, use_ref):
    if use_ref:
        return _ref.contains(S, p)
    return _fast.contains(S, p)


@njit(cache=True)
def _adjacent(S, face, p, u, use_ref):
    if use_ref:
        return _ref.adjacent_face_toward(S, face, p, u)
    return _fast.adjacent_face_toward(S, face, p, u)


# ------------------------------------------------------------------ nearest neighbour
@njit(cache=True)
def nearest_linear(pts, n, q):
    """Index of the nearest of pts[:n] to q (linear scan, the paper's method)."""
    best = -1
    bd2 = math.inf
    for i in range(n):
        dx = pts[i, 0] - q[0]
        dy = pts[i, 1] - q[1]
        dz = pts[i, 2] - q[2]
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < bd2:
            bd2 = d2
            best = i
    return best


# q_near index (fast path): a bucket k-d tree over the mesh box, grown one node at a time.
# A leaf holding more than KD_BUCKET nodes splits at the middle of its box's longest side
# (space split, not data split: no rebalancing, depth bounded by the box size). A query
# visits boxes nearest-first and prunes those farther than the best node found; far
# queries (samples in branches the tree has not reached) prune whole empty boxes, which a
# uniform grid cannot (measured 1.7 us vs 3.0 us per query at 18k nodes, classic phantom).
KD_BUCKET = 12


@njit(cache=True)
def kd_capacity(n_nodes):
    """Number of k-d cells to preallocate for a tree of up to n_nodes."""
    return 4 * n_nodes // KD_BUCKET + 64



@njit(cache=True)
def kd_init(lo, hi, K, N):
    """Arrays of an empty bucket k-d tree over the box [lo, hi] with room for K cells."""
    blo = np.zeros((K, 3))
    bhi = np.zeros((K, 3))
    blo[0] = lo
    bhi[0] = hi
    child = np.full(K, -1, np.int64)
    axis = np.zeros(K, np.int64)
    split = np.zeros(K)
    head = np.full(K, -1, np.int64)
    count = np.zeros(K, np.int64)
    nxt = np.full(N, -1, np.int64)
    meta = np.ones(1, np.int64)  # meta[0] = cells in use
    return blo, bhi, child, axis, split, head, count, nxt, meta

@njit(cache=True)
def kd_insert(blo, bhi, child, axis, split, head, count, nxt, meta, pts, i):
    c = 0
    while child[c] >= 0:
        c = child[c] + (1 if pts[i, axis[c]] >= split[c] else 0)
    nxt[i] = head[c]
    head[c] = i
    count[c] += 1
    if count[c] > KD_BUCKET and meta[0] + 2 <= child.shape[0]:
        ax = 0; ext = bhi[c, 0] - blo[c, 0]
        for a in range(1, 3):
            e = bhi[c, a] - blo[c, a]
            if e > ext:
                ext = e
                ax = a
        if ext < 1e-6:
            return
        s = 0.5 * (blo[c, ax] + bhi[c, ax])
        c0 = meta[0]
        meta[0] += 2
        for a in range(3):
            blo[c0, a] = blo[c, a]
            bhi[c0, a] = bhi[c, a]
            blo[c0 + 1, a] = blo[c, a]
            bhi[c0 + 1, a] = bhi[c, a]
        bhi[c0, ax] = s
        blo[c0 + 1, ax] = s
        j = head[c]
        while j >= 0:
            nj = nxt[j]
            d = c0 + (1 if pts[j, ax] >= s else 0)
            nxt[j] = head[d]
            head[d] = j
            count[d] += 1
            j = nj
        head[c] = -1
        count[c] = 0
        axis[c] = ax
        split[c] = s
        child[c] = c0

@njit(cache=True)
def _box_d2(blo, bhi, c, q):
    d2 = 0.0
    for a in range(3):
        if q[a] < blo[c, a]:
            t = blo[c, a] - q[a]
            d2 += t * t
        elif q[a] > bhi[c, a]:
            t = q[a] - bhi[c, a]
            d2 += t * t
    return d2

@njit(cache=True)
def kd_nearest(blo, bhi, child, axis, split, head, nxt, pts, q):
    """Exact nearest of the inserted points to q (ties: lowest index)."""
    stack = np.empty(128, np.int64)
    sd = np.empty(128)
    sp = 1
    stack[0] = 0
    sd[0] = 0.0
    best = -1
    bd2 = math.inf
    while sp > 0:
        sp -= 1
        c = stack[sp]
        if sd[sp] > bd2:
            continue
        if child[c] < 0:
            j = head[c]
            while j >= 0:
                dx = pts[j, 0] - q[0]
                dy = pts[j, 1] - q[1]
                dz = pts[j, 2] - q[2]
                d2 = dx * dx + dy * dy + dz * dz
                if d2 < bd2 or (d2 == bd2 and j < best):
                    bd2 = d2
                    best = j
                j = nxt[j]
            continue
        c0 = child[c]
        near = c0 + (1 if q[axis[c]] >= split[c] else 0)
        far = c0 + c0 + 1 - near
        df = _box_d2(blo, bhi, far, q)
        if df <= bd2 and sp < 127:
            stack[sp] = far; sd[sp] = df; sp += 1
        dn = _box_d2(blo, bhi, near, q)
        if dn <= bd2 and sp < 127:
            stack[sp] = near; sd[sp] = dn; sp += 1
    return best


# results of `extend` other than a primitive code
EXT_BEND, EXT_NO_HIT, EXT_DEGENERATE = -1, -2, -3


@njit(cache=True)
def extend(S, use_ref, q_near, n_near, f_near, v_prev, q_sample, delta, cos_tau, theta,
           kappa_mode, launch_mode, use_catheter):
    """One connection q_near -> q_new towards q_sample (Algorithm 1, lines 5-19).

    Returns (code, q_new (3,), f_new, q_tip (3,) NaN unless launch, arrival direction (3,),
    kappa): code GLIDE / REBOUND / LAUNCH, or EXT_BEND (bend check failed), EXT_NO_HIT (the
    ray left the anatomy), EXT_DEGENERATE (zero steer vector or zero step).
    """
    q_new = np.full(3, np.nan)
    q_tip = np.full(3, np.nan)
    u = steer_vector(q_near, n_near, q_sample)  # eq. 2
    if norm3(u) == 0.0:
        return EXT_DEGENERATE, q_new, -1, q_tip, u, 0.0
    if norm3(v_prev) > 0.0 and not bend_ok(u, v_prev, cos_tau):  # eq. 3 (zero: no constraint)
        return EXT_BEND, q_new, -1, q_tip, u, 0.0
    adj, _k = _adjacent(S, f_near, q_near, u, use_ref)
    if adj < 0:  # open edge: nothing to glide on
        kappa = -1.0
        glide = False
    else:
        kappa = concavity(u, n_near, S.normals[adj], kappa_mode)  # eq. 4
        glide = is_glide(kappa, kappa_mode)
    f_new = -1
    arrive = u
    code = GLIDE
    if glide:
        q_new, f_new, _d = _closest(S, glide_target(q_near, u, delta), use_ref)
        arrive = unit3(q_new - q_near)
    else:
        if use_catheter:
            lam = launch_lambda(q_near, u, q_sample, theta, launch_mode)  # eq. q_tip
            if not math.isnan(lam):
                qt = q_near + lam * u
                if _contains(S, qt, use_ref):
                    d = unit3(q_sample - qt)
                    t, f, q = _ray(S, qt, d, math.inf, -1, use_ref)
                    if f >= 0:
                        q_new = q
                        f_new = f
                        q_tip = qt
                        arrive = d
                        code = LAUNCH
        if f_new < 0:  # free-space rebound
            t, f, q = _ray(S, q_near, u, math.inf, f_near, use_ref)
            if f >= 0:
                q_new = q
                f_new = f
                arrive = u
                code = REBOUND
    if f_new < 0:
        return EXT_NO_HIT, q_new, -1, q_tip, arrive, kappa
    if norm3(q_new - q_near) < 1e-6 or norm3(arrive) == 0.0:
        return EXT_DEGENERATE, q_new, f_new, q_tip, arrive, kappa
    return code, q_new, f_new, q_tip, arrive, kappa


# ------------------------------------------------------------------------ the loop
@njit(cache=True)
def grow(S, use_ref, goal_mask, avoid_mask, delta, cos_tau, theta, kappa_mode, launch_mode,
         use_catheter, max_iter, seed, pts, nrm, face, parent, prim, vdir, tip, n_start,
         kd_lo, kd_hi):
    """Grow the tree in place from its first `n_start` nodes for up to `max_iter` iterations.

    pts/nrm/vdir/tip (N,3), face/parent (N,) int64, prim (N,) int8 are preallocated with
    N >= n_start + max_iter; vdir is each node's arrival direction (unit), tip the virtual
    catheter tip of launch nodes. kd_lo/kd_hi (3,): box of the q_near k-d tree (the mesh's).
    Returns an int64 statistics vector (ST_* indices).
    """
    blo, bhi, child, axis, split, head, count, nxt, meta = kd_init(
        kd_lo, kd_hi, kd_capacity(pts.shape[0]) if not use_ref else 1, pts.shape[0])
    st = np.zeros(N_STATS, dtype=np.int64)
    st[ST_GOAL] = -1
    np.random.seed(seed)
    n = n_start
    if not use_ref:
        for i in range(n):
            kd_insert(blo, bhi, child, axis, split, head, count, nxt, meta, pts, i)
    it = 0
    while it < max_iter:
        it += 1
        r1 = np.random.random()
        r2 = np.random.random()
        r3 = np.random.random()
        q_sample, f_sample = _sample(S, r1, r2, r3, use_ref)
        if use_ref:
            i_near = nearest_linear(pts, n, q_sample)
        else:
            i_near = kd_nearest(blo, bhi, child, axis, split, head, nxt, pts, q_sample)
        q_near = pts[i_near]
        n_near = nrm[i_near]
        f_near = face[i_near]
        code, q_new, f_new, q_tip, arrive, _kappa = extend(
            S, use_ref, q_near, n_near, f_near, vdir[i_near], q_sample, delta, cos_tau, theta,
            kappa_mode, launch_mode, use_catheter)
        if code < 0:
            if code == EXT_BEND:
                st[ST_BEND_REJECT] += 1
            elif code == EXT_NO_HIT:
                st[ST_NO_HIT] += 1
            else:
                st[ST_DEGENERATE] += 1
            continue
        p_code = code
        if avoid_mask[f_new]:
            st[ST_AVOID] += 1
            continue
        pts[n] = q_new
        nrm[n] = S.normals[f_new]
        face[n] = f_new
        parent[n] = i_near
        prim[n] = p_code
        vdir[n] = arrive
        tip[n] = q_tip
        if not use_ref:
            kd_insert(blo, bhi, child, axis, split, head, count, nxt, meta, pts, n)
        n += 1
        if p_code == GLIDE:
            st[ST_GLIDE] += 1
        elif p_code == LAUNCH:
            st[ST_LAUNCH] += 1
        else:
            st[ST_REBOUND] += 1
        if goal_mask[f_new]:
            st[ST_GOAL] = n - 1
            break
    st[ST_NODES] = n
    st[ST_ITER] = it
    return st


@njit(cache=True)
def extract_path(parent, goal):
    """Node indices from the root to `goal` (inclusive)."""
    k = 0
    i = goal
    while i >= 0:
        k += 1
        i = parent[i]
    out = np.empty(k, dtype=np.int64)
    i = goal
    for j in range(k - 1, -1, -1):
        out[j] = i
        i = parent[i]
    return out


def root_check(q0, n0, v0) -> None:
    """Validate root arrays (3,) before they reach compiled code."""
    for name, v in (("start point", q0), ("start normal", n0), ("start direction", v0)):
        a = np.asarray(v, dtype=np.float64)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")


# ------------------------------------------------------------ cache freshness
# numba's disk cache of a function is keyed on its own source file only, but the machine
# code of `grow` contains the geometry kernels it calls. When any source it depends on
# changes, flush this module's cached functions so they recompile against the new code.
_DEPS = ("navigator/geometry/fast.py", "navigator/geometry/reference.py",
         "navigator/geometry/_prims.py", "navigator/geometry/surface.py",
         "navigator/planning/primitives.py", "navigator/planning/rrt.py")


def _flush_stale_cache() -> None:
    import hashlib
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    for rel in _DEPS:
        f = root / rel
        h.update(f.read_bytes() if f.exists() else b"-")
    digest = h.hexdigest()
    try:
        stamp = Path(grow._cache.cache_path) / "rrt.deps.sha256"
        if stamp.exists() and stamp.read_text().strip() == digest:
            return
        for obj in list(globals().values()):
            cache = getattr(obj, "_cache", None)
            if cache is not None and hasattr(cache, "flush") and hasattr(obj, "py_func"):
                cache.flush()
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(digest + "\n")
    except OSError:
        pass  # read-only install: numba then recompiles in memory as needed


_flush_stale_cache()

__all__ = ["grow", "extend", "extract_path", "kd_init", "kd_insert", "kd_nearest",
           "nearest_linear",
           "START", "GLIDE", "REBOUND", "LAUNCH", "dot3"]
