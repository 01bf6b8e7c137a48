"""`navigator plan`, `navigator tools check` and a tiny `navigator bench planner`."""

import json

import pytest

from navigator.cli import main
from navigator.planning.plan import AXES, Plan


def run(capsys, *argv):
    code = 0
    try:
        main(list(argv))
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_plan_command_writes_plan_json_with_contract_keys_and_a_recording(tmp_path, capsys):
    pj, rrd = tmp_path / "plan.json", tmp_path / "plan.rrd"
    code, out, _err = run(capsys, "plan", "bovine", "--target", "rcca", "--seed", "1",
                          "-o", str(pj), "--rrd", str(rrd), "--json")
    assert code == 0
    summary = json.loads(out)
    assert summary["success"] and summary["target"] == "RCCA" and summary["catheter"]
    d = json.loads(pj.read_text())
    for key in ("anatomy", "target", "success", "iterations", "time_s", "tree_size",
                "catheter", "nodes", "steps"):
        assert key in d
    assert set(d["nodes"][0]) >= {"point", "normal", "face", "primitive"}
    assert d["nodes"][0]["primitive"] == "start"
    s0 = d["steps"][0]
    assert set(s0) >= {"index", "primitive", "absolute", "relative"}
    assert set(s0["absolute"]) == set(AXES) == set(s0["relative"])
    assert Plan.from_json(pj).nodes[-1].face == d["nodes"][-1]["face"]
    assert rrd.stat().st_size > 1000


def test_plan_command_exits_non_zero_with_the_reason_when_no_path_is_found(capsys):
    code, out, err = run(capsys, "plan", "classic", "--target", "lcca", "--max-iterations", "3")
    assert code == 1
    assert "FAILED" in out and "no path" in err and "iterations" in err


def test_plan_command_rejects_an_unknown_catheter_with_exit_2(capsys):
    code, _out, err = run(capsys, "plan", "classic", "--target", "lcca", "--catheter", "nope")
    assert code == 2 and "no catheter 'nope'" in err


def test_tools_check_reports_the_bound_for_every_catheter_on_the_route(capsys):
    code, out, _ = run(capsys, "tools", "check", "classic", "--target", "rcca", "--json")
    assert code == 0
    r = json.loads(out)
    assert [b["branch"] for b in r["branches"]] == ["BCA", "RCCA"]
    assert r["chosen"] and len(r["checks"]) == 2 * len({c["catheter"] for c in r["checks"]})
    for c in r["checks"]:
        assert c["fails"] == (c["radius_mm"] < c["deviation_mm"])


def test_bench_planner_smoke_writes_csv_plot_and_summary(tmp_path, capsys):
    code, out, _ = run(capsys, "bench", "planner", "--trials", "2", "--iterations", "4000",
                       "--anatomies", "classic", "--targets", "lcca,rcca", "--jobs", "1",
                       "--reference-trials", "1", "--fixed-iterations", "500", "--out", str(tmp_path),
                       "--json")
    assert code == 0
    s = json.loads(out)
    for f in ("planner_trials.csv", "planner_success.png", "planner_summary.json"):
        assert (tmp_path / f).stat().st_size > 100
    pair = s["pairs"]["classic/LCCA"]
    assert pair["trials"] == 2 and 0 <= pair["success_rate"] <= 1
    assert pair["mean_us_per_iteration_fast"] > 0
    assert pair["mean_us_per_iteration_reference"] > 0 and pair["reference_same_result"]
    fb = s["fixed_budget"]["classic"]
    assert fb["same_tree"] and fb["us_per_iteration_reference"] > 0 and fb["tree_size"] > 1
    rows = (tmp_path / "planner_trials.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2 + 2 * 1   # header, fast trials, reference trials


def test_wilson_interval_brackets_the_rate():
    import numpy as np

    from navigator.planning.bench import success_curve, wilson

    lo, hi = wilson(np.array([0, 50, 100]), 100)
    assert lo[0] == 0 and hi[0] == pytest.approx(0.037, abs=0.001)
    assert lo[1] < 0.5 < hi[1] and hi[2] == 1 and lo[2] == pytest.approx(0.963, abs=0.001)
    assert list(success_curve([5, 10, 99], [1, 1, 0], np.array([0, 5, 9, 10, 100]))) == [0, 1, 1, 2, 2]


def test_a_usage_error_prints_clicks_message_and_exits_2(capsys):
    code, _out, err = run(capsys, "plan", "bovine", "--no-such-option")
    assert code == 2 and "No such option" in err
