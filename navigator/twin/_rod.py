"""Compiled quasi-static solver of one discrete elastic rod in frictional contact with a wall.

Nodes are indexed from the distal tip (node 0) towards the base; the last `N_FIX` nodes sit
on the entry line and are fixed (the clamp). Each solve minimises the incremental energy

    E = sum_i kb_i/2 |x_{i-1} - 2 x_i + x_{i+1} - c0_i(x)|^2     bending about the natural shape
      + sum_j ks_j/2 (|x_{j+1} - x_j| - h)^2                       stretching (plus projection)
      + sum_i,k phi(g_ik)                                          C2 wall penalty, g = sd + r
      + sum_i huber(|P_i (x_i - a_i)|; mu N_i)                     Coulomb friction potential
      - sum_i w_i . x_i                                            weight

(a discrete elastic rod, Bergou et al. 2008, with the second difference standing in for
the curvature binormal; twist is quasi-static, so the material frame is the parallel-
transport frame from the clamp rotated by the transmitted tip angle phi). The wall is the
closest face's plane plus its convex neighbours' (`navigator.geometry.fast.closest_point`).
Newton steps on a banded Hessian (banded Cholesky), a trust region and a backtracking line
search, an inextensibility projection, and a return mapping of the friction anchors at
equilibrium, which makes the result depend on the history. Units: mm, N, radians.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from navigator.geometry.fast import closest_point

N_FIX = 2  # clamp nodes on the entry line
KP = 4  # contact planes per node
ACCEL = 4.0  # extrapolation factor along the previous move (tried once per iteration)
BW = 8  # half bandwidth in scalar dofs: bending couples nodes i-2..i+2


@njit(cache=True)
def _add_block(H, a, b, M):
    """H (lower band) += M at node block (a, b) and its transpose; a != b or symmetric M."""
    if a < b:
        a, b = b, a
        for r in range(3):
            for c in range(3):
                row, col = 3 * a + r, 3 * b + c
                H[row, row - col] += M[c, r]
        return
    for r in range(3):
        for c in range(3):
            row, col = 3 * a + r, 3 * b + c
            if row >= col:
                H[row, row - col] += M[r, c]


@njit(cache=True)
def _band_solve(H, rhs):
    """Solve H x = rhs, H SPD in lower band storage H[i, k] = H_full[i, i - k]."""
    n = H.shape[0]
    bw = H.shape[1] - 1
    L = np.zeros_like(H)
    for i in range(n):
        for k in range(min(bw, i), -1, -1):
            j = i - k
            s = H[i, k]
            for m in range(max(i - bw, 0), j):
                s -= L[i, i - m] * L[j, j - m]
            if k == 0:
                L[i, 0] = math.sqrt(s) if s > 1e-300 else 1e-150
            else:
                L[i, k] = s / L[j, 0]
    y = rhs.copy()
    for i in range(n):
        s = y[i]
        for m in range(max(0, i - bw), i):
            s -= L[i, i - m] * y[m]
        y[i] = s / L[i, 0]
    for i in range(n - 1, -1, -1):
        s = y[i]
        for m in range(i + 1, min(n, i + bw + 1)):
            s -= L[m, m - i] * y[m]
        y[i] = s / L[i, 0]
    return y


@njit(cache=True)
def _penalty(g, kc, delta):
    """(force N, stiffness N/mm) of the C2 wall penalty at gap g (mm, > 0 penetrating).

    Cubic for -delta < g < 0, quadratic beyond: the force starts smoothly `delta` before
    the wall, so the contact set changes without chattering between Newton steps.
    """
    z = g + delta
    if z <= 0.0:
        return 0.0, 0.0
    if z <= delta:
        return kc * z * z / (2.0 * delta), kc * z / delta
    return kc * (z - 0.5 * delta), kc


@njit(cache=True)
def _unit(v):
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    return v / n if n > 1e-300 else v


@njit(cache=True)
def natural_shape(X, u0, h, wg, kap_g, phi_g, wc, kap_c, phi_c):
    """(c0 (n,3) mm natural second differences, U (n,3) frame normal) from positions X.

    The frame normal is parallel-transported from the clamp (u0) to every node; tool t's
    tip bends toward cos(phi_t) U + sin(phi_t) (T x U), weighted by its stiffness w_t.
    """
    n = X.shape[0]
    T = np.empty((n, 3))  # T[j]: unit tangent of segment j (node j+1 -> node j, distal)
    for j in range(n - 1):
        a0, a1, a2 = X[j, 0] - X[j + 1, 0], X[j, 1] - X[j + 1, 1], X[j, 2] - X[j + 1, 2]
        ln = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        ln = ln if ln > 1e-300 else 1.0
        T[j, 0], T[j, 1], T[j, 2] = a0 / ln, a1 / ln, a2 / ln
    T[n - 1] = T[n - 2]
    U = np.empty((n, 3))
    b0, b1, b2 = T[n - 2, 0], T[n - 2, 1], T[n - 2, 2]
    d = u0[0] * b0 + u0[1] * b1 + u0[2] * b2
    u_0, u_1, u_2 = u0[0] - d * b0, u0[1] - d * b1, u0[2] - d * b2
    ln = math.sqrt(u_0 * u_0 + u_1 * u_1 + u_2 * u_2)
    U[n - 2, 0], U[n - 2, 1], U[n - 2, 2] = u_0 / ln, u_1 / ln, u_2 / ln
    for j in range(n - 3, -1, -1):  # parallel transport a -> b: u - (b.u)/(1 + a.b) (a + b)
        a0, a1, a2 = T[j + 1, 0], T[j + 1, 1], T[j + 1, 2]
        b0, b1, b2 = T[j, 0], T[j, 1], T[j, 2]
        u_0, u_1, u_2 = U[j + 1, 0], U[j + 1, 1], U[j + 1, 2]
        den = 1.0 + a0 * b0 + a1 * b1 + a2 * b2
        if den > 1e-9:
            c = (b0 * u_0 + b1 * u_1 + b2 * u_2) / den
            u_0, u_1, u_2 = u_0 - c * (a0 + b0), u_1 - c * (a1 + b1), u_2 - c * (a2 + b2)
        c = u_0 * b0 + u_1 * b1 + u_2 * b2
        u_0, u_1, u_2 = u_0 - c * b0, u_1 - c * b1, u_2 - c * b2
        ln = math.sqrt(u_0 * u_0 + u_1 * u_1 + u_2 * u_2)
        ln = ln if ln > 1e-300 else 1.0
        U[j, 0], U[j, 1], U[j, 2] = u_0 / ln, u_1 / ln, u_2 / ln
    U[n - 1] = U[n - 2]
    c0 = np.zeros((n, 3))
    cg, sg, cc, sc = math.cos(phi_g), math.sin(phi_g), math.cos(phi_c), math.sin(phi_c)
    for i in range(1, n - 1):
        w = wg[i] + wc[i]
        mg = 2.0 * (1.0 - math.cos(h * kap_g[i])) / kap_g[i] * wg[i] / w if kap_g[i] > 0 and wg[i] > 0 else 0.0
        mc = 2.0 * (1.0 - math.cos(h * kap_c[i])) / kap_c[i] * wc[i] / w if kap_c[i] > 0 and wc[i] > 0 else 0.0
        if mg == 0.0 and mc == 0.0:
            continue
        t0, t1, t2 = T[i - 1, 0] + T[i, 0], T[i - 1, 1] + T[i, 1], T[i - 1, 2] + T[i, 2]
        ln = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        t0, t1, t2 = t0 / ln, t1 / ln, t2 / ln
        u_0, u_1, u_2 = U[i, 0], U[i, 1], U[i, 2]
        c = u_0 * t0 + u_1 * t1 + u_2 * t2
        u_0, u_1, u_2 = u_0 - c * t0, u_1 - c * t1, u_2 - c * t2
        ln = math.sqrt(u_0 * u_0 + u_1 * u_1 + u_2 * u_2)
        u_0, u_1, u_2 = u_0 / ln, u_1 / ln, u_2 / ln
        v0, v1, v2 = t1 * u_2 - t2 * u_1, t2 * u_0 - t0 * u_2, t0 * u_1 - t1 * u_0  # t x u
        fu, fv = mg * cg + mc * cc, mg * sg + mc * sc
        c0[i, 0], c0[i, 1], c0[i, 2] = fu * u_0 + fv * v0, fu * u_1 + fv * v1, fu * u_2 + fv * v2
    return c0, U


@njit(cache=True)
def _inextensible(X, nf, h):
    """Restore every free segment to length h, sweeping from the clamp to the tip."""
    for j in range(nf - 1, -1, -1):
        e = X[j] - X[j + 1]
        l = math.sqrt(np.dot(e, e))
        if l > 1e-12:
            X[j] = X[j + 1] + e * (h / l)


@njit(cache=True)
def _planes(S, x, f0, r, reach, pg, pn):
    """Wall planes near node x (mm): the closest face f0 and its neighbours across edges
    where the lumen is convex (there the lumen is the intersection of their half-spaces,
    so a node in a corner is held by both). Fills gaps pg (sd + r, > 0 penetrating) and
    outward normals pn; returns (largest gap, count)."""
    tri, nrm = S.tri, S.normals
    pn[0] = nrm[f0]
    pg[0] = np.dot(x - tri[f0, 0], nrm[f0]) + r
    best = pg[0]
    m = 1
    for k in range(3):
        f1 = S.adjacency[f0, k]
        if f1 < 0 or not S.wall[f1] or m >= KP:
            continue
        far = tri[f1, 0] + tri[f1, 1] + tri[f1, 2] - tri[f0, k] - tri[f0, (k + 1) % 3]
        if np.dot(far - tri[f0, 0], nrm[f0]) >= -1e-9:  # concave (or flat) edge: skip
            continue
        g = np.dot(x - tri[f1, 0], nrm[f1]) + r
        if g > -reach:
            pn[m] = nrm[f1]
            pg[m] = g
            best = max(best, g)
            m += 1
    return best, m


@njit(cache=True)
def _energy(X, nf, kb, ks, h, wgt, u0, wg, kap_g, phi_g, wc, kap_c, phi_c,
            active, npl, pg, pn, x0, A, anchored, lim, mu, kc, delta):
    """E (N*mm) of the module docstring, contacts on the given linearised planes."""
    n = X.shape[0]
    c0, _ = natural_shape(X, u0, h, wg, kap_g, phi_g, wc, kap_c, phi_c)
    e = 0.0
    for i in range(1, n - 1):
        r2 = 0.0
        for a in range(3):
            r = X[i - 1, a] - 2.0 * X[i, a] + X[i + 1, a] - c0[i, a]
            r2 += r * r
        e += 0.5 * kb[i] * r2
    for j in range(min(nf, n - 1)):
        l2 = 0.0
        for a in range(3):
            l2 += (X[j, a] - X[j + 1, a]) ** 2
        e += 0.5 * ks[j] * (math.sqrt(l2) - h) ** 2
    for i in range(nf):
        for a in range(3):
            e -= wgt[i, a] * X[i, a]
        if not active[i]:
            continue
        for k in range(npl[i]):
            z = pg[i, k] + delta
            for a in range(3):
                z += pn[i, k, a] * (X[i, a] - x0[i, a])
            if z > delta:
                e += kc * (0.5 * z * z - 0.5 * delta * z + delta * delta / 6.0)
            elif z > 0.0:
                e += kc * z * z * z / (6.0 * delta)
        if mu > 0.0 and anchored[i]:
            dn = 0.0
            for a in range(3):
                dn += (X[i, a] - A[i, a]) * pn[i, 0, a]
            t2 = 0.0
            for a in range(3):
                t2 += (X[i, a] - A[i, a] - dn * pn[i, 0, a]) ** 2
            lt = math.sqrt(t2)
            e += 0.5 * kc * t2 if lt <= lim[i] else kc * lim[i] * (lt - 0.5 * lim[i])
    return e


@njit(cache=True)
def _normal_force(X, i, npl, pg, pn, x0, kc, delta):
    """N of the wall penalty on node i at X (its planes linearised at x0)."""
    fn = 0.0
    for k in range(npl[i]):
        gk = pg[i, k]
        for a in range(3):
            gk += pn[i, k, a] * (X[i, a] - x0[i, a])
        fn += _penalty(gk, kc, delta)[0]
    return fn


@njit(cache=True)
def _friction_limits(X, A, anchored, active, nf, mu, kc, fnode, lim):
    """Per node: the slip distance lim = mu N / kc of the friction potential (mm).

    Friction is the incremental potential of Coulomb's law, a Huber function of the
    tangential move from the anchor a: kc/2 |P(x - a)|^2 while sticking (|.| <= lim), and
    mu N (|P(x - a)| - lim/2) while sliding, so a sliding node feels a constant force
    mu N against its motion and no stiffness along it. N is the last equilibrium's normal
    force (fnode, lagged by one sub-step), which keeps the potential fixed during a solve
    and keeps a start guess pushed into the wall from inflating friction. A node coming
    into contact is anchored where it is."""
    for i in range(nf):
        if not active[i]:
            anchored[i] = False
            lim[i] = 0.0
            continue
        lim[i] = mu * fnode[i] / kc
        if not anchored[i]:
            A[i] = X[i]
            anchored[i] = True


@njit(cache=True)
def _return_map(X, A, anchored, active, npl, pg, pn, x0, nf, kc, delta, fnode, lim):
    """After equilibrium: pull each anchor to within the slip distance of its node, so the
    next solve starts with the elastic stick offset only; store the normal forces."""
    for i in range(nf):
        if not (active[i] and anchored[i]):
            anchored[i] = False
            fnode[i] = 0.0
            continue
        fnode[i] = _normal_force(X, i, npl, pg, pn, x0, kc, delta)
        dn = 0.0
        for a in range(3):
            dn += (X[i, a] - A[i, a]) * pn[i, 0, a]
        lt2 = 0.0
        for a in range(3):
            lt2 += (X[i, a] - A[i, a] - dn * pn[i, 0, a]) ** 2
        lt = math.sqrt(lt2)
        if lt > lim[i]:
            for a in range(3):
                A[i, a] = X[i, a] - (X[i, a] - A[i, a] - dn * pn[i, 0, a]) * (lim[i] / lt)


@njit(cache=True)
def solve_rod(S, X, kb, ks, h, rad, wgt, u0, wg, kap_g, phi_g, wc, kap_c, phi_c,
              A, anchored, fnode, mu, kc, delta, max_iter, tol, max_step):
    """Relax X (n,3) in place to equilibrium; returns (iterations, last max move mm, contacts).

    kb (n,) N/mm bending coefficient of the term centred at node i, ks (n,) N/mm axial
    coefficient of segment i (node i+1 -> i), rad (n,) mm contact radius, wgt (n,3) N
    weight, A (n,3) friction anchors, anchored (n,) bool and fnode (n,) N normal forces
    (all three carried from one solve to the next, updated in place).
    """
    n = X.shape[0]
    nf = n - N_FIX
    nd = 3 * nf
    npl = np.zeros(n, dtype=np.int64)  # contact planes per node (closest face + convex neighbours)
    pg = np.zeros((n, KP))  # their gaps at x0 (mm, > 0 penetrating)
    pn = np.zeros((n, KP, 3))  # their outward normals
    x0 = np.zeros((n, 3))
    active = np.zeros(n, dtype=np.bool_)
    clear = np.full(n, -1.0)  # clearance bound from the last query (mm), < 0: query now
    moved = np.zeros(n)
    M = np.zeros((3, 3))
    J = np.zeros((3, 3, 3))
    r = np.zeros(3)
    t = np.zeros(3)
    prev = np.zeros((n, 3))
    lim = np.zeros(n)
    it = 0
    last = 0.0
    for it in range(1, max_iter + 1):
        c0, _ = natural_shape(X, u0, h, wg, kap_g, phi_g, wc, kap_c, phi_c)
        # contacts: query only nodes whose clearance bound may have been used up
        for i in range(nf):
            if clear[i] >= 0.0 and moved[i] < clear[i]:
                active[i] = False
                continue
            _, f, _ = closest_point(S, X[i])
            if f < 0:
                active[i] = False
                clear[i] = 1e9
                moved[i] = 0.0
                continue
            g = _planes(S, X[i], f, rad[i], delta + max_step, pg[i], pn[i])
            npl[i] = g[1]
            x0[i] = X[i]
            active[i] = g[1] > 0 and g[0] > -delta - max_step
            clear[i] = -g[0] - delta - 0.05 * rad[i] if not active[i] else -1.0
            moved[i] = 0.0
        _friction_limits(X, A, anchored, active, nf, mu, kc, fnode, lim)
        H = np.zeros((nd, BW + 1))
        grad = np.zeros(nd)
        # bending: r = x_{i-1} - 2 x_i + x_{i+1} - c0_i(x); c0 stays normal to the local
        # tangent t ~ (x_{i-1} - x_{i+1}) / 2h, so dc0 = -t c0^T (dx_{i-1} - dx_{i+1}) / 2h
        for i in range(1, n - 1):
            k = kb[i]
            if k <= 0.0:
                continue
            for a in range(3):
                r[a] = X[i - 1, a] - 2.0 * X[i, a] + X[i + 1, a] - c0[i, a]
                t[a] = X[i - 1, a] - X[i + 1, a]
            ln = math.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
            for a in range(3):
                t[a] /= ln
            for a in range(3):
                for b in range(3):
                    tc = t[a] * c0[i, b] / (2.0 * h)
                    J[0, a, b] = (1.0 if a == b else 0.0) + tc
                    J[1, a, b] = -2.0 if a == b else 0.0
                    J[2, a, b] = (1.0 if a == b else 0.0) - tc
            for pp in range(3):
                p = i - 1 + pp
                if p >= nf:
                    continue
                for a in range(3):
                    acc = 0.0
                    for b in range(3):
                        acc += J[pp, b, a] * r[b]
                    grad[3 * p + a] += k * acc
                for qq in range(pp + 1):
                    q_ = i - 1 + qq
                    if q_ >= nf:
                        continue
                    for a in range(3):
                        for b in range(3):
                            acc = 0.0
                            for c in range(3):
                                acc += J[pp, c, a] * J[qq, c, b]
                            M[a, b] = k * acc
                    _add_block(H, p, q_, M)  # block (p, q_), q_ <= p
        # stretching of segment j (node j+1 -> node j)
        for j in range(min(nf, n - 1)):
            for a in range(3):
                t[a] = X[j, a] - X[j + 1, a]
            l = math.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
            for a in range(3):
                t[a] /= l
            k = ks[j]
            fl = k * (l - h)
            for a in range(3):
                grad[3 * j + a] += fl * t[a]
                if j + 1 < nf:
                    grad[3 * (j + 1) + a] -= fl * t[a]
            geo = fl / l if l > h else 0.0  # keep the Hessian positive: drop the compressive part
            for a in range(3):
                for b in range(3):
                    M[a, b] = (k - geo) * t[a] * t[b] + (geo if a == b else 0.0)
            _add_block(H, j, j, M)
            if j + 1 < nf:
                _add_block(H, j + 1, j + 1, M)
                for a in range(3):
                    for b in range(3):
                        M[a, b] = -M[a, b]
                _add_block(H, j + 1, j, M)
        # wall contact and friction
        for i in range(nf):
            for a in range(3):
                grad[3 * i + a] -= wgt[i, a]
            if not active[i]:
                continue
            for k in range(npl[i]):
                gk = pg[i, k]
                for a in range(3):
                    gk += pn[i, k, a] * (X[i, a] - x0[i, a])
                f1, f2 = _penalty(gk, kc, delta)
                if f2 <= 0.0:
                    continue
                for a in range(3):
                    grad[3 * i + a] += f1 * pn[i, k, a]
                for a in range(3):
                    for b in range(3):
                        M[a, b] = f2 * pn[i, k, a] * pn[i, k, b]
                _add_block(H, i, i, M)
            if mu > 0.0 and anchored[i]:
                dn = 0.0
                for a in range(3):
                    dn += (X[i, a] - A[i, a]) * pn[i, 0, a]
                for a in range(3):
                    t[a] = X[i, a] - A[i, a] - dn * pn[i, 0, a]
                lt = math.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
                slide = lt > lim[i]
                f = lim[i] / lt if slide else 1.0  # sliding: constant force mu N along t
                for a in range(3):
                    grad[3 * i + a] += kc * f * t[a]
                for a in range(3):
                    for b in range(3):
                        M[a, b] = kc * f * ((1.0 if a == b else 0.0) - pn[i, 0, a] * pn[i, 0, b])
                        if slide:
                            M[a, b] -= kc * f * t[a] * t[b] / (lt * lt)
                _add_block(H, i, i, M)
        for d in range(nd):  # Levenberg damping
            H[d, 0] += 1e-6 * H[d, 0] + 1e-9
        dx = _band_solve(H, -grad)
        big = 0.0
        for i in range(nf):
            m = math.sqrt(dx[3 * i] ** 2 + dx[3 * i + 1] ** 2 + dx[3 * i + 2] ** 2)
            big = max(big, m)
        scale = max_step / big if big > max_step else 1.0
        # backtracking on the energy with the contact planes of this iteration
        e0 = _energy(X, nf, kb, ks, h, wgt, u0, wg, kap_g, phi_g, wc, kap_c, phi_c,
                     active, npl, pg, pn, x0, A, anchored, lim, mu, kc, delta)
        slope = 0.0
        for d in range(nd):
            slope += grad[d] * dx[d]
        Xt = X.copy()
        for _ in range(8):
            for i in range(nf):
                for a in range(3):
                    Xt[i, a] = X[i, a] + scale * dx[3 * i + a]
            _inextensible(Xt, nf, h)
            et = _energy(Xt, nf, kb, ks, h, wgt, u0, wg, kap_g, phi_g, wc, kap_c, phi_c,
                         active, npl, pg, pn, x0, A, anchored, lim, mu, kc, delta)
            if et <= e0 + 1e-4 * scale * slope or slope >= 0.0:
                break
            scale *= 0.5
        # acceleration along the previous move: slow sliding modes of the rod along the
        # wall creep by similar steps; try jumping several of them at once
        pmax = 0.0
        for i in range(nf):
            pmax = max(pmax, math.sqrt(np.dot(prev[i], prev[i])))
        if it > 1 and scale == 1.0 and ACCEL * pmax <= max_step:
            Xm = Xt.copy()
            for i in range(nf):
                for a in range(3):
                    Xm[i, a] = Xt[i, a] + ACCEL * prev[i, a]
            _inextensible(Xm, nf, h)
            em = _energy(Xm, nf, kb, ks, h, wgt, u0, wg, kap_g, phi_g, wc, kap_c, phi_c,
                         active, npl, pg, pn, x0, A, anchored, lim, mu, kc, delta)
            if em < et:
                Xt[:, :] = Xm
                et = em
        for i in range(nf):
            for a in range(3):
                prev[i, a] = Xt[i, a] - X[i, a]
        for i in range(nf):
            d2 = 0.0
            for a in range(3):
                d2 += (Xt[i, a] - X[i, a]) ** 2
                X[i, a] = Xt[i, a]
            moved[i] += math.sqrt(d2)
        last = 0.0
        for i in range(nf):
            last = max(last, math.sqrt(np.dot(prev[i], prev[i])))
        if last < tol:
            break
    _return_map(X, A, anchored, active, npl, pg, pn, x0, nf, kc, delta, fnode, lim)
    nc = 0
    for i in range(nf):
        if active[i]:
            nc += 1
    return it, last, nc
