"""The planner end to end: phantoms, determinism, backends, goal/avoid rules, start node."""


import numpy as np
import pytest

from navigator.anatomy import load, shapes
from navigator.errors import InputError
from navigator.geometry import build_surface
from navigator.planning.plan import Plan
from navigator.planning.planner import PlannerParams, context, plan
from navigator.planning.start import random_starts, start_node

PHANTOMS = ("classic", "bovine", "vertebral")


@pytest.fixture(scope="module")
def phantoms():
    return {k: load(k) for k in PHANTOMS}


@pytest.mark.parametrize("kind", PHANTOMS)
@pytest.mark.parametrize("target", ["LCCA", "RCCA"])
def test_plans_reach_both_targets_on_all_three_phantoms(phantoms, kind, target):
    an = phantoms[kind]
    p = plan(an, target, params=PlannerParams(seed=0))
    assert p.success, p.reason
    goal, avoid = context(an).masks_for(an, target, None)
    T = p.tree
    assert goal[p.nodes[-1].face]
    # the search stopped at the first goal node: no other tree node is on a goal face
    assert goal[T.face[: T.n]].sum() == 1
    assert not avoid[T.face[1: T.n]].any()          # no node ever added in an avoid region
    assert p.nodes[0].primitive == "start"
    assert all(n.primitive in ("glide", "rebound", "launch") for n in p.nodes[1:])
    assert all(an.wall_faces[n.face] for n in p.nodes)
    assert len(p.steps) == len(p.nodes) - 1
    last = p.steps[-1]["absolute"]
    assert last["guidewire_insertion_mm"] == pytest.approx(p.path_length_mm, rel=1e-6)
    again = Plan.from_json(p.to_json())
    assert again.nodes == p.nodes and again.steps == p.steps and again.success


def test_same_seed_gives_the_same_plan_and_another_seed_another(phantoms):
    an = phantoms["classic"]
    a = plan(an, "LCCA", params=PlannerParams(seed=5))
    b = plan(an, "LCCA", params=PlannerParams(seed=5))
    c = plan(an, "LCCA", params=PlannerParams(seed=6))
    assert a.nodes == b.nodes and a.iterations == b.iterations
    assert np.array_equal(a.tree.points, b.tree.points)
    assert (c.iterations, c.tree_size) != (a.iterations, a.tree_size)


def test_fast_and_reference_backends_grow_the_same_tree(phantoms):
    an = phantoms["vertebral"]
    params = PlannerParams(seed=3, max_iterations=1500)
    f = plan(an, "RCCA", params=params, backend="fast")
    r = plan(an, "RCCA", params=params, backend="reference")
    assert f.iterations == r.iterations and f.tree_size == r.tree_size
    assert np.array_equal(f.tree.points, r.tree.points)
    assert np.array_equal(f.tree.parents, r.tree.parents)


def test_printed_kappa_and_interior_launch_options_run(phantoms):
    an = phantoms["bovine"]
    p = plan(an, "RCCA", params=PlannerParams(kappa="printed", launch_angle="interior",
                                              max_iterations=3000))
    assert p.iterations > 0 and p.tree_size > 1
    assert p.params["kappa"] == "printed"


def test_a_budget_too_small_fails_with_a_reason_and_the_tree_can_be_continued(phantoms):
    an = phantoms["classic"]
    p = plan(an, "LCCA", params=PlannerParams(max_iterations=20))
    assert not p.success and "iterations" in p.reason and p.nodes == ()
    q = plan(an, "LCCA", params=PlannerParams(max_iterations=60_000), tree=p.tree)
    assert q.stats["tree_reused"] and q.success
    assert np.array_equal(q.tree.points[: p.tree_size], p.tree.points)


def test_random_starts_lie_in_the_lumen_and_start_on_the_aorta_wall(phantoms):
    an = phantoms["classic"]
    S = context(an).S
    P, D = random_starts(an, 10, seed=1, S=S)
    P2, _ = random_starts(an, 10, seed=1, S=S)
    assert np.array_equal(P, P2)
    assert np.allclose(np.linalg.norm(D, axis=1), 1)
    assert (D[:, 2] > 0.9).all()           # up the descending aorta (LPS: +z superior)
    for p, d in zip(P, D):
        q, f, _n = start_node(S, p, d)
        assert an.wall_faces[f] and (q - p) @ d > 0


def test_start_node_is_the_first_wall_contact_along_the_wire_axis():
    an = shapes.straight_tube(length_mm=120, radius_mm=5, faces=4000)
    S = build_surface(an)
    p = np.array([1.0, 0, 10])
    d = np.array([0.1, 0, 1.0])
    d /= np.linalg.norm(d)
    q, f, n = start_node(S, p, d)
    # analytic: x = 1 + 0.1 t' reaches the radius 5 at t' = 40 (z = 50)
    assert q[0] == pytest.approx(5.0, abs=0.1) and q[2] == pytest.approx(50.0, abs=1.5)
    assert n[0] > 0.9


def test_start_outside_the_lumen_is_an_input_error():
    an = shapes.straight_tube(length_mm=60, radius_mm=5, faces=2000)
    S = build_surface(an)
    with pytest.raises(InputError, match="outside the lumen"):
        start_node(S, np.array([20.0, 0, 30]), np.array([0, 0, 1.0]))   # 15 mm outside
    with pytest.raises(InputError, match="open end"):
        start_node(S, np.array([0.0, 0, 10]), np.array([0, 0, 1.0]))


def test_plan_on_a_bend_from_the_start_landmark_reaches_the_far_end():
    an = shapes.bend(faces=3000)
    p = plan(an, "LCCA", params=PlannerParams(seed=2, max_iterations=20_000))
    assert p.success
    assert np.linalg.norm(p.points[-1] - an.landmarks["LCCA"][0]) < 12


def test_bad_parameters_are_input_errors():
    with pytest.raises(InputError, match="tau_bend_deg"):
        PlannerParams(tau_bend_deg=0).validate()
    with pytest.raises(InputError, match="kappa"):
        PlannerParams(kappa="curvature").validate()
    an = shapes.bend(faces=1000)
    with pytest.raises(InputError, match="unknown target"):
        plan(an, "LSA")


def test_an_observed_tip_touching_the_wall_snaps_to_it_instead_of_flying_on():
    an = shapes.straight_tube(length_mm=120, radius_mm=5, faces=4000)
    S = build_surface(an)
    for x in (4.7, 5.5):                              # 0.3 mm inside, 0.5 mm outside the wall
        p = np.array([x, 0, 30.0])
        q, f, n = start_node(S, p, np.array([0, 0, 1.0]))
        assert np.linalg.norm(q - p) < 0.7 and q[2] == pytest.approx(30.0, abs=0.3)


def test_replanning_from_a_point_on_a_previous_path_reaches_the_goal(phantoms):
    an = phantoms["bovine"]
    base = plan(an, "RCCA", params=PlannerParams(seed=0))
    i = len(base.nodes) // 2
    d = base.points[i + 1] - base.points[i]
    p = plan(an, "RCCA", start_point=base.points[i] - 0.3 * np.array(base.nodes[i].normal),
             start_direction=d, params=PlannerParams(seed=1))
    assert p.success and np.linalg.norm(p.points[0] - base.points[i]) < 1.0


def test_root_direction_follows_the_wall_for_a_glancing_contact_and_is_free_for_a_steep_one():
    from navigator.planning.planner import root_direction

    n = np.array([0.0, 0, 1])
    glancing = np.array([1.0, 0, 0.5])          # 26.6 deg onto the wall
    v = root_direction(glancing, n, tau_bend_deg=60)
    assert np.allclose(v, [1, 0, 0])
    steep = np.array([0.3, 0, 1.0])             # 73 deg onto the wall, steeper than tau
    assert np.all(root_direction(steep, n, tau_bend_deg=60) == 0)
    assert np.linalg.norm(root_direction(steep, n, tau_bend_deg=80)) == pytest.approx(1.0)


def test_a_start_axis_meeting_a_wrong_branch_is_tilted_to_a_clear_contact(phantoms):
    """Replanning from a tip in the arch whose axis points into the LSA's ostium (an avoid
    region for the RCCA): the start takes the least tilted axis whose contact is clear, so
    a route is found from there instead of none."""
    from navigator.planning.start import tilted_clear_of

    an = phantoms["classic"]
    ctx = context(an)
    S = ctx.S
    _goal, avoid = ctx.masks_for(an, "RCCA", None)
    lsa = an.landmarks["LSA"][0]
    p = lsa + np.array([0.0, -5.0, -25.0])
    d = (lsa - p) / np.linalg.norm(lsa - p)
    assert avoid[start_node(S, p, d)[1]]                        # straight on: the LSA
    tilted = tilted_clear_of(S, p, d, avoid, 45.0)
    assert 0.0 < np.degrees(np.arccos(np.clip(tilted @ d, -1, 1))) <= 45.0
    pl = plan(an, "RCCA", p, d, PlannerParams(seed=0, max_iterations=20000))
    assert pl.success and not avoid[pl.nodes[0].face]
    assert np.allclose(pl.start_direction, tilted)
