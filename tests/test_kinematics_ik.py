"""Inverse kinematics (section IV): insertions, rotation signs, absolute vs relative steps."""

import math

import numpy as np
import pytest

from navigator.kinematics import plan_steps, rotation_angle_deg
from navigator.planning.plan import AXES, PlanNode


def node(p, n=(0, 0, 1), prim="glide", tip=None):
    return PlanNode(point=tuple(map(float, p)), normal=tuple(map(float, n)), face=0,
                    primitive=prim, tip=None if tip is None else tuple(map(float, tip)))


def test_guidewire_only_step_inserts_the_distance_and_rotates_by_the_incidence_angle():
    # wall normal +z (out of the lumen): arriving parallel to the wall -> 0, into it -> +45
    steps = plan_steps([node((0, 0, 0), prim="start"), node((3, 0, 0)),
                        node((4, 0, 1), prim="rebound"), node((5, 0, 0))])
    r = [s["relative"] for s in steps]
    assert r[0]["guidewire_insertion_mm"] == pytest.approx(3.0)
    assert r[0]["guidewire_rotation_deg"] == pytest.approx(0.0, abs=1e-9)
    assert r[1]["guidewire_insertion_mm"] == pytest.approx(math.sqrt(2))
    assert r[1]["guidewire_rotation_deg"] == pytest.approx(45.0)     # into the wall: +
    assert r[2]["guidewire_rotation_deg"] == pytest.approx(-45.0)    # away from it: -
    assert all(s["relative"]["catheter_insertion_mm"] == 0 for s in steps)


def test_absolute_steps_are_running_sums_of_relative_steps_from_zero():
    nodes = [node((0, 0, 0), prim="start")] + [node((i * 2.0, math.sin(i), 0)) for i in range(1, 8)]
    steps = plan_steps(nodes)
    acc = dict.fromkeys(AXES, 0.0)
    for s in steps:
        for k in AXES:
            acc[k] += s["relative"][k]
            assert s["absolute"][k] == pytest.approx(acc[k], abs=1e-5)
    assert [s["index"] for s in steps] == list(range(len(nodes) - 1))


def test_launch_advances_the_catheter_over_the_wire_then_by_d_c_and_sets_its_rotation():
    theta = math.radians(30)
    q_near = np.array([10.0, 0, 0])
    q_tip = q_near + 4.0 * np.array([1.0, 0, 0])                     # lam = 4 along u = +x
    s = np.array([math.cos(theta), math.sin(theta), 0])             # 30 deg off the axis
    q_new = q_tip + 6.0 * s
    nodes = [node((0, 0, 0), prim="start"), node(q_near),
             node(q_new, n=(0, 1, 0), prim="launch", tip=q_tip)]
    st = plan_steps(nodes)[1]
    rel = st["relative"]
    assert st["d_c_mm"] == pytest.approx(4.0) and st["d_g_mm"] == pytest.approx(6.0)
    # the catheter first catches up 10 mm over the wire, then d_c
    assert rel["catheter_insertion_mm"] == pytest.approx(14.0)
    assert rel["guidewire_insertion_mm"] == pytest.approx(10.0)      # d_c + d_g
    assert st["absolute"]["guidewire_insertion_mm"] == pytest.approx(20.0)
    # phi_c = arctan(t_c . s / |t_c x s|) = 90 - 30 for a wire leaving at 30 degrees
    assert rel["catheter_rotation_deg"] == pytest.approx(60.0)
    assert st["t_c"] == pytest.approx([1.0, 0, 0])
    # the wire meets the wall (normal +y) at 30 deg incidence: phi_g = +30
    assert rel["guidewire_rotation_deg"] == pytest.approx(30.0)


def test_rotation_angle_sign_follows_the_dot_product():
    t = np.array([1.0, 0, 0])
    assert rotation_angle_deg(t, [0, 0, 1]) == pytest.approx(0.0, abs=1e-12)
    assert rotation_angle_deg(t, [1, 0, 1]) == pytest.approx(45.0)
    assert rotation_angle_deg(t, [-1, 0, 1]) == pytest.approx(-45.0)
    assert rotation_angle_deg(t, [1, 0, 0]) == pytest.approx(90.0)


def test_a_single_node_path_has_no_steps():
    assert plan_steps([node((0, 0, 0), prim="start")]) == []
