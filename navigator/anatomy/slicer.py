"""3D Slicer Markups JSON (`.mrk.json`, schema markups-schema-v1.0.3) <-> landmarks.

Reading: every markup node in the file (point lists `Fiducial`, `Curve`, `ClosedCurve`,
`Line`, ...) contributes its control points. A point's label is its own `label`, or, when
that is not in the vocabulary, the markup's `name` (a curve named `LSA` whose points Slicer
labelled `LSA-1`, `LSA-2`, ... ). Labels match `model.LABELS` case-insensitively; a trailing
Slicer-style counter (`-N`, `_N` or ` N`, e.g. `LSA-1`, `lcca_2`) is ignored. Points sharing
a label form one polyline in file order. Unknown labels raise `InputError` naming the file,
the control point index and the label. Points with `positionStatus` other than "defined"
are skipped. `coordinateSystem` "RAS" is converted to our LPS world frame (x, y negated);
a missing one is LPS (the schema's default). Units other than mm are refused.

Writing: one `Fiducial` node in LPS, one control point per landmark point, labelled with
the canonical label (several points of a label keep the same label, in order).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from navigator.anatomy.model import LABELS, canonical_label
from navigator.errors import InputError

SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
          "Resources/Schema/markups-schema-v1.0.3.json#")
_SUFFIX = re.compile(r"^(.*?)[-_ ]\d+$")
_RAS_TO_LPS = np.array([-1.0, -1.0, 1.0])


def match_label(label: str) -> str | None:
    """Canonical label for `label`, accepting a Slicer counter suffix (`LSA-1`, `LSA_2`)."""
    known = canonical_label(label)
    if known is None:
        m = _SUFFIX.match(label.strip())
        if m:
            known = canonical_label(m.group(1))
    return known


def _read_json(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: cannot read the annotation file ({err})") from None
    if not text.strip():
        raise InputError(f"{path}: the annotation file is empty")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: not valid JSON (line {err.lineno}, column {err.colno}: "
                         f"{err.msg}); expected 3D Slicer Markups JSON (.mrk.json)") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("markups"), list):
        raise InputError(f"{path}: no 'markups' list; expected 3D Slicer Markups JSON (.mrk.json)")
    return doc


def _markup_points(path: Path, m: dict, mi: int) -> tuple[np.ndarray, list[str], dict]:
    """(N,3) LPS mm positions, their raw labels, and the markup's per-point measurements."""
    system = str(m.get("coordinateSystem", "LPS")).upper()
    if system not in ("LPS", "RAS"):
        raise InputError(f"{path}: markup {mi} has coordinateSystem {system!r}; "
                         "expected 'LPS' or 'RAS'")
    units = str(m.get("coordinateUnits", "mm"))
    if units != "mm":
        raise InputError(f"{path}: markup {mi} has coordinateUnits {units!r}; only 'mm' is supported")
    pts, labels, keep = [], [], []
    for ci, cp in enumerate(m.get("controlPoints") or []):
        if cp.get("positionStatus", "defined") != "defined":
            continue
        pos = cp.get("position")
        try:
            p = np.asarray(pos, dtype=np.float64).reshape(3)
        except (TypeError, ValueError):
            raise InputError(f"{path}: markup {mi} control point {ci} has position {pos!r}; "
                             "expected three numbers") from None
        if not np.all(np.isfinite(p)):
            raise InputError(f"{path}: markup {mi} control point {ci} has a non-finite "
                             f"position {pos!r}")
        pts.append(p * (_RAS_TO_LPS if system == "RAS" else 1.0))
        labels.append(str(cp.get("label", "")))
        keep.append(ci)
    meas = {}
    for item in m.get("measurements") or []:
        vals = item.get("controlPointValues")
        if isinstance(vals, list) and len(vals) == len(m.get("controlPoints") or []):
            meas[str(item.get("name"))] = np.asarray(vals, dtype=np.float64)[keep]
    return np.reshape(np.array(pts), (-1, 3)), labels, meas


def read_markups(path: str | Path) -> dict[str, np.ndarray]:
    """Landmarks of a `.mrk.json`: canonical label -> (N,3) LPS mm, in file order."""
    path = Path(path)
    doc = _read_json(path)
    out: dict[str, list[np.ndarray]] = {}
    index = 0  # control point index over the whole file, as a user counts them
    for mi, m in enumerate(doc["markups"]):
        if not isinstance(m, dict):
            raise InputError(f"{path}: markup {mi} is not an object")
        pts, labels, _ = _markup_points(path, m, mi)
        node = match_label(str(m.get("name", "")))
        for p, raw in zip(pts, labels):
            label = match_label(raw) or node
            if label is None:
                raise InputError(
                    f"{path}: control point {index} (markup {mi}) has unknown label {raw!r}; "
                    f"use one of {', '.join(LABELS)} (case-insensitive, optional -N suffix)")
            out.setdefault(label, []).append(p)
            index += 1
    return {k: np.array(v) for k, v in out.items()}


def read_curve(path: str | Path) -> tuple[np.ndarray, np.ndarray | None, str]:
    """First markup of a Slicer file: ((N,3) LPS mm points, (N,) 'Radius' mm or None, name)."""
    path = Path(path)
    doc = _read_json(path)
    if not doc["markups"]:
        raise InputError(f"{path}: the file has no markups")
    m = doc["markups"][0]
    pts, _, meas = _markup_points(path, m, 0)
    name = str(m.get("name") or path.name.removesuffix(".mrk.json"))
    return pts, meas.get("Radius"), name


def write_markups(landmarks: dict[str, np.ndarray], path: str | Path, name: str = "landmarks") -> Path:
    """Write landmarks as one LPS Fiducial node; returns the path."""
    path = Path(path)
    cps = []
    for label in sorted(landmarks, key=lambda k: LABELS.index(k) if k in LABELS else 99):
        for p in np.atleast_2d(landmarks[label]):
            cps.append({
                "id": str(len(cps) + 1), "label": label, "description": "",
                "associatedNodeID": "", "position": [float(x) for x in p],
                "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
                "selected": True, "locked": False, "visibility": True,
                "positionStatus": "defined",
            })
    doc = {"@schema": SCHEMA, "markups": [{
        "type": "Fiducial", "name": name, "coordinateSystem": "LPS", "coordinateUnits": "mm",
        "locked": False, "fixedNumberOfControlPoints": False, "labelFormat": "%N-%d",
        "lastUsedControlPointNumber": len(cps), "controlPoints": cps,
    }]}
    path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return path


# --- landmarks of the stEVE DualDeviceNav centerline set -------------------------------

def _arc(P: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])


def _resample(P: np.ndarray, s0: float, s1: float, step: float) -> np.ndarray:
    """Points of polyline P at arc lengths s0..s1 (mm), every `step` mm, ends included."""
    s = _arc(P)
    s1 = min(s1, s[-1])
    n = max(2, int(np.ceil((s1 - s0) / step)) + 1)
    q = np.linspace(s0, s1, n)
    return np.stack([np.interp(q, s, P[:, k]) for k in range(3)], axis=1)


def _leave_parent(P: np.ndarray, R: np.ndarray, others: list[tuple[np.ndarray, np.ndarray]]) -> float:
    """Arc length (mm) where a branch P (radii R) has left every other vessel's lumen by 2 R."""
    s = _arc(P)
    for i in range(len(P)):
        inside = False
        for Q, RQ in others:
            d = np.linalg.norm(Q - P[i], axis=1)
            if np.any(d < RQ + 2.0 * R[i]):
                inside = True
                break
        if not inside:
            return float(s[i])
    return float(s[-1])


def landmarks_from_centerlines(directory: str | Path, branch_mm: float = 120.0,
                               step_mm: float = 15.0) -> dict[str, np.ndarray]:
    """Landmarks for the stEVE DualDeviceNav mesh from its Slicer centerline curves (LPS mm).

    Uses the curves named `- LCCA`, `- RCCA`, `- LVA`, `- RVA` and `(2)` (aorta, from the
    arch to the iliac bifurcation); the ascending aorta, BCA and LSA curves are found by
    their end points meeting those. Returns:
    ascending_aorta (1 point, 20% along the root-to-arch curve), descending_aorta (polyline 60-200 mm
    down the aorta: the access band), BCA and LSA (polylines from where they leave the
    aorta), LCCA and RCCA (polylines from the ostium to `branch_mm` further; the last point
    is the distal target), vertebral (LVA origin -> basilar junction -> RVA origin), and
    common_origin (1 point) where the BCA's curve starts at the LCCA's: the two leave the
    aorta through one ostium (a bovine-type arch).
    """
    d = Path(directory)
    curves = {}
    for f in sorted(d.glob("*.mrk.json")):
        P, R, _ = read_curve(f)
        if R is None:
            R = np.full(len(P), 1.0)
        curves[f.name.removesuffix(".mrk.json")] = (P, R)

    def named(suffix: str) -> tuple[np.ndarray, np.ndarray]:
        for k, v in curves.items():
            if k.endswith(suffix):
                return v
        raise InputError(f"{d}: no centerline curve named '*{suffix}.mrk.json'")

    aorta, lcca, rcca = named("(2)"), named("- LCCA"), named("- RCCA")
    lva, rva = named("- LVA"), named("- RVA")

    def from_to(a: np.ndarray, b: np.ndarray | None = None):
        for P, R in curves.values():
            if np.linalg.norm(P[0] - a) < 1e-3 and (b is None or np.linalg.norm(P[-1] - b) < 1e-3):
                if P is not lcca[0] and P is not aorta[0]:
                    return P, R
        return None

    def ending_at(b: np.ndarray):
        for P, R in curves.values():
            if np.linalg.norm(P[-1] - b) < 1e-3 and np.median(R) > 8.0:
                return P, R
        return None

    marks: dict[str, np.ndarray] = {}
    asc = ending_at(aorta[0][0])
    aortic = [aorta] + ([asc] if asc else [])
    if asc:
        s_asc = 0.2 * _arc(asc[0])[-1]  # the ascending curve runs root -> arch
        marks["ascending_aorta"] = _resample(asc[0], s_asc, s_asc, 1.0)[:1]
    marks["descending_aorta"] = _resample(aorta[0], 60.0, 200.0, 20.0)
    bca = from_to(lcca[0][0], rcca[0][0])
    lsa = from_to(aorta[0][0], lva[0][0])
    if bca:
        marks["common_origin"] = lcca[0][:1].copy()
        s = _leave_parent(*bca, aortic)
        marks["BCA"] = _resample(bca[0], s, _arc(bca[0])[-1], step_mm)
    if lsa:
        s = _leave_parent(*lsa, aortic)
        marks["LSA"] = _resample(lsa[0], s, _arc(lsa[0])[-1], step_mm)
    parents = aortic + ([bca] if bca else [])
    for label, (P, R) in (("LCCA", lcca), ("RCCA", rcca)):
        s = _leave_parent(P, R, parents)
        marks[label] = _resample(P, s, s + branch_mm, step_mm)
    sub = parents + ([lsa] if lsa else [])
    s_l = _leave_parent(*lva, sub)
    s_r = _leave_parent(*rva, sub + [(rcca[0][:20], rcca[1][:20])])
    left = _resample(lva[0], s_l, _arc(lva[0])[-1], step_mm)
    right = _resample(rva[0], s_r, _arc(rva[0])[-1], step_mm)
    marks["vertebral"] = np.concatenate([left, right[::-1][1:]])
    return marks
