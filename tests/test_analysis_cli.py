"""`navigator analyze` through typer: JSON, table, figures, and clear errors."""

import json

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from navigator.analysis.cli import register
from navigator.errors import InputError

from test_analysis_tracking_error import _nodes, _write  # synthetic recordings


def _app():
    app, bench = typer.Typer(), typer.Typer()
    register(app, bench)

    @app.callback()
    def _root() -> None:  # keep "analyze" a subcommand even when it is the only one
        pass

    return app


def test_analyze_json_reports_the_known_errors_and_writes_the_figure(tmp_path):
    _write(tmp_path / "rec", _nodes(5), [0.0, 0.1, 0.2, 0.3, 0.4])
    out = tmp_path / "out"
    res = CliRunner().invoke(_app(), ["analyze", str(tmp_path / "rec"), "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output)
    te = summary["recordings"][0]["tracking_error_mm"]
    assert te["max"] == pytest.approx(0.4) and te["n"] == 4
    assert summary["pooled"]["tracking_error_mm"]["mean"] == pytest.approx(0.25)
    assert (out / "tracking_error.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "rec_overlay.png").exists()
    assert json.loads((out / "analysis.json").read_text()) == summary


def test_analyze_table_pools_several_recordings(tmp_path):
    _write(tmp_path / "a", _nodes(3), [0, 0.1, 0.2])
    _write(tmp_path / "b", _nodes(3), [0, 0.3, 0.9])
    res = CliRunner().invoke(_app(), ["analyze", str(tmp_path / "a"), str(tmp_path / "b"),
                                      "--out", str(tmp_path / "o")])
    assert res.exit_code == 0, res.output
    assert "pooled" in res.output and "0.900" in res.output
    assert (tmp_path / "o" / "tracking_error.png").exists()


def test_analyze_on_a_folder_that_is_not_a_recording_raises_an_input_error(tmp_path):
    res = CliRunner().invoke(_app(), ["analyze", str(tmp_path), "--out", str(tmp_path / "o")])
    assert res.exit_code != 0
    assert isinstance(res.exception, InputError)
    assert "session.json" in str(res.exception)


def test_analyze_default_output_goes_inside_a_single_recording(tmp_path):
    _write(tmp_path / "rec", _nodes(3), [0, 0.1, 0.1])
    res = CliRunner().invoke(_app(), ["analyze", str(tmp_path / "rec")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "rec" / "analysis" / "analysis.json").exists()
    d = json.loads((tmp_path / "rec" / "analysis" / "analysis.json").read_text())
    assert np.isclose(d["pooled"]["tracking_error_mm"]["max"], 0.1)


def test_bench_logging_smoke_prints_every_configuration_at_a_tiny_size():
    app, bench = typer.Typer(), typer.Typer()
    register(app, bench)
    app.add_typer(bench, name="bench")

    @app.callback()
    def _root() -> None:
        pass

    res = CliRunner().invoke(app, ["bench", "logging", "--frames", "2", "--size", "64", "--json"])
    assert res.exit_code == 0, res.output
    rows = json.loads(res.output)["rows"]
    names = [r["what"] for r in rows]
    assert any("default" in n and "rerun" in n for n in names)
    assert any("in-line" in n for n in names) and any("background" in n for n in names)
    assert all(r["mean_ms"] >= 0 and r["file_MB_per_frame"] > 0 for r in rows)
