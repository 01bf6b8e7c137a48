"""Motion primitives, kappa, closed-form lambda and the bend check on hand-made geometry."""

import math

import numpy as np
import pytest

from navigator.anatomy import shapes
from navigator.geometry import build_surface, fast
from navigator.planning import primitives as P
from navigator.planning import rrt

COS_ANY = math.cos(math.radians(180.0))  # bend check off


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


@pytest.fixture(scope="module")
def tube():
    an = shapes.straight_tube(length_mm=80, radius_mm=5, faces=2000)
    return an, build_surface(an)


@pytest.fixture(scope="module")
def bend():
    an = shapes.bend(bend_radius_mm=30, tube_radius_mm=5, angle_deg=90, straight_mm=20, faces=3000)
    return an, build_surface(an)


@pytest.fixture(scope="module")
def tjunction():
    an = shapes.t_junction(main_radius_mm=5, branch_radius_mm=3, angle_deg=90, faces=4000)
    return an, build_surface(an)


def _on_wall(S, p):
    q, f, _d = fast.closest_point(S, np.asarray(p, dtype=float))
    return q, f, S.normals[f].copy()


def _extend(S, q, f, n, q_sample, theta_deg=30.0, catheter=True, kappa=P.KAPPA_FOLD,
            delta=3.0, v_prev=None, cos_tau=COS_ANY):
    v_prev = P.steer_vector(q, n, np.asarray(q_sample, float)) if v_prev is None else v_prev
    return rrt.extend(S, False, q, n, f, np.asarray(v_prev, float), np.asarray(q_sample, float),
                      delta, cos_tau, math.radians(theta_deg), kappa, P.LAUNCH_DEVIATION, catheter)


# ---------------------------------------------------------------- steer and bend check
def test_steer_vector_lies_in_the_tangent_plane_and_points_to_the_sample():
    rng = np.random.default_rng(3)
    for _ in range(50):
        n = _unit(rng.normal(size=3))
        q, s = rng.normal(size=3), rng.normal(size=3) * 10
        u = P.steer_vector(q, n, s)
        assert abs(np.dot(u, n)) < 1e-12                                  # eq. 2
        assert abs(np.linalg.norm(u) - 1) < 1e-12
        w = (s - q) - np.dot(s - q, n) * n
        assert np.allclose(u, w / np.linalg.norm(w))


def test_bend_check_accepts_turns_up_to_tau_and_rejects_larger_ones():
    v_prev = np.array([1.0, 0, 0])
    cos_tau = math.cos(math.radians(60))
    for ang, ok in ((0, True), (30, True), (59.9, True), (60.1, False), (90, False), (180, False)):
        a = math.radians(ang)
        u = np.array([math.cos(a), math.sin(a), 0.0])
        assert P.bend_ok(u, v_prev, cos_tau) == ok, ang


def test_bend_check_in_extend_rejects_a_sample_behind_the_wire(tube):
    _an, S = tube
    q, f, n = _on_wall(S, [-5, 0, 30])
    code, *_ = _extend(S, q, f, n, [-5, 0, 10], v_prev=np.array([0, 0, 1.0]),
                       cos_tau=math.cos(math.radians(60)))
    assert code == rrt.EXT_BEND


# ------------------------------------------------------------------ closed-form lambda
def test_closed_form_lambda_puts_theta_between_the_wire_and_the_catheter_axis():
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(300):
        q_near = rng.normal(size=3) * 5
        u = _unit(rng.normal(size=3))
        q_sample = q_near + rng.normal(size=3) * 20
        for theta_deg in (15, 30, 45, 60, 90, 120):
            th = math.radians(theta_deg)
            lam = P.launch_lambda(q_near, u, q_sample, th, P.LAUNCH_DEVIATION)
            if math.isnan(lam):
                # no lam > 0: the sample is already deviated more than theta from u at q_near
                dev0 = math.acos(np.clip(np.dot(_unit(q_sample - q_near), u), -1, 1))
                assert dev0 >= th - 1e-9
                continue
            assert lam > 0
            q_tip = q_near + lam * u
            dev, interior = P.launch_angle(q_near, u, q_tip, q_sample)
            assert dev == pytest.approx(th, abs=1e-7)
            assert interior == pytest.approx(math.pi - th, abs=1e-7)
            checked += 1
    assert checked > 300


def test_printed_launch_constraint_is_the_interior_angle_and_agrees_only_at_90_degrees():
    q_near = np.zeros(3)
    u = np.array([1.0, 0, 0])
    q_sample = np.array([30.0, 10.0, 0])
    for theta_deg in (30, 60, 90, 120):
        th = math.radians(theta_deg)
        lam_i = P.launch_lambda(q_near, u, q_sample, th, P.LAUNCH_INTERIOR)
        lam_d = P.launch_lambda(q_near, u, q_sample, th, P.LAUNCH_DEVIATION)
        _dev, interior = P.launch_angle(q_near, u, q_near + lam_i * u, q_sample)
        assert interior == pytest.approx(th, abs=1e-9)  # the printed constraint holds
        # a = 30, b = 10: deviation lam = a - b cot(theta), interior lam = a + b cot(theta)
        assert lam_d == pytest.approx(30 - 10 / math.tan(th), abs=1e-9)
        assert lam_i == pytest.approx(30 + 10 / math.tan(th), abs=1e-9)
        assert (abs(lam_i - lam_d) < 1e-9) == (theta_deg == 90)


def test_lambda_is_nan_when_the_sample_lies_on_the_catheter_axis():
    q = np.zeros(3)
    u = np.array([0, 0, 1.0])
    assert math.isnan(P.launch_lambda(q, u, np.array([0, 0, 10.0]), math.radians(30),
                                      P.LAUNCH_DEVIATION))


# ----------------------------------------------------------------------------- kappa
def test_printed_kappa_vanishes_when_u_crosses_the_fold_at_a_right_angle():
    # two faces folded about the y axis by 20 degrees; u crosses the edge along +x
    a = math.radians(20)
    n_near = np.array([0.0, 0, 1])
    n_adj = np.array([math.sin(a), 0, math.cos(a)])
    u = np.array([1.0, 0, 0])
    assert P.kappa_printed(u, n_near, n_adj) == pytest.approx(0.0, abs=1e-15)
    assert P.kappa_fold(u, n_near, n_adj) == pytest.approx(math.sin(a), abs=1e-12)
    # reversing the fold flips the fold test but the printed one stays 0
    assert P.kappa_fold(u, n_near, n_adj * [-1, 1, 1]) < 0


def _follow_wall(S, p0, u, mode, steps=100, delta=1.0):
    """Push a wire along the wall with the glide test only; (glide steps, points)."""
    q, f, _ = fast.closest_point(S, np.asarray(p0, float))
    pts = [q]
    for i in range(steps):
        n = S.normals[f]
        u = _unit(u - np.dot(u, n) * n)
        adj, _k = fast.adjacent_face_toward(S, f, q, u)
        if adj < 0 or not P.is_glide(P.concavity(u, n, S.normals[adj], mode), mode):
            return i, np.array(pts)
        q2, f, _ = fast.closest_point(S, q + delta * u)
        u = _unit(q2 - q)
        q = q2
        pts.append(q)
    return steps, np.array(pts)


def _arc_angle_deg(p):
    """Angle along the 90-degree arc of the bend (centre (30, 0, 20)); < 0 before it."""
    if p[2] <= 20:
        return (p[2] - 20) / 30 * 180 / math.pi
    return math.degrees(math.atan2(p[2] - 20, 30 - p[0]))


def test_fold_kappa_makes_a_wire_follow_the_outer_wall_of_a_bend_and_printed_does_not(bend):
    _an, S = bend
    start = [-5.0, 0, 10]  # outer wall, 10 mm before the arc, pushed up +z
    n_fold, pts = _follow_wall(S, start, np.array([0, 0, 1.0]), P.KAPPA_FOLD)
    angles = [_arc_angle_deg(p) for p in pts]
    assert max(angles) > 90                    # through the whole arc
    c = np.array([30.0, 0, 20])
    on_arc = [p for p, a in zip(pts, angles) if 5 < a < 85]
    assert len(on_arc) > 20
    radial = [np.linalg.norm((p - c)[[0, 2]]) for p in on_arc]
    assert min(radial) > 33.5                  # stays on the outer wall (R + r = 35)
    n_printed, pts_p = _follow_wall(S, start, np.array([0, 0, 1.0]), P.KAPPA_PRINTED)
    assert n_printed < 10 and max(_arc_angle_deg(p) for p in pts_p) < 5


def test_fold_kappa_lets_the_wire_leave_the_inner_wall_of_a_bend(bend):
    _an, S = bend
    n_fold, pts = _follow_wall(S, [5.0, 0, 21], np.array([0, 0, 1.0]), P.KAPPA_FOLD)
    assert max(_arc_angle_deg(p) for p in pts) < 45   # leaves well before the arc's end


def test_fold_kappa_signs_on_outer_and_inner_wall_of_a_bend_along_the_bend(bend):
    _an, S = bend
    outer, inner = [], []
    for phi in np.radians(np.arange(20, 71, 5)):
        cl = np.array([30 - 30 * math.cos(phi), 0, 20 + 30 * math.sin(phi)])
        t = np.array([math.sin(phi), 0, math.cos(phi)])
        out = np.array([-math.cos(phi), 0, math.sin(phi)])
        for side, sign in ((outer, 1), (inner, -1)):
            q, f, n = _on_wall(S, cl + sign * 5 * out)
            u = _unit(t - np.dot(t, n) * n)
            adj, _ = fast.adjacent_face_toward(S, f, q, u)
            side.append((P.kappa_fold(u, n, S.normals[adj]), P.kappa_printed(u, n, S.normals[adj])))
    outer, inner = np.array(outer), np.array(inner)
    assert np.median(outer[:, 0]) > 0 > np.median(inner[:, 0])
    # the printed formula does not separate the two walls the same way
    assert not (np.median(outer[:, 1]) > 0 > np.median(inner[:, 1]))


# ---------------------------------------------------------------------- primitives
def test_glide_on_a_straight_tube_steps_delta_along_the_wall(tube):
    _an, S = tube
    q, f, n = _on_wall(S, [-5, 0, 30])
    code, q_new, f_new, q_tip, arrive, kappa = _extend(S, q, f, n, [-5, 0, 60], delta=3.0)
    assert code == P.GLIDE and kappa > -1e-9
    assert np.linalg.norm(q_new - q) == pytest.approx(3.0, abs=0.2)
    assert q_new[2] - q[2] == pytest.approx(3.0, abs=0.2)
    assert np.hypot(q_new[0], q_new[1]) == pytest.approx(5.0, abs=0.2)  # on the wall
    assert S.wall[f_new] and np.all(np.isnan(q_tip))


def test_rebound_from_the_inner_wall_of_a_bend_lands_on_the_outer_wall(bend):
    _an, S = bend
    q, f, n = _on_wall(S, [5.0, 0, 21.0])
    code, q_new, f_new, _tip, arrive, kappa = _extend(S, q, f, n, [5.0, 0, 60.0], catheter=False)
    assert kappa < 0 and code == P.REBOUND
    # a straight line up from the inner wall (25 mm from the arc centre) meets the outer
    # wall (35 mm) at z = 20 + sqrt(35^2 - 25^2) = 44.5
    assert np.linalg.norm((q_new - [30, 0, 20])[[0, 2]]) == pytest.approx(35.0, abs=0.6)
    assert q_new[2] == pytest.approx(20 + math.sqrt(35 ** 2 - 25 ** 2), abs=1.0)
    assert np.allclose(arrive, _unit(q_new - q), atol=1e-9)


def _convex_lip(S, q_sample):
    """A wall point below the branch ostium where the wall turns away towards q_sample."""
    for z in np.arange(20.0, 27.0, 0.25):
        q, f, n = _on_wall(S, [5.0, 0, z])
        u = P.steer_vector(q, n, q_sample)
        adj, _ = fast.adjacent_face_toward(S, f, q, u)
        if P.kappa_fold(u, n, S.normals[adj]) < 0:
            return q, f, n
    raise AssertionError("no convex lip found below the ostium")


def test_launch_on_a_t_junction_enters_the_branch_where_a_rebound_cannot(tjunction):
    _an, S = tjunction
    q_sample, f_sample, _ = _on_wall(S, [20.0, 0, 32.9])   # upper wall, inside the branch
    q, f, n = _convex_lip(S, q_sample)
    code, q_new, f_new, q_tip, arrive, _k = _extend(S, q, f, n, q_sample, theta_deg=75)
    assert code == P.LAUNCH
    assert fast.contains(S, q_tip)
    dev, _interior = P.launch_angle(q, P.steer_vector(q, n, q_sample), q_tip, q_sample)
    assert math.degrees(dev) == pytest.approx(75.0, abs=1e-6)
    assert q_new[0] > 8.0                     # in the branch (main radius 5)
    assert np.linalg.norm(q_new - q_sample) < 1.0
    code_r, q_r, *_ = _extend(S, q, f, n, q_sample, theta_deg=75, catheter=False)
    assert code_r == P.REBOUND and q_r[0] < 6.5   # the free flight stays in the main tube


def test_launch_falls_back_to_rebound_when_no_positive_lambda_exists(tjunction):
    _an, S = tjunction
    q_sample, _fs, _ = _on_wall(S, [20.0, 0, 32.9])
    q, f, n = _convex_lip(S, q_sample)
    code, *_ = _extend(S, q, f, n, q_sample, theta_deg=15)   # 15 deg cannot reach it
    assert code == P.REBOUND


def test_rays_leaving_through_an_open_end_hit_nothing(tube):
    _an, S = tube
    q, f, n = _on_wall(S, [-5, 0, 76])
    # inner side of a cap-less direction: from near the far end straight out along +z
    t, face, _q = fast.ray_first_hit(S, np.array([0.0, 0, 70]), np.array([0, 0, 1.0]), math.inf, -1)
    assert face == -1 and math.isinf(t)


# ------------------------------------------------------------ nearest-neighbour index
def test_kd_tree_nearest_neighbour_equals_the_linear_scan():
    rng = np.random.default_rng(11)
    lo, hi = np.array([-50.0, -30, -100]), np.array([50.0, 30, 100])
    N = 3000
    pts = np.zeros((N, 3))
    kd = rrt.kd_init(lo, hi, rrt.kd_capacity(N), N)
    blo, bhi, child, axis, split, head, count, nxt, meta = kd
    for n in range(1, N):
        # a growing, clustered tree (with duplicates), queries near and far
        if n % 50 == 0:
            pts[n - 1] = pts[n // 2]
        else:
            pts[n - 1] = rng.uniform(lo, lo + (hi - lo) * min(1.0, 0.05 + n / N))
        rrt.kd_insert(blo, bhi, child, axis, split, head, count, nxt, meta, pts, n - 1)
        if n % 37 == 0 or n < 20:
            for _ in range(5):
                q = rng.uniform(lo - 10, hi + 10)
                i_k = rrt.kd_nearest(blo, bhi, child, axis, split, head, nxt, pts, q)
                i_l = rrt.nearest_linear(pts, n, q)
                assert np.linalg.norm(pts[i_k] - q) == np.linalg.norm(pts[i_l] - q)
    assert meta[0] > 100  # the tree did split


def test_launch_from_the_inner_wall_of_a_bend_leaves_at_theta_and_meets_the_outer_wall(bend):
    _an, S = bend
    phi = math.radians(60)
    target = np.array([30 - 35 * math.cos(phi), 0, 20 + 35 * math.sin(phi)])  # outer wall
    q_sample, _fs, _ = _on_wall(S, target)
    launched = 0
    for a_deg in np.arange(5.0, 40.0, 1.0):  # inner wall points along the arc
        a = math.radians(a_deg)
        q, f, n = _on_wall(S, [30 - 25 * math.cos(a), 0, 20 + 25 * math.sin(a)])
        code, q_new, _f, q_tip, arrive, kappa = _extend(S, q, f, n, q_sample, theta_deg=30)
        if kappa > -1e-6:
            assert code == P.GLIDE  # a flat (quad diagonal) edge keeps the wire on the wall
            continue
        assert code == P.LAUNCH
        u = P.steer_vector(q, n, q_sample)
        lam = P.launch_lambda(q, u, q_sample, math.radians(30), P.LAUNCH_DEVIATION)
        assert np.allclose(q_tip, q + lam * u) and fast.contains(S, q_tip)
        assert math.degrees(math.acos(min(1.0, np.dot(arrive, u)))) == pytest.approx(30.0, abs=1e-6)
        assert np.linalg.norm((q_new - [30, 0, 20])[[0, 2]]) == pytest.approx(35.0, abs=0.6)
        launched += 1
    assert launched >= 5
