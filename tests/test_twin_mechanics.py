"""Wire mechanics of the twin: elastic guidewire + catheter in frictional contact with a wall."""

import math

import numpy as np
import pytest

from navigator.anatomy import shapes
from navigator.errors import InputError
from navigator.geometry import closest_points, contains_points
from navigator.robot.base import AxisPositions
from navigator.twin.mechanics import WireMechanics
from navigator.twin.params import load_twin_params

Z = np.array([0.0, 0.0, 1.0])
BEND_R, TUBE_R, STRAIGHT = 40.0, 12.5, 40.0


@pytest.fixture(scope="module")
def tube():
    return shapes.straight_tube(200.0, TUBE_R, 1000)


@pytest.fixture(scope="module")
def bend():
    return shapes.bend(BEND_R, TUBE_R, 90.0, STRAIGHT, faces=1000)


def ax(gi=0.0, gr=0.0, ci=0.0, cr=0.0) -> AxisPositions:
    return AxisPositions(gi, gr, ci, cr)


def twin(anatomy, name, entry=(0.0, 0.0, 2.0)):
    return WireMechanics(anatomy, load_twin_params(name), np.array(entry), Z)


def insert(m, to_mm, step=4.0, **kw):
    sh = None
    for L in np.arange(step, to_mm + 1e-9, step):
        sh = m.update(ax(L, **kw))
    return sh


def bend_plane_deg(sh) -> float:
    """Azimuth of the guidewire's tip bend about +z in the straight tube, 0 = anterior (-y)."""
    P = sh.guidewire
    v = P[-1] - P[-8]
    return math.degrees(math.atan2(v[0], -v[1]))  # v0 = z x u0 = +x for u0 = -y


def assert_inside(m, sh):
    for P, r in ((sh.guidewire[1:], m.params.guidewire.radius_mm),
                 (sh.catheter[1:], m.params.catheter.radius_mm)):
        if len(P) == 0:
            continue
        assert contains_points(m.surface, P).all()
        _, _, d = closest_points(m.surface, P)
        assert d.min() >= r - 0.05  # the tool's surface stays in the lumen


def test_straight_tube_tip_advances_by_the_commanded_insertion_when_perfect(tube):
    m = twin(tube, "perfect")
    a = insert(m, 40.0).guidewire_tip
    b = m.update(ax(70.0)).guidewire_tip
    assert b[2] - a[2] == pytest.approx(30.0, abs=0.05)
    assert np.linalg.norm((b - a)[:2]) < 0.5  # only the sag of the longer shaft
    assert_inside(m, m.update(ax(70.0)))


def test_straight_tube_tip_advances_less_with_slip_when_realistic(tube):
    m = twin(tube, "realistic")
    a = insert(m, 40.0).guidewire_tip
    b = m.update(ax(70.0)).guidewire_tip
    assert 0.8 * 30.0 < b[2] - a[2] < 30.0 - 0.5


def test_retracting_pulls_the_tip_back_along_its_path(tube):
    m = twin(tube, "perfect")
    at40 = insert(m, 40.0).guidewire_tip
    insert(m, 80.0)
    back = m.update(ax(40.0)).guidewire_tip
    assert np.linalg.norm(back - at40) < 0.1
    gone = m.update(ax(-5.0))
    assert np.allclose(gone.guidewire_tip, [0.0, 0.0, 2.0]) and len(gone.guidewire) == 2


def test_wire_and_catheter_stay_inside_the_lumen_through_a_bend(bend):
    for name in ("perfect", "realistic"):
        m = twin(bend, name)
        for L in range(4, 121, 4):
            sh = m.update(ax(L, 0.0, max(0.0, L - 50.0), 0.0))
            if L % 20 == 0:
                assert_inside(m, sh)
        assert_inside(m, m.update(ax(120.0, 60.0, 80.0, -90.0)))


def _radial_offsets(P, from_deg=0.0):
    """(in-plane mm from the bend's centerline arc, + toward the outer wall; 3D mm from it)
    of points in the arc beyond `from_deg` of turning."""
    c = np.array([BEND_R, 0.0, STRAIGHT])
    d = P - c
    turned = np.degrees(np.arctan2(d[:, 2], -d[:, 0]))
    inb = (P[:, 2] > STRAIGHT) & (P[:, 0] < BEND_R) & (turned >= from_deg)
    off = np.linalg.norm(d[inb][:, [0, 2]], axis=1) - BEND_R
    return off, np.hypot(off, d[inb][:, 1])


@pytest.mark.parametrize("name", ["perfect", "realistic"])
def test_wire_advancing_into_a_bend_lies_on_the_outer_wall(bend, name):
    m = twin(bend, name)
    insert(m, 60.0, step=3.0)
    for L in (78.0, 87.0, 96.0):  # tip inside the bend: deflected by the outer wall
        sh = m.update(ax(L))
        _, _, wall = closest_points(m.surface, sh.guidewire[-1:])
        assert wall[0] < m.params.guidewire.radius_mm + 0.1  # the tip touches the wall ...
        off, _ = _radial_offsets(sh.guidewire)  # entry -> tip
        assert len(off) >= 6 and off[-len(off) // 3:].min() > 0.0  # distal third outside ...
        assert off[-1] > 0.6 * TUBE_R  # ... and its tip on the outer wall


def test_wire_pushed_far_beyond_a_bend_relaxes_to_the_inner_wall_with_low_friction(bend):
    # a stiff wire whose tip has left the bend takes the least-bent line across it
    # (outer - inner - outer); the hydrophilic coating's low friction does not hold it out
    for name in ("perfect", "realistic"):
        off, _ = _radial_offsets(insert(twin(bend, name), 150.0, step=3.0).guidewire)
        assert len(off) > 20 and off.min() < -(TUBE_R - 1.0)


def test_base_rotation_turns_the_tip_bend_plane_one_to_one_when_perfect(tube):
    m = twin(tube, "perfect")
    insert(m, 40.0)
    for r in (0.0, 45.0, 90.0, 135.0, 60.0, -30.0, -90.0):
        sh = m.update(ax(40.0, r))
        assert bend_plane_deg(sh) == pytest.approx(r, abs=2.0)
        assert sh.tip_axes["guidewire_rotation_deg"] == pytest.approx(r)


def test_realistic_rotation_lags_by_wind_up_and_has_a_dead_band_on_reversal(tube):
    m = twin(tube, "realistic")
    insert(m, 40.0)
    lo = m.params.losses
    angles = [bend_plane_deg(m.update(ax(40.0, r))) for r in (5.0, 10.0)]
    assert max(abs(a) for a in angles) < 1.0  # twisting the shaft: the tip has not turned yet
    fwd = bend_plane_deg(m.update(ax(40.0, 60.0)))
    assert 60.0 - lo.rotation_windup_deg - lo.rotation_backlash_deg < fwd < 60.0 - 2.0
    back = bend_plane_deg(m.update(ax(40.0, 50.0)))  # reversal by 10 deg: inside the dead band
    assert back == pytest.approx(fwd, abs=0.5)
    far = bend_plane_deg(m.update(ax(40.0, 20.0)))
    assert far < fwd - 10.0 and far > 20.0  # turned back, still lagging behind the base


def test_same_commands_give_identical_shapes(bend):
    seq = [ax(10, 0), ax(40, 30), ax(70, -20, 20, 10), ax(90, 45, 50, 30), ax(60, 45, 50, 30)]
    a, b = twin(bend, "realistic"), twin(bend, "realistic")
    for c in seq:
        sa, sb = a.update(c), b.update(c)
        assert np.array_equal(sa.guidewire, sb.guidewire)
        assert np.array_equal(sa.catheter, sb.catheter)


def test_catheter_runs_over_the_wire_and_its_angled_tip_follows_its_rotation(tube):
    m = twin(tube, "perfect")
    insert(m, 80.0)
    sh = m.update(ax(80.0, 0.0, 40.0, 0.0))
    n = len(sh.catheter) - 1
    assert np.allclose(sh.catheter[:n], sh.guidewire[:n])  # concentric: one shape where both
    tips = []
    for r in (0.0, 90.0, 180.0):
        sh = m.update(ax(80.0, 0.0, 40.0, r))
        tips.append(sh.catheter_tip[:2].copy())
    # the 30 deg tip swings the catheter's end around the axis as the catheter turns
    assert np.linalg.norm(tips[0] - tips[2]) > 1.0
    assert np.linalg.norm(tips[0] - tips[1]) > 0.7


def test_prebent_tip_steers_into_a_t_junction_branch_only_when_turned_towards_it():
    a = shapes.t_junction(5.0, 3.0, 60.0, 30.0, 90.0, faces=2000)  # branch toward +x at z=30
    ends = {}
    for rot in (90.0, -90.0):  # +90: bend toward +x (branch), -90: away from it
        m = WireMechanics(a, load_twin_params("perfect"), np.array([3.0, 0.0, 1.0]), Z)
        m.update(ax(10.0))
        m.update(ax(10.0, rot))
        for L in np.arange(12.0, 44.0, 1.0):
            sh = m.update(ax(L, rot))
        ends[rot] = sh.guidewire_tip
    assert ends[90.0][0] > 12.0  # deep in the branch
    assert ends[-90.0][0] < 5.0 and ends[-90.0][2] > 38.0  # went on up the main tube


def test_bad_axes_and_entry_are_input_errors(tube):
    m = twin(tube, "perfect")
    with pytest.raises(InputError, match="guidewire_rotation_deg"):
        m.update(ax(10.0, float("nan")))
    with pytest.raises(InputError, match="catheter_insertion_mm"):
        m.update(type("A", (), {"guidewire_insertion_mm": 1.0, "guidewire_rotation_deg": 0.0,
                                "catheter_rotation_deg": 0.0})())
    with pytest.raises(InputError, match="entry_direction"):
        WireMechanics(tube, load_twin_params("perfect"), np.zeros(3), np.zeros(3))
