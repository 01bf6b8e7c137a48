"""Loading meshes: formats, repairs, and every bad input of issue 2 section 4."""

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import trimesh

from navigator.anatomy import inspect, load, save, shapes
from navigator.anatomy.model import Anatomy
from navigator.anatomy.slicer import landmarks_from_centerlines, write_markups
from navigator.errors import InputError

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "stEVE_bench-dualdevicenav"
REAL = DATA / "vessel_architecture_collision.obj"
MESSY = DATA / "mechanical_thrombectomy_collision_FIX_REMESH.obj"


@pytest.fixture(scope="module")
def tube():
    return shapes.straight_tube(length_mm=60, radius_mm=5, faces=800)


def _write_obj(path, V, F):
    lines = [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in V] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in F]
    path.write_text("\n".join(lines) + "\n")
    return path


def _closed_box(scale=20.0):
    b = trimesh.creation.box(extents=(scale, scale, 2 * scale))
    return np.asarray(b.vertices), np.asarray(b.faces)


def _codes(res):
    return {f.code for f in res.findings}


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply"])
def test_save_then_load_round_trips_mesh_caps_and_landmarks(tmp_path, tube, suffix):
    paths = save(tube, tmp_path / f"tube{suffix}")
    assert [p.name for p in paths] == [f"tube{suffix}", "tube.mrk.json"]
    a = load(str(paths[0]))  # annotations found beside the mesh
    assert a.n_faces == tube.n_faces
    np.testing.assert_allclose(a.vertices[a.faces], tube.vertices[tube.faces], atol=1e-4)
    np.testing.assert_array_equal(a.cap_faces, tube.cap_faces)
    assert a.signed_volume > 0
    for k, v in tube.landmarks.items():
        np.testing.assert_allclose(a.landmarks[k], v, atol=1e-9)


def test_save_writes_the_same_bytes_twice(tmp_path, tube):
    a = save(tube, tmp_path / "a.stl")[0].read_bytes()
    b = save(tube, tmp_path / "b.stl")[0].read_bytes()
    assert a == b


def test_explicit_annotations_override_the_file_beside_the_mesh(tmp_path, tube):
    mesh = save(tube, tmp_path / "t.obj")[0]
    other = write_markups({"LCCA": [[0.0, 0.0, 50.0]], "descending_aorta": [[0.0, 0.0, 5.0]]},
                          tmp_path / "other.mrk.json")
    a = load(str(mesh), annotations=str(other))
    np.testing.assert_array_equal(a.landmarks["LCCA"], [[0.0, 0.0, 50.0]])
    assert "start" not in a.landmarks


def test_missing_empty_garbage_and_unsupported_files_raise_input_error_naming_the_file(tmp_path):
    cases = {"missing.stl": None, "empty.stl": b"", "garbage.ply": b"\x00\x01not a mesh at all",
             "mesh.vtk": b"x"}
    for name, data in cases.items():
        p = tmp_path / name
        if data is not None:
            p.write_bytes(data)
        with pytest.raises(InputError) as e:
            load(str(p))
        assert name in str(e.value)


def test_obj_without_triangles_is_reported_empty(tmp_path):
    p = tmp_path / "verts.obj"
    p.write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(InputError, match="verts.obj"):
        load(str(p))


def test_nan_vertices_are_an_error(tmp_path):
    V, F = _closed_box()
    V = V.copy()
    V[3] = np.nan
    with pytest.raises(InputError, match=r"nan.obj: line 4: vertex with NaN"):
        load(str(_write_obj(tmp_path / "nan.obj", V, F)))
    p = tmp_path / "nan.stl"
    p.write_bytes(trimesh.Trimesh(V, F, process=False).export(file_type="stl"))
    with pytest.raises(InputError, match=r"nan.stl: \d+ vertices have NaN"):  # STL: one per corner
        load(str(p))


def test_degenerate_faces_are_an_error_with_their_position(tmp_path):
    V, F = _closed_box()
    V = np.vstack([V, [[50, 50, 50], [51, 50, 50], [52, 50, 50]]])  # a collinear triangle
    F = np.vstack([F, [[8, 9, 10]]])
    res = inspect(str(_write_obj(tmp_path / "deg.obj", V, F)))
    assert "degenerate_faces" in _codes(res)
    msg = next(f.message for f in res.findings if f.code == "degenerate_faces")
    assert "deg.obj" in msg and "1 degenerate" in msg and "(51.0, 50.0, 50.0)" in msg


def test_several_components_are_an_error_and_keep_largest_repairs_it(tmp_path):
    V1, F1 = _closed_box(20)
    V2, F2 = _closed_box(5)
    V = np.vstack([V1, V2 + 100.0])
    F = np.vstack([F1, F2 + len(V1)])
    p = _write_obj(tmp_path / "two.obj", V, F)
    with pytest.raises(InputError, match="2 separate components.*--keep-largest"):
        load(str(p))
    a = load(str(p), keep_largest=True)
    assert a.n_faces == 12 and np.ptp(a.vertices[:, 2]) == pytest.approx(40.0)


def test_open_ends_are_an_error_and_cap_closes_them_with_marked_caps(tmp_path, tube):
    wall = Anatomy(tube.vertices, tube.faces[tube.wall_faces])
    p = save(wall, tmp_path / "open.stl")[0]
    with pytest.raises(InputError, match="2 open ends.*--cap"):
        load(str(p))
    a = load(str(p), cap=True)
    assert np.all(a.face_adjacency >= 0)  # closed
    assert a.cap_faces.sum() > 0 and a.n_faces == a.cap_faces.sum() + wall.n_faces
    assert a.signed_volume > 0
    # the caps sit at the tube ends, normals along the axis
    assert np.allclose(np.abs(a.face_normals[a.cap_faces][:, 2]), 1.0, atol=1e-6)


def test_inward_normals_are_flipped_and_reported(tmp_path, tube, caplog):
    inward = Anatomy(tube.vertices, tube.faces[:, ::-1], cap_faces=tube.cap_faces)
    assert inward.signed_volume < 0
    p = save(inward, tmp_path / "inward.obj")[0]
    with caplog.at_level(logging.WARNING, logger="navigator.anatomy"):
        a = load(str(p))
    assert a.signed_volume > 0
    assert "inward.obj: face normals pointed into the lumen; flipped" in caplog.text


def test_a_mesh_in_metres_asks_for_units_m_and_loads_with_it(tmp_path, tube):
    metres = Anatomy(tube.vertices / 1000.0, tube.faces)
    p = save(metres, tmp_path / "metres.stl")[0]
    (tmp_path / "metres.mrk.json").unlink()
    with pytest.raises(InputError, match="metres.stl.*looks like metres.*--units m"):
        load(str(p))
    a = load(str(p), units="m")
    assert np.ptp(a.vertices[:, 2]) == pytest.approx(60.0, rel=1e-4)
    with pytest.raises(InputError, match="--units"):
        load(str(p), units="cm")


def test_annotation_point_far_from_the_mesh_is_an_error(tmp_path, tube):
    p = save(tube, tmp_path / "t.stl")[0]
    write_markups({"LCCA": [[0.0, 0.0, 55.0]], "descending_aorta": [[40.0, 0.0, 5.0]]},
                  tmp_path / "t.mrk.json")
    with pytest.raises(InputError, match=r"t.mrk.json: descending_aorta point 0 .* 35.0 mm outside"):
        load(str(p))


def test_unknown_label_in_the_annotation_file_is_an_error(tmp_path, tube):
    p = save(tube, tmp_path / "t.stl")[0]
    (tmp_path / "t.mrk.json").write_text(json.dumps({"markups": [{"type": "Fiducial",
        "controlPoints": [{"label": "LICA", "position": [0, 0, 30]}]}]}))
    with pytest.raises(InputError, match="control point 0 .* unknown label 'LICA'"):
        load(str(p))


def test_a_target_with_no_branch_around_it_is_an_error(tmp_path, tube):
    p = save(tube, tmp_path / "t.stl")[0]
    write_markups({"LCCA": [[6.5, 0.0, 30.0]], "descending_aorta": [[0.0, 0.0, 5.0]]},
                  tmp_path / "t.mrk.json")  # 1.5 mm outside the 5 mm tube: beside it, not in it
    with pytest.raises(InputError, match="target LCCA .* has no branch around it"):
        load(str(p))


def test_check_requires_a_target_and_an_access_landmark(tmp_path, tube):
    p = save(tube, tmp_path / "t.obj")[0]
    write_markups({"start": [[0.0, 0.0, 30.0]]}, tmp_path / "t.mrk.json")
    res = inspect(str(p), require_annotations=True)
    assert {"missing_access", "missing_target"} <= _codes(res)
    (tmp_path / "t.mrk.json").unlink()
    assert "no_annotations" in _codes(inspect(str(p), require_annotations=True))


def test_the_real_stEVE_mesh_loads_with_normals_flipped_outward():
    res = inspect(str(REAL))
    assert not res.errors
    assert "flipped_normals" in _codes(res)
    a = res.anatomy
    assert a.n_faces == 3584 and len(a.vertices) == 1786 and a.signed_volume > 0
    assert np.all(a.face_adjacency >= 0)


def test_the_real_stEVE_mesh_takes_landmarks_derived_from_its_centerlines(tmp_path):
    marks = landmarks_from_centerlines(DATA / "Centrelines_comb")
    assert {"ascending_aorta", "descending_aorta", "LCCA", "RCCA", "vertebral", "BCA", "LSA"} <= set(marks)
    write_markups(marks, tmp_path / "steve.mrk.json")
    res = inspect(str(REAL), str(tmp_path / "steve.mrk.json"), require_annotations=True)
    assert not res.errors, [f.message for f in res.errors]
    by = {d["label"]: d for d in res.labels}
    assert all(all(d["inside"]) for d in by.values())
    assert 1.0 < by["LCCA"]["radius_mm"] < 6.0 and by["LCCA"]["goal_faces"] > 0


def test_the_messy_stEVE_mesh_is_diagnosed_precisely():
    res = inspect(str(MESSY))
    m = res.mesh
    assert m.n_faces == 14796 and not m.watertight
    assert m.components == [14791, 1, 1, 1, 1, 1]
    assert m.non_manifold_edges == 7 and m.degenerate_faces == 2
    msgs = {f.code: f.message for f in res.errors}
    assert "6 separate components" in msgs["components"]
    assert "7 non-manifold edges" in msgs["non_manifold_edges"]
    assert "2 of them within the largest component" in msgs["non_manifold_edges"]
    assert "4 open ends" in msgs["open_ends"] and "1 small holes" in msgs["open_ends"]
    big = [e for e in m.open_ends if e["edges"] >= 6]
    assert len(big) == 4 and all(e["centre"][0] > -10 for e in big)  # all at the iliac end
    with pytest.raises(InputError, match="MESH.obj: 6 separate components"):
        load(str(MESSY))


def test_the_messy_stEVE_mesh_after_keep_largest_and_cap_still_reports_its_two_fins():
    res = inspect(str(MESSY), keep_largest=True, cap=True)
    codes = {f.code: f.severity for f in res.findings}
    assert codes["kept_largest"] == "warning" and codes["capped"] == "warning"
    assert [f.code for f in res.errors] == ["non_manifold_edges"]
    assert res.anatomy.cap_faces.sum() == 44  # four iliac ends; the 3-edge hole is filled as wall


def test_inconsistent_winding_is_an_error(tmp_path):
    V, F = _closed_box()
    F = F.copy()
    F[0] = F[0, ::-1]
    res = inspect(str(_write_obj(tmp_path / "wind.obj", V, F)))
    assert "inconsistent_winding" in {f.code for f in res.errors}
