"""Kalman tip tracker: gating, coasting, lost state, smoother."""

import numpy as np
import pytest

from navigator.tracking import TipTracker, rts_smooth_track


def _track(n=90, fps=30.0, seed=0, noise=0.7):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fps
    truth = np.stack([200 + 60 * t, 300 + 40 * np.sin(2 * t)], axis=1)
    return t, truth, truth + rng.normal(0, noise, truth.shape)


def test_filtered_track_is_closer_to_the_truth_than_the_detections():
    t, truth, det = _track()
    tr = TipTracker(dim=2, meas_std=0.7, accel_std=250.0)
    est = np.array([tr.update(ti, z).position for ti, z in zip(t, det)])
    e_det = np.linalg.norm(det - truth, axis=1)[10:].mean()
    e_est = np.linalg.norm(est - truth, axis=1)[10:].mean()
    assert e_est < 0.9 * e_det


def test_outlier_is_gated_and_does_not_move_the_track():
    t, truth, det = _track()
    det[40] = det[40] + [80.0, -60.0]
    tr = TipTracker(dim=2, meas_std=0.7, accel_std=250.0)
    states = [tr.update(ti, z) for ti, z in zip(t, det)]
    assert not states[40].accepted and states[40].status == "coasting"
    assert states[40].mahalanobis2 > tr.gate_chi2
    assert np.linalg.norm(states[40].position - truth[40]) < 3.0
    assert states[41].accepted


def test_coasting_through_misses_grows_the_covariance_then_reacquires():
    t, truth, det = _track()
    det[30:36] = np.nan
    tr = TipTracker(dim=2, meas_std=0.7, accel_std=250.0, lost_after_s=1.0)
    states = [tr.update(ti, z) for ti, z in zip(t, det)]
    sig = [np.trace(s.covariance) for s in states[29:36]]
    assert all(b > a for a, b in zip(sig, sig[1:]))
    assert all(s.status == "coasting" for s in states[30:36])
    # the motion model carried it: the truth lies within the grown uncertainty
    err = states[35].position - truth[35]
    assert err @ np.linalg.solve(states[35].covariance, err) < 13.8
    assert states[36].status == "tracking"


def test_track_is_lost_after_the_configured_time_and_restarts_on_the_next_detection():
    t, truth, det = _track(n=60, fps=30.0)
    det[10:40] = np.nan
    tr = TipTracker(dim=2, meas_std=0.7, accel_std=250.0, lost_after_s=0.5)
    states = [tr.update(ti, z) for ti, z in zip(t, det)]
    lost = [i for i, s in enumerate(states) if s.status == "lost"]
    assert lost and lost[0] == pytest.approx(9 + 0.5 * 30, abs=1.5)
    assert states[40].status == "tracking" and np.linalg.norm(states[40].position - det[40]) < 1e-9


def test_rts_smoother_beats_the_filter_offline_and_fills_gaps():
    t, truth, det = _track(seed=3)
    det[50:55] = np.nan
    tr = TipTracker(dim=2, meas_std=0.7, accel_std=250.0)
    filt = np.array([tr.update(ti, z).position for ti, z in zip(t, det)])
    sm = rts_smooth_track(t, det, meas_std=0.7, accel_std=250.0)
    assert np.isfinite(sm).all()
    e_f = np.linalg.norm(filt - truth, axis=1)[10:].mean()
    e_s = np.linalg.norm(sm - truth, axis=1)[10:].mean()
    assert e_s < e_f


def test_three_dimensional_tracker_in_millimetres():
    rng = np.random.default_rng(1)
    t = np.arange(40) / 15.0
    truth = np.stack([10 * t, 2 * t, 50 + 5 * t], axis=1)
    tr = TipTracker(dim=3, meas_std=0.5, accel_std=20.0)
    for ti, z in zip(t, truth + rng.normal(0, 0.5, truth.shape)):
        s = tr.update(ti, z)
    assert s.position.shape == (3,) and np.linalg.norm(s.position - truth[-1]) < 1.0
    np.testing.assert_allclose(s.velocity, [10, 2, 5], atol=2.0)
    pred, cov = tr.predict(t[-1] + 0.5)
    assert np.linalg.norm(pred - (truth[-1] + 0.5 * np.array([10, 2, 5]))) < 2.0 and cov.shape == (3, 3)


def test_a_jump_across_a_commanded_motion_is_accepted_after_a_maneuver():
    """A tip at rest jumps 30 px while the robot moves: gated as an outlier unless the
    tracker is told a motion ended (maneuver), then accepted with zero velocity."""
    def run(maneuver):
        tr = TipTracker(dim=2, meas_std=1.5, accel_std=400.0)
        for i in range(10):
            tr.update(i / 15, np.array([100.0, 100.0]))
        if maneuver:
            tr.maneuver(40.0)
        return tr, tr.update(10 / 15, np.array([130.0, 100.0]))

    _tr, plain = run(False)
    assert not plain.accepted
    tr, moved = run(True)
    assert moved.accepted and np.linalg.norm(moved.position - [130.0, 100.0]) < 2.0
    assert np.linalg.norm(moved.velocity) < 200.0  # not extrapolated as a 450 px/s motion
    nxt = tr.update(11 / 15, np.array([130.5, 100.0]))
    assert nxt.accepted and np.linalg.norm(nxt.position - [130.3, 100.0]) < 1.5


def test_a_detection_of_larger_stated_noise_moves_the_track_less_and_passes_a_wider_gate():
    def after(z, std):
        tr = TipTracker(dim=2, meas_std=1.0, accel_std=1.0)
        tr.update(0.0, np.zeros(2))
        return tr, tr.update(0.1, z, std)

    _tr, sure = after(np.array([3.0, 0.0]), None)
    tr, vague = after(np.array([3.0, 0.0]), 20.0)
    assert sure.accepted and vague.accepted
    assert 0.0 < vague.position[0] < 0.5 * sure.position[0]
    assert np.allclose(tr._kf.R, np.eye(2))              # the stated noise was for that call only
    _tr, far = after(np.array([30.0, 0.0]), None)
    _tr, far_vague = after(np.array([30.0, 0.0]), 20.0)
    assert not far.accepted and far_vague.accepted
