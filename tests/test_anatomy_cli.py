"""`navigator anatomy build|check` through the root app: exit codes and messages."""

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from navigator.anatomy import load, save, shapes
from navigator.anatomy.model import Anatomy
from navigator.anatomy.slicer import landmarks_from_centerlines, write_markups
from navigator.cli import build_app

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "stEVE_bench-dualdevicenav"
REAL = DATA / "vessel_architecture_collision.obj"
MESSY = DATA / "mechanical_thrombectomy_collision_FIX_REMESH.obj"


@pytest.fixture(scope="module")
def app():
    return build_app()


def run(app, *args):
    return CliRunner().invoke(app, ["anatomy", *map(str, args)])


@pytest.mark.parametrize("kind, suffix", [("classic", ".stl"), ("bovine", ".obj"), ("vertebral", ".ply")])
def test_build_writes_mesh_and_annotations_that_check_accepts(app, tmp_path, kind, suffix):
    out = tmp_path / f"{kind}{suffix}"
    r = run(app, "build", kind, "--faces", 1000, "-o", out)
    assert r.exit_code == 0, r.output
    assert out.exists() and (tmp_path / f"{kind}.mrk.json").exists()
    assert f"wrote {out}" in r.output
    r = run(app, "check", out)
    assert r.exit_code == 0, r.output
    assert "watertight  yes" in r.output and "LCCA" in r.output and "goal faces" in r.output
    if kind == "vertebral":
        assert "vertebral" in r.output


def test_build_is_deterministic_and_refuses_unknown_phantoms(app, tmp_path):
    a, b = tmp_path / "a.stl", tmp_path / "b.stl"
    assert run(app, "build", "classic", "-o", a).exit_code == 0
    assert run(app, "build", "classic", "-o", b).exit_code == 0
    assert a.read_bytes() == b.read_bytes()
    r = run(app, "build", "aberrant", "-o", tmp_path / "x.stl")
    assert r.exit_code == 2 and "unknown phantom 'aberrant'" in r.output


def test_check_real_mesh_with_centerline_landmarks_is_usable_and_reports_the_flip(app, tmp_path):
    ann = write_markups(landmarks_from_centerlines(DATA / "Centrelines_comb"), tmp_path / "s.mrk.json")
    r = run(app, "check", REAL, "--annotations", ann)
    assert r.exit_code == 0, r.output
    assert "faces       3584" in r.output and "flipped_normals" in r.output
    assert "components  1" in r.output


def test_check_real_mesh_without_annotations_is_not_usable(app):
    r = run(app, "check", REAL)
    assert r.exit_code == 1
    assert "no_annotations" in r.output and "not usable by the planner" in r.output


def test_check_messy_mesh_lists_every_problem_as_json(app):
    r = run(app, "check", MESSY, "--json")
    assert r.exit_code == 1
    d = json.loads(r.stdout)
    assert not d["usable"]
    assert {f["code"] for f in d["findings"] if f["severity"] == "error"} >= {
        "components", "non_manifold_edges", "open_ends", "degenerate_faces", "no_annotations"}
    assert d["mesh"]["components"] == [14791, 1, 1, 1, 1, 1]
    assert d["mesh"]["non_manifold_edges"] == 7


def test_check_repairs_and_writes_the_repaired_mesh(app, tmp_path):
    tube = shapes.straight_tube(length_mm=60, radius_mm=5, faces=800)
    debris = Anatomy(tube.vertices[:3] + 100.0, [[0, 1, 2]])
    wall = Anatomy(list(tube.vertices) + list(debris.vertices),
                   list(tube.faces[tube.wall_faces]) + [[len(tube.vertices) + i for i in (0, 1, 2)]],
                   tube.landmarks)
    src = save(wall, tmp_path / "broken.obj")[0]
    r = run(app, "check", src)
    assert r.exit_code == 1 and "--keep-largest" in r.output and "--cap" in r.output
    out = tmp_path / "fixed.ply"
    r = run(app, "check", src, "--keep-largest", "--cap", "-o", out)
    assert r.exit_code == 0, r.output
    assert "kept_largest" in r.output and "capped" in r.output and f"wrote {out}" in r.output
    fixed = load(str(out))
    assert fixed.cap_faces.sum() > 0 and fixed.signed_volume > 0


def test_check_unreadable_and_metre_meshes_exit_with_a_clear_message(app, tmp_path):
    r = run(app, "check", tmp_path / "nothing.stl")
    assert r.exit_code == 2 and "nothing.stl: no such file" in r.output
    tube = shapes.straight_tube(length_mm=60, radius_mm=5, faces=800)
    p = save(Anatomy(tube.vertices / 1000, tube.faces), tmp_path / "m.stl")[0]
    r = run(app, "check", p)
    assert r.exit_code == 1 and "--units m" in r.output
    r = run(app, "check", p, "--units", "m", "--annotations",
            write_markups(tube.landmarks, tmp_path / "mm.mrk.json"))
    assert r.exit_code == 0, r.output


def test_centerlines_command_writes_landmarks_the_real_mesh_accepts(app, tmp_path):
    out = tmp_path / "steve.mrk.json"
    r = run(app, "centerlines", DATA / "Centrelines_comb", "-o", out)
    assert r.exit_code == 0, r.output
    assert "LCCA" in r.output and out.exists()
    assert set(load(str(REAL), annotations=str(out)).landmarks) >= {"LCCA", "RCCA", "vertebral"}
