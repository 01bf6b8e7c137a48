"""Drive-train losses of one axis: slip, stick-slip, backlash, wind-up, transmission."""

import pytest

from navigator.twin._losses import InsertionTransmission, RotationTransmission


def test_lossless_insertion_and_rotation_transmit_exactly():
    ins = InsertionTransmission(0.0, 0.0, 0.0)
    rot = RotationTransmission(0.0, 0.0, 0.0, 1.0, 0.0)
    for c in (0.0, 3.0, 10.0, 4.0, -2.0, 7.5):
        assert ins.update(c) == pytest.approx(c)
    for c in (0.0, 30.0, -45.0, 180.0, 90.0):
        assert rot.update(c) == pytest.approx(c)


def test_insertion_slip_loses_a_fraction_of_every_increment():
    ins = InsertionTransmission(0.1, 0.0, 0.0)
    assert ins.update(10.0) == pytest.approx(9.0)
    assert ins.update(20.0) == pytest.approx(18.0)
    assert ins.update(15.0) == pytest.approx(13.5)  # retraction slips too


def test_insertion_sticks_until_the_stored_push_exceeds_static_friction():
    ins = InsertionTransmission(0.0, 1.0, 0.4)
    assert ins.update(0.8) == 0.0  # below the static threshold: the tool does not slide
    assert ins.update(2.0) == pytest.approx(1.6)  # slides, keeping the kinetic push stored
    assert ins.update(1.0) == pytest.approx(1.6)  # reversal inside the dead band: no motion
    assert ins.update(0.0) == pytest.approx(0.4)  # pulled beyond it: slides back
    assert ins.update(1.0, friction_scale=3.0) == pytest.approx(0.4)  # more friction, more play


def test_rotation_backlash_is_a_dead_band_on_reversal():
    rot = RotationTransmission(6.0, 0.0, 0.0, 1.0, 0.0)
    assert rot.update(20.0) == pytest.approx(17.0)
    assert rot.update(15.0) == pytest.approx(17.0)  # inside the 6 deg band
    assert rot.update(10.0) == pytest.approx(13.0)
    assert rot.update(14.0) == pytest.approx(13.0)


def test_rotation_winds_up_until_torque_overcomes_friction_then_releases():
    rot = RotationTransmission(0.0, 15.0, 5.0, 1.0, 0.0)
    assert [rot.update(c) for c in (5.0, 10.0, 15.0)] == [0.0, 0.0, 0.0]  # shaft twisting
    assert rot.update(20.0) == pytest.approx(15.0)  # released, 5 deg of twist kept
    assert rot.update(31.0) == pytest.approx(26.0)
    assert rot.update(20.0) == pytest.approx(26.0)  # unwinding first on reversal


def test_rotation_gain_and_whip_distort_the_transmitted_angle():
    rot = RotationTransmission(0.0, 0.0, 0.0, 0.9, 3.0)
    assert rot.update(90.0) == pytest.approx(81.0)  # sin(2 * 90 deg) = 0
    assert rot.update(45.0) == pytest.approx(0.9 * 45.0 + 3.0)
    assert rot.update(45.0, whip_scale=0.0) == pytest.approx(0.9 * 45.0)
