"""Slicer Markups JSON: round trips, coordinate systems, label vocabulary."""

import json

import numpy as np
import pytest

from navigator.anatomy.model import LABELS
from navigator.anatomy.slicer import match_label, read_curve, read_markups, write_markups
from navigator.errors import InputError


def _doc(points, system="LPS", kind="Fiducial", name=None):
    m = {"type": kind, "coordinateSystem": system, "coordinateUnits": "mm",
         "controlPoints": [{"id": str(i), "label": lab, "position": list(p),
                            "positionStatus": "defined"} for i, (lab, p) in enumerate(points)]}
    if name:
        m["name"] = name
    return {"@schema": "x", "markups": [m]}


def test_write_then_read_keeps_labels_order_and_lps_positions(tmp_path):
    marks = {"LCCA": np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]]), "descending_aorta": np.array([[-7.0, 8.0, -9.0]])}
    p = write_markups(marks, tmp_path / "a.mrk.json")
    doc = json.loads(p.read_text())
    assert doc["markups"][0]["coordinateSystem"] == "LPS"
    back = read_markups(p)
    assert set(back) == set(marks)
    for k in marks:
        np.testing.assert_array_equal(back[k], marks[k])


def test_ras_markups_are_converted_to_lps_by_negating_x_and_y(tmp_path):
    p = tmp_path / "ras.mrk.json"
    p.write_text(json.dumps(_doc([("LCCA", (1.0, 2.0, 3.0))], system="RAS")))
    np.testing.assert_array_equal(read_markups(p)["LCCA"], [[-1.0, -2.0, 3.0]])
    # and the LPS file we write from it reads back identically
    q = write_markups(read_markups(p), tmp_path / "lps.mrk.json")
    np.testing.assert_array_equal(read_markups(q)["LCCA"], [[-1.0, -2.0, 3.0]])


def test_labels_match_case_insensitively_with_slicer_counter_suffixes(tmp_path):
    p = tmp_path / "s.mrk.json"
    p.write_text(json.dumps(_doc([("lsa-1", (0, 0, 0)), ("LSA_2", (0, 0, 1)), ("Lsa 3", (0, 0, 2)),
                                  ("rcca", (1, 1, 1))])))
    m = read_markups(p)
    np.testing.assert_array_equal(m["LSA"][:, 2], [0, 1, 2])
    assert set(m) == {"LSA", "RCCA"}
    assert match_label("Vertebral-12") == "vertebral" and match_label("LSAX") is None


def test_curve_markup_named_with_a_label_gives_its_points_that_label(tmp_path):
    p = tmp_path / "c.mrk.json"
    p.write_text(json.dumps(_doc([("C-1", (0, 0, 0)), ("C-2", (0, 0, 5))], kind="Curve", name="BCA")))
    assert read_markups(p)["BCA"].shape == (2, 3)


def test_unknown_label_error_names_file_index_label_and_vocabulary(tmp_path):
    p = tmp_path / "bad.mrk.json"
    p.write_text(json.dumps(_doc([("LCCA", (0, 0, 0)), ("aneurysm", (1, 1, 1))])))
    with pytest.raises(InputError) as e:
        read_markups(p)
    msg = str(e.value)
    assert "bad.mrk.json" in msg and "control point 1" in msg and "'aneurysm'" in msg
    assert all(lab in msg for lab in LABELS)


@pytest.mark.parametrize("text, words", [("", "empty"), ("{not json", "not valid JSON"),
                                         ('{"a": 1}', "no 'markups'")])
def test_broken_annotation_files_get_clear_errors(tmp_path, text, words):
    p = tmp_path / "x.mrk.json"
    p.write_text(text)
    with pytest.raises(InputError, match=words):
        read_markups(p)


def test_non_mm_units_and_unknown_coordinate_system_are_refused(tmp_path):
    d = _doc([("LCCA", (0, 0, 0))])
    d["markups"][0]["coordinateUnits"] = "um"
    (tmp_path / "u.mrk.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match="coordinateUnits"):
        read_markups(tmp_path / "u.mrk.json")
    (tmp_path / "s.mrk.json").write_text(json.dumps(_doc([("LCCA", (0, 0, 0))], system="IJK")))
    with pytest.raises(InputError, match="coordinateSystem"):
        read_markups(tmp_path / "s.mrk.json")


def test_read_curve_returns_points_and_per_point_radius(tmp_path):
    d = _doc([("C-1", (0, 0, 0)), ("C-2", (0, 0, 5))], kind="Curve")
    d["markups"][0]["measurements"] = [{"name": "Radius", "controlPointValues": [2.0, 1.5]}]
    (tmp_path / "Centerline curve (9).mrk.json").write_text(json.dumps(d))
    P, R, name = read_curve(tmp_path / "Centerline curve (9).mrk.json")
    assert P.shape == (2, 3) and list(R) == [2.0, 1.5] and name == "Centerline curve (9)"
