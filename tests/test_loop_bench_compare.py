"""`bench compare` and the paired comparison `bench loop` prints between its modes."""

import json

import pytest
from typer.testing import CliRunner

from navigator.cli import build_app
from navigator.errors import InputError
from navigator.loop_bench import paired_comparison, print_table


def rows(successes, errors=None, mode="closed", commands=100):
    """Bench rows of classic LCCA seeds 0.. with the given outcomes."""
    errors = errors or [2.0] * len(successes)
    return [{"anatomy": "classic", "target": "LCCA", "seed": s, "mode": mode,
             "true_success": ok, "stop": "goal" if ok else "steps_exhausted",
             "commands": commands, "tracking_error_mm_mean": e}
            for s, (ok, e) in enumerate(zip(successes, errors))]


def test_lost_runs_and_mcnemars_exact_p():
    a = rows([True] * 10)
    b = rows([True] * 5 + [False] * 5)
    c = paired_comparison(a, b)
    assert (c["pairs"], c["success_a"], c["success_b"]) == (10, 10, 5)
    assert c["gained"] == [] and c["lost"] == [f"classic LCCA {s}" for s in range(5, 10)]
    assert c["p_success"] == pytest.approx(2 * 0.5 ** 5)  # 0 of 5 discordant pairs gained
    assert c["runs_changed"] == 5 and c["tracking_pairs"] == 5


def test_one_gained_one_lost_is_no_evidence_and_identical_runs_change_nothing():
    c = paired_comparison(rows([True, False, True]), rows([False, True, True]))
    assert c["gained"] == ["classic LCCA 1"] and c["lost"] == ["classic LCCA 0"]
    assert c["p_success"] == pytest.approx(1.0)
    same = paired_comparison(rows([True, False]), rows([True, False]))
    assert same["runs_changed"] == 0 and same["p_success"] == 1.0
    assert same["tracking_error_mm_change"] == 0.0 and same["p_tracking_error"] == 1.0


def test_the_tracking_error_change_is_paired_over_runs_both_reach():
    a = rows([True] * 6, errors=[3.0, 4.0, 5.0, 6.0, 7.0, 8.0])
    b = rows([True] * 5 + [False], errors=[2.0, 3.5, 4.0, 5.5, 6.0, 1.0])
    c = paired_comparison(a, b)
    assert c["tracking_pairs"] == 5
    assert c["tracking_error_mm_change"] == pytest.approx(-0.8)
    assert c["p_tracking_error"] == pytest.approx(0.0625)  # 5 of 5 lower: exact, two-sided


def test_runs_pair_by_mode_only_when_asked():
    a, b = rows([True], mode="closed"), rows([False], mode="closed-no-align")
    assert paired_comparison(a, b)["lost"] == ["classic LCCA 0"]
    with pytest.raises(InputError, match="no run is in both"):
        paired_comparison(a, b, by_mode=True)


def test_bench_loop_prints_each_mode_against_the_first(capsys):
    a, b = rows([True, True]), rows([True, False], mode="open-paper")
    print_table({"rows": a + b, "modes": {"closed": {"runs": 2}, "open-paper": {"runs": 2}}})
    out = capsys.readouterr().out
    assert "closed vs open-paper: 2 paired runs" in out and "1 lost; McNemar" in out


def test_bench_compare_command(tmp_path):
    before, after = tmp_path / "before.json", tmp_path / "after.json"
    before.write_text(json.dumps({"rows": rows([True, True, False])}))
    after.write_text(json.dumps({"rows": rows([True, False, True])}))
    res = CliRunner().invoke(build_app(), ["bench", "compare", str(before), str(after), "--json"])
    assert res.exit_code == 0, res.output
    c = json.loads(res.output)
    assert c["gained"] == ["classic LCCA 2 closed"] and c["lost"] == ["classic LCCA 1 closed"]
    res = CliRunner().invoke(build_app(), ["bench", "compare", str(before), str(after)])
    assert "before.json vs after.json: 3 paired runs" in res.output


@pytest.mark.parametrize("text, message", [
    (None, "no such file"),
    ("not json", "not a `navigator bench loop --json` result"),
    ('{"rows": [{"seed": 1}]}', "without its anatomy"),
])
def test_bench_compare_refuses_what_is_not_a_bench_result(tmp_path, text, message):
    bad, good = tmp_path / "bad.json", tmp_path / "good.json"
    good.write_text(json.dumps({"rows": rows([True])}))
    if text is not None:
        bad.write_text(text)
    res = CliRunner().invoke(build_app(), ["bench", "compare", str(bad), str(good)])
    assert res.exit_code != 0
    assert isinstance(res.exception, InputError) and message in str(res.exception)
