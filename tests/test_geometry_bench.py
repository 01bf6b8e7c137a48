"""`navigator bench geometry` runs end to end through the CLI at a tiny size."""

import json

from typer.testing import CliRunner

from navigator.cli import build_app
from navigator.geometry.bench import QUERIES


def test_bench_geometry_cli_prints_both_backends_and_ratio_as_json():
    result = CliRunner().invoke(build_app(), ["bench", "geometry", "--faces", "500",
                                              "--queries", "200", "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    (mesh,) = out["meshes"]
    assert mesh["faces"] > 0 and mesh["mesh"] and mesh["build_s"] > 0
    assert [r["query"] for r in mesh["rows"]] == list(QUERIES)
    for r in mesh["rows"]:
        assert r["fast_us"] > 0 and r["reference_us"] > 0
        assert abs(r["ratio"] - r["reference_us"] / r["fast_us"]) < 1e-9


def test_bench_geometry_cli_prints_a_table():
    result = CliRunner().invoke(build_app(), ["bench", "geometry", "--faces", "300",
                                              "--queries", "50"])
    assert result.exit_code == 0, result.output
    for name in QUERIES:
        assert name in result.output
    assert "ref/fast" in result.output and "faces" in result.output


def test_bench_geometry_cli_rejects_bad_face_list():
    result = CliRunner().invoke(build_app(), ["bench", "geometry", "--faces", "1k"])
    assert result.exit_code != 0
    assert "--faces" in str(result.exception) or "--faces" in result.output
