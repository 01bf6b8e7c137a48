"""The serial driver against the simulated controller: every command and every fault.

After each injected fault: the robot ends held (fault latched, feed hold sent, motion
refused), no motion line was sent twice (the simulator logs what it received), and the
error says what happened. Time runs 50x faster in the simulator (2x in the mid-move
tests, so that a loaded machine cannot finish the move first); waits are event-based.
"""

import _thread
import re
import signal
import threading
import time
from collections import Counter

import pytest

from navigator.errors import RobotError
from navigator.robot.base import AxisPositions, MotionRefused, NullRobot, open_robot
from navigator.robot.config import load_config
from navigator.robot.driver import GrblHalRobot
from navigator.robot.simulator import BANNER, SimulatedController

SPEEDUP = 50.0


def fast_config(**kw):
    base = dict(status_poll_s=0.02, status_stale_s=0.6, ack_s=0.8, command_s=3.0,
                connect_s=3.0, jog_cancel_s=0.4, idle_margin_s=3.0)
    base.update(kw)
    return load_config().with_(**base)


def make_rig(cfg=None, **sim_kw):
    cfg = cfg or fast_config()
    sim = SimulatedController(cfg, speedup=sim_kw.pop("speedup", SPEEDUP), **sim_kw)
    robot = GrblHalRobot(cfg, sim.start(), simulator=sim)
    return robot, sim


@pytest.fixture
def rig():
    robot, sim = make_rig()
    robot.connect()
    yield robot, sim
    robot.close()


def motion_lines(sim):
    return [ln for ln in sim.received_lines() if re.match(r"N\d+ ", ln)]


def assert_no_motion_sent_twice(sim):
    counts = Counter(motion_lines(sim))
    assert all(c == 1 for c in counts.values()), counts


def assert_held(robot, sim, *, hold_delivered=True):
    assert robot.held and robot.fault
    if hold_delivered:
        assert sim.wait_for(lambda s: b"!" in s._realtime, 5)
        assert sim.wait_for(lambda s: s.state not in ("Run", "Jog"), 5)
    with pytest.raises(MotionRefused, match="refused"):
        robot.move(AxisPositions(guidewire_insertion_mm=1.0), "after-fault")
    assert_no_motion_sent_twice(sim)


FAR = AxisPositions(guidewire_insertion_mm=20.0, catheter_insertion_mm=20.0)  # 2.5 s simulated
SLOW = 2.0  # speedup for mid-move tests: FAR lasts 1.25 s real, so a loaded CI machine
#             cannot finish it before the test sees Run and injects its fault


@pytest.fixture
def slow_rig():
    robot, sim = make_rig(speedup=SLOW)
    robot.connect()
    yield robot, sim
    robot.close()


def start_long_move(robot, sim, move_id="long"):
    assert sim.speedup <= SLOW, "use slow_rig: at 50x the move is over in 50 ms"
    robot.move(FAR, move_id)
    assert sim.wait_state("Run", 5)


# ----------------------------------------------------------------------------- commands
def test_connect_reads_axes_settings_and_status(rig):
    robot, sim = rig
    assert robot.build_info.axes == "XYZAB"
    assert robot.warnings == []
    st = robot.status()
    assert st.state == "Idle" and st.positions == AxisPositions()
    assert sim.received_lines()[:2] == ["$I", "$$"]
    assert sim.received_realtime()[0] == b"\x18"  # soft reset before anything else


def test_move_reaches_absolute_target_and_sim_motors_agree(rig):
    robot, sim = rig
    target = AxisPositions(5.0, 90.0, 2.0, -30.0)
    robot.move(target, "m1")
    st = robot.wait_idle(10)
    assert st.positions == target
    assert sim.machine_positions() == target
    assert motion_lines(sim) == ["N1 G21 G90 G94 G1 X5.000 Y2.000 A90.000 B-30.000 F6081.347"]


def test_move_id_is_never_sent_twice(rig):
    robot, sim = rig
    robot.move(AxisPositions(guidewire_insertion_mm=1.0), "once")
    robot.wait_idle(10)
    with pytest.raises(MotionRefused, match="already sent once"):
        robot.move(AxisPositions(guidewire_insertion_mm=1.0), "once")
    assert len(motion_lines(sim)) == 1


def test_limits_and_max_step_are_checked_before_anything_is_sent(rig):
    robot, sim = rig
    with pytest.raises(MotionRefused, match="outside the travel"):
        robot.move(AxisPositions(guidewire_insertion_mm=-1.0), "neg")
    with pytest.raises(MotionRefused, match="exceeds max_step"):
        robot.move(AxisPositions(guidewire_rotation_deg=500.0), "big")
    assert motion_lines(sim) == [] and not robot.held


def test_streaming_many_moves_counts_characters_against_a_small_rx_buffer():
    robot, sim = make_rig(rx_buffer=128, planner_blocks=4)
    robot.connect()
    try:
        for i in range(1, 31):
            robot.move(AxisPositions(guidewire_insertion_mm=0.1 * i, guidewire_rotation_deg=i),
                       f"s{i}")
        st = robot.wait_idle(20)
        assert st.positions == AxisPositions(guidewire_insertion_mm=3.0, guidewire_rotation_deg=30)
        assert sim.rx_overflows == 0
        assert len(motion_lines(sim)) == 30
        assert_no_motion_sent_twice(sim)
    finally:
        robot.close()


def test_inverse_time_feed_mode_sends_g93_and_arrives():
    robot, sim = make_rig(fast_config(feed_mode="inverse_time"))
    robot.connect()
    try:
        robot.move(AxisPositions(3.0, 45.0, 1.0, 0.0), "g93")
        assert robot.wait_idle(10).positions == AxisPositions(3.0, 45.0, 1.0, 0.0)
        assert " G93 G1 " in motion_lines(sim)[0]
    finally:
        robot.close()


def test_hold_stops_and_resume_finishes_the_move(slow_rig):
    robot, sim = slow_rig
    start_long_move(robot, sim)
    robot.hold()
    assert sim.wait_for(lambda s: s._state == "Hold" and s._v == 0, 5)
    assert robot.status().state == "Hold"
    robot.resume()
    assert robot.wait_idle(10).positions == FAR


def test_home_unlock_and_reset_commands():
    robot, sim = make_rig(start_in_alarm=True)
    robot.connect()
    try:
        assert any("Alarm" in w for w in robot.warnings)
        with pytest.raises(MotionRefused, match="Alarm"):
            robot.move(AxisPositions(guidewire_insertion_mm=1.0), "locked")
        robot.unlock()
        assert robot.status().state == "Idle"
        robot.move(AxisPositions(guidewire_insertion_mm=2.0, catheter_rotation_deg=10), "m")
        robot.wait_idle(10)
        robot.home()
        assert robot.status().machine == AxisPositions()
        robot.reset()
        assert robot.status().state == "Idle" and not robot.held
    finally:
        robot.close()


def test_jog_and_jog_cancel(rig):
    robot, sim = rig
    robot.jog(AxisPositions(guidewire_insertion_mm=2.0))
    robot.wait_idle(10)
    assert sim.machine_positions().guidewire_insertion_mm == pytest.approx(2.0)
    robot.jog(AxisPositions(guidewire_insertion_mm=20.0), feed=12.0)  # 2 s real: still jogging
    assert sim.wait_for(lambda s: s._pos[0] > 3.0, 5)  # jogging
    robot.jog_cancel()
    assert sim.state == "Idle" and b"\x18" not in sim.received_realtime()[1:]
    assert not robot.held, robot.fault  # stopping short of the jog target is not a fault
    assert 2.0 < sim.machine_positions().guidewire_insertion_mm < 22.0


def test_jog_cancel_that_leaves_the_controller_in_jog_falls_back_to_reset_and_unlock(rig):
    robot, sim = rig
    sim.ignore_jog_cancel = True
    robot.jog(AxisPositions(catheter_insertion_mm=24.0), feed=5.0)  # 5.8 s real >> jog_cancel_s
    assert sim.wait_state("Jog", 5)
    robot.jog_cancel()
    assert any("still in Jog" in w for w in robot.warnings)
    assert sim.received_realtime().count(b"\x18") == 2  # connect + fallback
    assert robot.status().state == "Idle" and not robot.held
    # the simulator's thread may log the unlock line a moment after the driver saw it work
    deadline = time.monotonic() + 5.0
    while "$X" not in sim.received_lines() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert "$X" in sim.received_lines()


def test_sticky_error_is_cleared_so_the_next_line_runs(rig):
    robot, sim = rig
    with pytest.raises(RobotError, match="error:20"):
        robot._command("G5")
    robot.move(AxisPositions(guidewire_insertion_mm=1.0), "after-error")
    assert robot.wait_idle(10).positions.guidewire_insertion_mm == 1.0
    i = sim.received_lines().index("G5")
    assert sim.received_lines()[i + 1] == ""  # the empty sync line (protocol.c clears on it)


def test_simulator_models_the_sticky_error_itself():
    import serial

    banner, expected = BANNER.encode(), [b"error:20", b"error:20", b"ok", b"ok"]

    cfg = fast_config()
    sim = SimulatedController(cfg, speedup=SPEEDUP)
    port = serial.Serial(sim.start(), timeout=0.5)
    try:
        port.write(b"G5\nG1 X1 F100\n\nG1 X1 F100\n")
        # the power-up banner is only seen if it reached the pty after pyserial's open
        # flushed the input, so read until four replies (not the banner) have come
        replies, deadline = [], time.monotonic() + 10.0
        while sum(r != banner for r in replies) < 4 and time.monotonic() < deadline:
            line = port.readline().strip()
            if line:
                replies.append(line)
        assert replies in ([banner] + expected, expected), replies
    finally:
        port.close()
        sim.stop()


# ----------------------------------------------------------------------------- faults
def test_dropped_ok_is_reported_not_retried_even_after_reconnect():
    cfg = fast_config()
    sim = SimulatedController(cfg, speedup=SPEEDUP)
    port = sim.start()
    robot = GrblHalRobot(cfg, port)
    robot.connect()
    try:
        sim.drop_output("^ok$")
        robot.move(AxisPositions(guidewire_insertion_mm=1.0), "m1")
        with pytest.raises(RobotError, match=r"no ok for move 'm1'"):
            robot.wait_idle(10)
        assert_held(robot, sim)
        robot.close()
        robot.connect()  # same driver object: the fault and the sent-move record survive
        with pytest.raises(MotionRefused, match="robot held: no ok for move 'm1'"):
            robot.move(AxisPositions(guidewire_insertion_mm=1.0), "m3")
        assert "m1" in robot.unconfirmed
        robot.recover()
        with pytest.raises(MotionRefused, match="already sent once"):
            robot.move(AxisPositions(guidewire_insertion_mm=1.0), "m1")
        robot.move(AxisPositions(guidewire_insertion_mm=2.0), "m2")
        assert robot.wait_idle(10).positions.guidewire_insertion_mm == 2.0
        assert_no_motion_sent_twice(sim)
    finally:
        robot.close()
        sim.stop()


def test_corrupted_ok_holds_with_garbled_reply_error(rig):
    robot, sim = rig
    sim.corrupt_output("^ok$")
    robot.move(AxisPositions(guidewire_insertion_mm=1.0), "m1")
    with pytest.raises(RobotError, match="garbled reply '#ok'"):
        robot.wait_idle(10)
    assert_held(robot, sim)


def test_corrupted_status_reports_are_tolerated(rig):
    robot, sim = rig
    sim.corrupt_output("^<", count=3)
    robot.move(AxisPositions(guidewire_insertion_mm=1.0), "m1")
    assert robot.wait_idle(10).positions.guidewire_insertion_mm == 1.0
    assert robot.garbled_status == 3 and not robot.held


def test_dropped_byte_in_a_move_is_caught_as_unexpected_position(rig):
    robot, sim = rig
    sim.drop_input_byte("G1", after="X")  # X5.000 arrives as X.000
    robot.move(AxisPositions(guidewire_insertion_mm=5.0), "m1")
    with pytest.raises(RobotError, match="unexpected position: guidewire_insertion_mm is 0.000"):
        robot.wait_idle(10)
    assert_held(robot, sim)


def test_a_few_missed_status_replies_are_tolerated(rig):
    robot, sim = rig
    sim.miss_status(5)
    robot.move(AxisPositions(guidewire_insertion_mm=1.0), "m1")
    assert robot.wait_idle(10).positions.guidewire_insertion_mm == 1.0
    assert not robot.held


def test_no_status_replies_at_all_holds_with_stale_status_error(slow_rig):
    robot, sim = slow_rig
    start_long_move(robot, sim)
    sim.miss_status(10**9)
    with pytest.raises(RobotError, match="no status report for"):
        robot.wait_idle(10)
    assert_held(robot, sim)


def test_controller_stall_mid_move_holds(slow_rig):
    robot, sim = slow_rig
    start_long_move(robot, sim)
    sim.stall(None)
    with pytest.raises(RobotError, match="no status report for .* stalled"):
        robot.wait_idle(10)
    assert_held(robot, sim, hold_delivered=False)  # frozen: the '!' waits in its input
    assert sim.wait_for(lambda s: b"!" in bytes(s._stall_buf), 5)


def test_disconnect_mid_move_holds_and_reports_lost_link(slow_rig):
    robot, sim = slow_rig
    start_long_move(robot, sim)
    sim.disconnect()
    with pytest.raises(RobotError, match="lost link|no status report"):
        robot.wait_idle(10)
    assert_held(robot, sim, hold_delivered=False)  # the cable is gone: nothing reaches it
    assert motion_lines(sim) == [motion_lines(sim)[0]]


def test_alarm_mid_move_holds_and_recover_unlocks(slow_rig):
    robot, sim = slow_rig
    start_long_move(robot, sim)
    sim.raise_alarm(1)
    with pytest.raises(RobotError, match=r"ALARM:1 \(hard limit"):
        robot.wait_idle(10)
    assert_held(robot, sim)
    assert any(e.kind == "message" and "Reset to continue" in e.message for e in robot.events())
    st = robot.recover()
    assert st.state == "Idle" and not robot.held
    robot.move(AxisPositions(guidewire_insertion_mm=1.0), "after-recover")
    assert robot.wait_idle(10).positions.guidewire_insertion_mm == 1.0


def test_controller_reset_mid_move_holds_and_says_reset(slow_rig):
    robot, sim = slow_rig
    start_long_move(robot, sim)
    sim.controller_reset()
    with pytest.raises(RobotError, match="reset"):
        robot.wait_idle(10)
    assert_held(robot, sim)


def test_controller_reset_while_idle_is_an_unexpected_reset_fault(rig):
    robot, sim = rig
    sim.controller_reset()
    assert sim.wait_for(lambda s: robot.held, 5)
    assert "reset unexpectedly" in robot.fault
    assert_held(robot, sim)


def test_soft_limit_on_the_controller_raises_alarm_and_holds():
    robot, sim = make_rig(limits={"guidewire_insertion_mm": (0.0, 4.0)})
    robot.connect()
    try:
        assert any("$130=4" in w for w in robot.warnings)
        robot.move(AxisPositions(guidewire_insertion_mm=10.0), "past-limit")
        with pytest.raises(RobotError, match=r"ALARM:2 \(soft limit"):
            robot.wait_idle(10)
        assert_held(robot, sim)
    finally:
        robot.close()


def test_move_refused_by_the_controller_is_reported_with_its_error(rig):
    robot, sim = rig
    robot.jog(AxisPositions(catheter_insertion_mm=20.0), feed=5.0)  # 4.8 s real: still jogging
    assert sim.wait_state("Jog", 5)
    robot.move(AxisPositions(guidewire_insertion_mm=1.0), "during-jog")
    with pytest.raises(RobotError, match=r"refused move 'during-jog'.*error:9"):
        robot.wait_idle(10)
    assert "during-jog" in robot.refused
    assert_held(robot, sim)


def test_ctrl_c_during_wait_holds_the_robot_before_the_interrupt_propagates():
    robot, sim = make_rig(speedup=1.0)  # a 2.5 s move: the interrupt lands mid-move
    # started in the background by a shell, Python inherits SIGINT ignored and
    # interrupt_main() then does nothing: install the handler Ctrl-C has in a terminal
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        robot.connect()
        start_long_move(robot, sim)
        threading.Timer(0.05, _thread.interrupt_main).start()
        with pytest.raises(KeyboardInterrupt):
            robot.wait_idle(10)
        assert "Ctrl-C" in robot.fault
        assert sim.wait_state("Hold", 5)
        assert sim.machine_positions() != FAR
        assert_held(robot, sim)
    finally:
        robot.close()
        signal.signal(signal.SIGINT, previous)


# ----------------------------------------------------------------------------- connect refusals
def test_connect_refuses_a_controller_missing_an_axis():
    robot, sim = make_rig(axes="XYZ")
    with pytest.raises(RobotError, match=r"guidewire_rotation_deg \(A\), catheter_rotation_deg \(B\)"):
        robot.connect()
    sim.stop()


def test_connect_warns_on_settings_mismatch_and_refuses_inches():
    robot, sim = make_rig(settings={100: 123.0})
    robot.connect()
    assert any("$100=123" in w for w in robot.warnings)
    robot.close()
    robot, sim = make_rig(settings={13: 1})
    with pytest.raises(RobotError, match=r"\$13=1"):
        robot.connect()
    sim.stop()


def test_connect_to_a_silent_port_says_no_banner():
    cfg = fast_config(connect_s=0.3)
    import os
    master, slave = os.openpty()
    try:
        with pytest.raises(RobotError, match="no GRBL/grblHAL banner"):
            GrblHalRobot(cfg, os.ttyname(slave)).connect()
    finally:
        os.close(master)
        os.close(slave)


# ----------------------------------------------------------------------------- open_robot
def test_open_robot_none_reports_status_and_refuses_motion():
    robot = open_robot("none")
    assert isinstance(robot, NullRobot)
    with robot:
        assert robot.status().state == "Offline"
        with pytest.raises(MotionRefused, match="refuses move"):
            robot.move(AxisPositions(guidewire_insertion_mm=1), "x")


def test_open_robot_sim_is_the_serial_driver_on_a_pty_with_machine_positions():
    robot = open_robot("sim", speedup=SPEEDUP)
    assert isinstance(robot, GrblHalRobot) and robot.port.startswith("/dev/")
    with robot:
        robot.move(AxisPositions(catheter_rotation_deg=15.0), "r")
        robot.wait_idle(10)
        assert robot.machine_positions().catheter_rotation_deg == 15.0


def test_position_drift_while_idle_holds(rig):
    robot, sim = rig
    robot.move(AxisPositions(guidewire_insertion_mm=1.0), "m1")
    robot.wait_idle(10)
    with sim._lock:  # something else moved the motor (lost steps, a hand on the stage)
        sim._pos[0] = 3.0
        sim._plan_pos = list(sim._pos)
    assert sim.wait_for(lambda s: robot.held, 5)
    assert "unexpected position while idle: guidewire_insertion_mm is 3.000" in robot.fault
    assert_held(robot, sim)


def test_recover_after_a_lost_link_says_to_reconnect(rig):
    robot, sim = rig
    sim.disconnect()
    assert sim.wait_for(lambda s: robot.held, 5)
    with pytest.raises(RobotError, match="link .* is down; close\\(\\) and connect\\(\\) again"):
        robot.recover()
