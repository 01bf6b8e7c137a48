"""`navigator bench twin` runs at a tiny size and reports both parameter sets."""

import json

import typer
from typer.testing import CliRunner

from navigator.twin.cli import register


def _app():
    app, bench = typer.Typer(), typer.Typer()
    register(app, bench)
    app.add_typer(bench, name="bench")
    return app


def test_bench_twin_reports_both_sets_at_a_tiny_size():
    r = CliRunner().invoke(_app(), ["bench", "twin", "--anatomy", "tube", "--steps", "3",
                                    "--step-mm", "4", "--faces", "400", "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output)
    assert set(res) == {"perfect", "realistic"}
    for v in res.values():
        assert v["updates"] == 3 and v["max_ms"] >= v["median_ms"] > 0
    # slip: the realistic tip is behind the perfect one after the same commands
    assert res["realistic"]["tip_mm"][2] < res["perfect"]["tip_mm"][2]


def test_bench_twin_rejects_unknown_anatomy():
    r = CliRunner().invoke(_app(), ["bench", "twin", "--anatomy", "liver"])
    assert r.exit_code != 0 and "choose one of" in str(r.exception)
