"""`navigator robot ...` end to end against an in-process simulator (--port sim)."""

import json

import pytest

from navigator.cli import main
from navigator.robot.config import DEFAULT_PATH

AX = ("guidewire_insertion_mm", "guidewire_rotation_deg", "catheter_insertion_mm",
      "catheter_rotation_deg")


@pytest.fixture
def fast_cfg(tmp_path):
    p = tmp_path / "robot.toml"
    p.write_text(DEFAULT_PATH.read_text().replace("speedup = 1.0 ", "speedup = 50.0 "))
    return str(p)


def run(argv, capsys):
    code = 0
    try:
        main(argv)
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def plan_file(tmp_path, steps):
    p = tmp_path / "plan.json"
    p.write_text(json.dumps({"anatomy": "classic", "target": "LCCA", "success": True, "steps": [
        {"index": i, "primitive": "glide", "absolute": dict(zip(AX, s)), "relative": {}}
        for i, s in enumerate(steps)]}))
    return p


def test_status_json_prints_state_and_four_positions(capsys, fast_cfg):
    code, out, _ = run(["robot", "status", "--port", "sim", "--config", fast_cfg, "--json"], capsys)
    d = json.loads(out)
    assert code == 0 and d["state"] == "Idle" and set(d["positions"]) == set(AX)


def test_move_returns_idle_at_target(capsys, fast_cfg):
    code, out, _ = run(["robot", "move", "--port", "sim", "--config", fast_cfg,
                        "--guidewire-insertion", "3", "--catheter-rotation", "-20", "--json"], capsys)
    d = json.loads(out)
    assert code == 0 and d["state"] == "Idle"
    assert d["positions"]["guidewire_insertion_mm"] == 3.0
    assert d["positions"]["catheter_rotation_deg"] == -20.0


def test_execute_runs_plan_steps_in_order(capsys, fast_cfg, tmp_path):
    plan = plan_file(tmp_path, [(0, 0, 0, 0), (5, 30, 2, 0), (10, 60, 4, -10)])
    code, out, _ = run(["robot", "execute", str(plan), "--port", "sim", "--config", fast_cfg,
                        "--json"], capsys)
    d = json.loads(out)
    assert code == 0 and d["steps_done"] == [0, 1, 2]
    assert d["final"] == dict(zip(AX, (10.0, 60.0, 4.0, -10.0)))


def test_execute_dry_run_prints_gcode_without_a_robot(capsys, tmp_path):
    plan = plan_file(tmp_path, [(0, 0, 0, 0), (5, 30, 2, 0)])
    code, out, _ = run(["robot", "execute", str(plan), "--dry-run"], capsys)
    lines = out.strip().splitlines()
    assert code == 0 and lines[0].startswith("(step 1: no motion")
    assert lines[1].startswith("N2 G21 G90 G94 G1 X5.000 Y2.000 A30.000 B0.000 F")


def test_execute_splits_a_step_beyond_max_step_into_moves_within_it(capsys, fast_cfg, tmp_path):
    plan = plan_file(tmp_path, [(0, 0, 0, 0), (60, 0, 0, 0)])
    code, out, _ = run(["robot", "execute", str(plan), "--port", "sim", "--config", fast_cfg,
                        "--json"], capsys)
    assert code == 0 and json.loads(out)["final"]["guidewire_insertion_mm"] == 60.0
    code, out, _ = run(["robot", "execute", str(plan), "--dry-run"], capsys)
    xs = [float(w[1:]) for line in out.splitlines() for w in line.split() if w.startswith("X")]
    assert xs == [20.0, 40.0, 60.0]  # max_step 25 mm: three moves of 20 mm


def test_execute_refuses_a_step_beyond_travel_and_names_it(capsys, fast_cfg, tmp_path):
    plan = plan_file(tmp_path, [(0, 0, 0, 0), (10, 0, 0, 0), (1000, 0, 0, 0)])
    code, _, err = run(["robot", "execute", str(plan), "--port", "sim", "--config", fast_cfg],
                       capsys)
    assert code == 2 and "step 2" in err and "travel" in err


def test_bad_plan_is_a_clear_input_error(capsys, tmp_path):
    p = tmp_path / "plan.json"
    absolute = dict.fromkeys(AX, 0.0) | {"guidewire_insertion_mm": "x"}
    p.write_text(json.dumps({"steps": [{"absolute": absolute}]}))
    code, _, err = run(["robot", "execute", str(p), "--dry-run"], capsys)
    assert code == 2 and "steps[0].absolute.guidewire_insertion_mm" in err


def test_port_none_reports_status_but_refuses_to_move(capsys):
    code, out, _ = run(["robot", "status", "--port", "none"], capsys)
    assert code == 0 and "Offline" in out
    code, _, err = run(["robot", "move", "--port", "none", "--guidewire-insertion", "1"], capsys)
    assert code == 2 and "refuses" in err


def test_jog_hold_resume_home_unlock_commands_run(capsys, fast_cfg):
    for argv in (["jog", "--guidewire-rotation", "10"], ["hold"], ["resume"], ["home"],
                 ["unlock"]):
        code, out, err = run(["robot", *argv, "--port", "sim", "--config", fast_cfg], capsys)
        assert code == 0, (argv, err)
        assert "state:" in out
    code, out, _ = run(["robot", "jog", "--catheter-insertion", "2", "--dry-run"], capsys)
    assert out.strip() == "$J=G91 G21 Y2.000 F300.000"


def test_plan_step_missing_an_axis_is_refused(capsys, tmp_path):
    p = tmp_path / "plan.json"
    p.write_text(json.dumps({"steps": [{"absolute": {"guidewire_insertion_mm": 1.0}}]}))
    code, _, err = run(["robot", "execute", str(p), "--dry-run"], capsys)
    assert code == 2 and "lacks guidewire_rotation_deg" in err


def test_bench_robot_smoke_prints_both_streaming_methods(capsys):
    code, out, _ = run(["bench", "robot", "--moves", "20", "--speedup", "1000"], capsys)
    assert code == 0
    assert "character counting" in out and "send-response" in out and "RX overflows 0" in out


def test_ctrl_c_inside_a_cli_command_holds_the_robot_then_aborts():
    from navigator.robot.base import AxisPositions
    from navigator.robot.cli import _run

    seen = []

    def fn(robot):
        # keep the simulator running after _run closes the robot, so that the '!' written
        # just before the close is read by its thread (stopped here at the end instead)
        sim, robot.simulator = robot.simulator, None
        seen.append(sim)
        robot.move(AxisPositions(guidewire_insertion_mm=20.0), "cli-ctrl-c")  # 2.5 s, real time
        assert sim.wait_state("Run", 5)
        raise KeyboardInterrupt

    try:
        with pytest.raises(KeyboardInterrupt):
            _run("sim", str(DEFAULT_PATH), fn)
        assert seen[0].wait_for(lambda s: b"!" in s.received_realtime(), 10)
    finally:
        for sim in seen:
            sim.stop()
