"""Tool inventory TOML, branch takeoffs and the catheter failure bound R < L sin|alpha - theta|."""

import math

import pytest

from navigator.anatomy import shapes
from navigator.errors import InputError
from navigator.planning.inventory import (Takeoff, choose_catheter, lateral_deviation_mm,
                                          launch_fails, load_inventory, route_takeoffs,
                                          takeoffs_from_landmarks)


def test_failure_bound_is_radius_below_tip_length_times_sine_of_misalignment():
    # L = 10 mm, 30 degrees off: deviation 5 mm
    assert lateral_deviation_mm(10, 60, 30) == pytest.approx(5.0)
    assert launch_fails(R_mm=3.0, L_mm=10, alpha_deg=60, theta_deg=30)       # 3 < 5
    assert not launch_fails(R_mm=6.0, L_mm=10, alpha_deg=60, theta_deg=30)   # 6 > 5
    assert not launch_fails(R_mm=1.0, L_mm=10, alpha_deg=45, theta_deg=45)   # aligned
    # symmetric in the sign of the misalignment, longer tips fail sooner
    assert lateral_deviation_mm(10, 30, 60) == lateral_deviation_mm(10, 60, 30)
    assert launch_fails(4.0, 20, 50, 30) and not launch_fails(4.0, 10, 50, 30)


def test_default_inventory_spans_15_to_120_degrees_with_tip_lengths():
    inv = load_inventory()
    thetas = sorted(c.theta_deg for c in inv.catheters)
    assert thetas[0] == 15 and thetas[-1] == 120 and len(thetas) >= 6
    assert all(c.tip_length_mm > 0 for c in inv.catheters)
    assert inv.catheter(inv.default_catheter).theta_deg == 30   # the paper's catheter
    assert all(w.radius_mm > 0 and 0 < w.tip_angle_deg <= 180 for w in inv.guidewires)


def test_choose_catheter_minimises_misalignment_and_prefers_no_predicted_failure():
    inv = load_inventory()
    best, checks = choose_catheter(inv, [Takeoff("LCCA", 88.0, 3.5, "test")])
    assert best.theta_deg == 90
    mine = [c for c in checks if c.catheter == best.name]
    assert not any(c.fails for c in mine)
    best2, _ = choose_catheter(inv, [Takeoff("BCA", 80, 6, "t"), Takeoff("RCCA", 28, 3.5, "t")])
    # worst misalignment over the route is smallest near the middle of 28..80
    assert 45 <= best2.theta_deg <= 60


def test_bad_inventory_names_the_file_and_field(tmp_path):
    p = tmp_path / "tools.toml"
    p.write_text('[[catheter]]\nname = "x"\ntip_length_mm = 10\n')
    with pytest.raises(InputError, match=r"tools.toml.*catheter.*theta_deg"):
        load_inventory(p)
    p.write_text('[[catheter]]\nname = "x"\ntheta_deg = 200\ntip_length_mm = 10\n')
    with pytest.raises(InputError, match="theta_deg"):
        load_inventory(p)
    p.write_text("not toml [")
    with pytest.raises(InputError, match="invalid TOML"):
        load_inventory(p)
    with pytest.raises(InputError, match="does not exist"):
        load_inventory(tmp_path / "missing.toml")
    with pytest.raises(InputError, match="no catheter"):
        load_inventory().catheter("nonexistent")


@pytest.mark.parametrize("angle", [60.0, 90.0])
def test_takeoff_angle_and_radius_estimated_from_landmarks_on_a_t_junction(angle):
    an = shapes.t_junction(main_radius_mm=5, branch_radius_mm=3, angle_deg=angle, faces=4000)
    (t,) = takeoffs_from_landmarks(an, "LCCA")
    assert t.alpha_deg == pytest.approx(angle, abs=6.0)
    assert t.radius_mm == pytest.approx(3.0, abs=0.4)


def test_route_to_rcca_passes_the_bca_on_a_phantom():
    from navigator.anatomy import load

    an = load("classic")
    route = route_takeoffs(an, "RCCA")
    assert [t.branch for t in route] == ["BCA", "RCCA"]
    assert all(0 <= t.alpha_deg <= 180 and t.radius_mm > 0 for t in route)
    assert not math.isnan(route[0].alpha_deg)
