"""Putting a mesh in LPS by its landmarks (`navigator.anatomy.orient`, `anatomy orient`)."""

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from navigator.anatomy import load
from navigator.anatomy.model import Anatomy
from navigator.anatomy.orient import (_proper_axis_rotations, describe, lps_rotation,
                                      oriented)
from navigator.anatomy.slicer import landmarks_from_centerlines, write_markups
from navigator.cli import build_app
from navigator.errors import InputError

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "stEVE_bench-dualdevicenav"


@pytest.fixture(scope="module")
def classic():
    return load("classic")


def test_the_phantoms_are_in_lps_already(classic):
    for anatomy in (classic, load("bovine"), load("vertebral")):
        np.testing.assert_array_equal(lps_rotation(anatomy), np.eye(3))


def test_any_relabelling_of_the_axes_is_undone(classic):
    rotations = _proper_axis_rotations()
    assert len(rotations) == 24
    for q in rotations:
        turned = oriented(classic, q)
        assert turned.signed_volume == pytest.approx(classic.signed_volume)  # still outward
        back = oriented(turned, lps_rotation(turned))
        np.testing.assert_allclose(back.vertices, classic.vertices, atol=1e-9)
        np.testing.assert_allclose(back.landmarks["LCCA"], classic.landmarks["LCCA"], atol=1e-9)


def test_orienting_needs_the_aorta_and_both_carotids(classic):
    marks = {k: v for k, v in classic.landmarks.items() if k != "RCCA"}
    bare = Anatomy(classic.vertices, classic.faces, marks, classic.cap_faces, "bare")
    with pytest.raises(InputError, match="RCCA"):
        lps_rotation(bare)


@pytest.fixture(scope="module")
def steve(tmp_path_factory):
    d = tmp_path_factory.mktemp("steve")
    mesh = d / "steve.obj"
    mesh.write_bytes((DATA / "vessel_architecture_collision.obj").read_bytes())
    write_markups(landmarks_from_centerlines(DATA / "Centrelines_comb"), d / "steve.mrk.json")
    return mesh


def test_the_stEVE_mesh_runs_superior_along_minus_x_and_is_put_in_lps(steve, tmp_path):
    """Its raw frame: superior -x, left +y. Imaged as LPS, the twin's LAO 45 deg view looked
    along the neck, and both carotids overlapped in the image."""
    app = build_app()
    r = CliRunner().invoke(app, ["anatomy", "check", str(steve)])
    assert "not_lps" in r.output and "x <- +y, y <- -z, z <- -x" in r.output
    out = tmp_path / "lps" / "steve.obj"
    r = CliRunner().invoke(app, ["anatomy", "orient", str(steve), "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "x <- +y, y <- -z, z <- -x" in r.output and (out.parent / "steve.mrk.json").is_file()
    a = load(str(out))
    m = a.landmarks
    assert m["LCCA"][-1][0] > m["RCCA"][-1][0]  # the left carotid on the patient's left
    assert m["LCCA"][-1][2] > m["descending_aorta"][:, 2].max()  # the neck superior
    assert m["descending_aorta"][0][1] > m["ascending_aorta"][0][1]  # the arch runs back
    assert a.signed_volume > 0
    r = CliRunner().invoke(app, ["anatomy", "check", str(out)])
    assert r.exit_code == 0 and "not_lps" not in r.output
    r = CliRunner().invoke(app, ["anatomy", "orient", str(out), "-o", str(tmp_path / "b.obj")])
    assert "already in LPS" in r.output


def test_describe_names_where_each_axis_comes_from():
    r = np.array([[0.0, 1, 0], [0, 0, -1], [-1, 0, 0]])
    assert describe(r) == "x <- +y, y <- -z, z <- -x"
    assert describe(np.eye(3)) == "x <- +x, y <- +y, z <- +z"
