"""Load and save anatomies: built-in phantoms, STL/OBJ/PLY meshes, Slicer annotations.

`inspect` does the work and returns every finding (for `navigator anatomy check`);
`load` raises one `InputError` listing the errors and logs the automatic repairs.

Reading a mesh: trimesh with `process=False` (nothing merged, removed or re-wound behind
our back), then vertices with bit-identical coordinates are merged, because STL stores
none shared and trimesh's OBJ reader splits vertices by normal; nothing else is touched.
PLY files keep cap flags in a `cap` face property (written by `save`); for STL and OBJ
(and PLY without it) caps are detected geometrically (`validate.detect_caps`).
Then, in this order: units (`units="m"` scales by 1000), diagnosis (`validate`),
requested repairs (`keep_largest`, then `cap`), cap detection, and normals flipped outward
if they pointed into the lumen (a warning, never an error).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from navigator.anatomy import validate as V
from navigator.anatomy.model import TARGETS, UNSEEN, Anatomy
from navigator.anatomy.phantoms import PHANTOMS
from navigator.errors import InputError

log = logging.getLogger("navigator.anatomy")

MESH_SUFFIXES = (".stl", ".obj", ".ply")
DEFAULT_FACES = 1000
FAR_MM = 2.0  # an annotation point outside the lumen by more than this is "far"
ON_WALL_MM = 0.5  # a target further outside the wall than this is outside its branch
BRANCH_RATIO = 0.6  # a target in a vessel wider than this times the aorta's gets a warning


@dataclass
class Inspection:
    """Everything `inspect` found; `anatomy` is None when the mesh could not be built."""

    anatomy: Anatomy | None
    mesh: V.MeshReport | None
    findings: list[V.Finding] = field(default_factory=list)
    annotations: str | None = None
    labels: list[dict] = field(default_factory=list)

    @property
    def errors(self) -> list[V.Finding]:
        return [f for f in self.findings if f.severity == "error"]

    def raise_errors(self) -> None:
        errs = self.errors
        if errs:
            raise InputError("; ".join(f.message for f in errs))

    def to_dict(self) -> dict:
        return {"mesh": self.mesh.to_dict() if self.mesh else None,
                "annotations": self.annotations, "labels": self.labels,
                "findings": [f.to_dict() for f in self.findings],
                "usable": not self.errors}


def annotation_path_for(mesh_path: Path) -> Path:
    """`mesh.stl` -> `mesh.mrk.json` beside it."""
    return mesh_path.with_name(mesh_path.stem + ".mrk.json")


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(vertices (V,3), faces (F,3), cap flags (F,) from a PLY `cap` face property or None)
    as stored, bit-identical vertices merged; InputError when unreadable."""
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"{path}: unsupported mesh format {path.suffix!r}; use "
                         f"{', '.join(MESH_SUFFIXES)} or a phantom name ({', '.join(PHANTOMS)})")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: the file is empty")
    import trimesh

    try:
        mesh = trimesh.load(str(path), process=False, force="mesh")
        verts = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
        faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
        caps = None
        raw = mesh.metadata.get("_ply_raw", {}).get("face", {}).get("data", {})
        if isinstance(raw, dict) and "cap" in raw and len(raw["cap"]) == len(faces):
            caps = np.asarray(raw["cap"]).reshape(-1).astype(bool)
    except Exception as err:  # trimesh raises many kinds on corrupt files
        if path.suffix.lower() == ".obj":
            _obj_nan_line(path)
        raise InputError(f"{path}: cannot read the mesh ({type(err).__name__}: {err})") from None
    if len(faces) == 0:
        raise InputError(f"{path}: the file contains no triangles")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise InputError(f"{path}: faces refer to vertices that do not exist")
    finite = np.all(np.isfinite(verts), axis=1)
    if not finite.all() and path.suffix.lower() == ".obj":
        _obj_nan_line(path)  # name the line; trimesh's OBJ vertex order is not the file's
    uniq, inv = np.unique(np.where(finite[:, None], verts, np.nan), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    if not finite.all():  # keep each non-finite vertex distinct (np.unique merges NaNs)
        extra = np.nonzero(~finite)[0]
        inv[extra] = len(uniq) + np.arange(len(extra))
        uniq = np.concatenate([uniq, verts[extra]])
    return uniq, inv[faces], caps


def _obj_nan_line(path: Path) -> None:
    """Raise a precise InputError if an OBJ vertex line has NaN/inf coordinates."""
    with open(path, errors="replace") as fh:
        for n, line in enumerate(fh, 1):
            if line.startswith("v "):
                try:
                    ok = all(np.isfinite(float(x)) for x in line.split()[1:4])
                except ValueError:
                    ok = False
                if not ok:
                    raise InputError(f"{path}: line {n}: vertex with NaN, infinite or unreadable "
                                     f"coordinates ({line.strip()!r}); fix or delete it")


def _annotation_findings(anatomy: Anatomy, ann: str, require: bool, with_regions: bool):
    from navigator.anatomy import regions as R

    out: list[V.Finding] = []
    labels: list[dict] = []
    marks = anatomy.landmarks
    if not marks:
        if require:
            out.append(V.Finding("error", "no_annotations",
                                 f"{ann or anatomy.source}: no annotations, so no target and no "
                                 "access region; give a .mrk.json next to the mesh or --annotations"))
        return out, labels
    if require:
        if "descending_aorta" not in marks:
            out.append(V.Finding("error", "missing_access",
                                 f"{ann}: no descending_aorta landmark, so no access region"))
        if not any(t in marks for t in TARGETS):
            out.append(V.Finding("error", "missing_target",
                                 f"{ann}: no target landmark ({' or '.join(TARGETS)})"))
    idx = R._WallIndex(anatomy)
    surf = R._WallIndex(anatomy, include_caps=True)
    aorta_r = [R._local_radius(anatomy, idx, p) for k in ("ascending_aorta", "descending_aorta")
               if k in marks for p in marks[k][:1]]
    aorta_r = [r for r in aorta_r if np.isfinite(r)]
    for label, P in marks.items():
        d = np.array([idx.nearest(p)[2] for p in P])
        d_surf = np.array([surf.nearest(p)[2] for p in P])  # caps count as surface
        wn = R.winding_numbers(anatomy, P)
        inside = wn > 0.5
        entry = {"label": label, "points": [[round(float(x), 3) for x in p] for p in P],
                 "distance_to_wall_mm": [round(float(x), 3) for x in d],
                 "inside": [bool(x) for x in inside]}
        far = np.nonzero(~inside & (d_surf > FAR_MM))[0]
        for i in far:
            out.append(V.Finding("error", "annotation_far",
                                 f"{ann}: {label} point {i} at {V._at(P[i])} is {d_surf[i]:.1f} mm outside "
                                 f"the mesh (more than {FAR_MM} mm); move it into the vessel"))
        if label in TARGETS and not len(far):
            tip, d_tip = P[-1], d_surf[-1]
            r = R._local_radius(anatomy, idx, tip)
            entry["radius_mm"] = round(float(r), 3)
            n_goal = len(R.region_faces(anatomy, P[-1:])) if np.isfinite(r) else 0
            entry["goal_faces"] = n_goal
            if not inside[-1] and d_tip > ON_WALL_MM:
                out.append(V.Finding("error", "target_not_in_branch",
                                     f"{ann}: target {label} at {V._at(tip)} has no branch around it: "
                                     f"it lies {d_tip:.1f} mm outside the vessel; place it inside "
                                     "the distal end of the branch"))
            elif not np.isfinite(r) or n_goal == 0:
                out.append(V.Finding("error", "target_not_in_branch",
                                     f"{ann}: target {label} at {V._at(tip)} has no branch around it "
                                     "(no vessel wall across from it); place it inside the branch"))
            elif aorta_r and r > BRANCH_RATIO * min(aorta_r):
                out.append(V.Finding("warning", "target_in_wide_vessel",
                                     f"{ann}: target {label} at {V._at(tip)} is in a vessel of radius "
                                     f"{r:.1f} mm, as wide as the aorta ({min(aorta_r):.1f} mm); a "
                                     "target should mark the distal tip of a branch"))
        if with_regions and not len(far) and label not in (*TARGETS, *UNSEEN):
            entry["region_faces"] = int(len(R.region_faces(anatomy, P)))
        labels.append(entry)
    out.extend(_axes_findings(anatomy, ann))
    return out, labels


def _axes_findings(anatomy: Anatomy, ann: str) -> list[V.Finding]:
    """A warning when the landmarks say the mesh is not in LPS (`orient.lps_rotation`)."""
    from navigator.anatomy.orient import NEEDED, describe, in_lps, lps_rotation

    if not all(k in anatomy.landmarks for k in NEEDED):
        return []
    r = lps_rotation(anatomy)
    if in_lps(r):
        return []
    return [V.Finding("warning", "not_lps",
                      f"{ann}: by its landmarks the mesh is not in LPS (x patient left, y "
                      f"posterior, z superior) but needs {describe(r)}; the C-arm's angles "
                      "assume LPS: `navigator anatomy orient` writes it so")]


def inspect(spec: str, annotations: str | None = None, units: str = "mm",
            faces: int | None = None, *, keep_largest: bool = False, cap: bool = False,
            require_annotations: bool = False, with_regions: bool = False) -> Inspection:
    """Build the anatomy of `spec` (phantom name or mesh path) and every finding about it.

    Raises InputError only when nothing can be read (missing/empty/unreadable file,
    bad units option); all other problems are findings.
    """
    if units not in ("mm", "m"):
        raise InputError(f"--units must be 'mm' or 'm', got {units!r}")
    path = Path(spec)
    if spec.lower() in PHANTOMS and not path.exists():
        from navigator.anatomy.phantoms import build_phantom

        anatomy = build_phantom(spec.lower(), faces or DEFAULT_FACES)
        report = V.inspect_mesh(anatomy.vertices, anatomy.faces, spec.lower())
        report.cap_faces = int(anatomy.cap_faces.sum())
        findings = list(report.findings)
        ann = None
        if annotations:
            from navigator.anatomy.slicer import read_markups

            anatomy = Anatomy(anatomy.vertices, anatomy.faces, read_markups(annotations),
                              anatomy.cap_faces, anatomy.name, anatomy.source)
            ann = str(annotations)
        a_find, labels = _annotation_findings(anatomy, ann or spec, require_annotations,
                                              with_regions) if (ann or with_regions) else ([], [])
        return Inspection(anatomy, report, findings + a_find, ann, labels)

    verts, tris, stored_caps = read_mesh(path)
    if units == "m":
        verts = verts * 1000.0
    source = str(path)
    report = V.inspect_mesh(verts, tris, source)
    findings = [f for f in report.findings if f.code != "inward_normals"]
    if units == "m" and max(report.extents) > 5000.0:
        findings.append(V.Finding("warning", "units",
                                  f"{source}: with --units m the mesh is {max(report.extents):.0f} mm "
                                  "across; was it already in millimetres?"))
    caps = None
    if keep_largest and len(report.components) > 1:
        tris, stored_caps, removed = V.keep_largest(tris, stored_caps)
        findings = [f for f in findings if f.code not in ("components",)]
        findings.append(V.Finding("warning", "kept_largest",
                                  f"{source}: kept the largest component, removed {removed} faces "
                                  f"in {len(report.components) - 1} other components"))
        after = V.inspect_mesh(verts, tris, source)
        findings = [f for f in findings if f.severity != "error"] + \
                   [f for f in after.findings if f.severity == "error"]
        report = after
    if cap and report.open_ends:
        n_before = len(tris)
        verts, tris, caps, n = V.cap_open_ends(verts, tris)
        n_caps = int(caps.sum())
        findings = [f for f in findings if f.code != "open_ends"]
        findings.append(V.Finding("warning", "capped",
                                  f"{source}: closed {n} open ends and holes with "
                                  f"{len(tris) - n_before} new faces ({n_caps} marked as caps, "
                                  f"{len(tris) - n_before - n_caps} filling small holes)"))
    if any(f.severity == "error" and f.code in ("non_finite_vertices", "units") for f in findings):
        return Inspection(None, report, findings)
    if stored_caps is not None:
        caps = stored_caps if caps is None else caps | np.pad(stored_caps, (0, len(caps) - len(stored_caps)))
    elif caps is None:
        caps = (np.zeros(len(tris), bool) if report.open_ends else
                report.cap_mask if report.cap_mask is not None and len(report.cap_mask) == len(tris)
                else V.detect_caps(verts, tris))
    else:
        caps = caps | V.detect_caps(verts, tris)
    tris, flipped = V.orient_outward(verts, tris)
    if flipped:
        findings.append(V.Finding("warning", "flipped_normals",
                                  f"{source}: face normals pointed into the lumen; flipped all "
                                  "faces so they point out of it"))
    used = np.unique(tris)
    remap = np.full(len(verts), -1, np.int64)
    remap[used] = np.arange(len(used))
    marks, ann = {}, None
    ann_path = Path(annotations) if annotations else annotation_path_for(path)
    if annotations or ann_path.exists():
        from navigator.anatomy.slicer import read_markups

        ann = str(ann_path)
        if not ann_path.exists():
            raise InputError(f"{ann_path}: no such annotation file")
        marks = read_markups(ann_path)
    anatomy = Anatomy(verts[used], remap[tris], marks, caps, name=path.stem, source=source)
    report.cap_faces = int(caps.sum())
    report.n_faces, report.n_vertices = anatomy.n_faces, len(used)
    report.signed_volume = anatomy.signed_volume
    report.watertight = bool(np.all(anatomy.face_adjacency >= 0)) and report.non_manifold_edges == 0
    mesh_ok = not any(f.severity == "error" for f in findings)
    if mesh_ok or not marks:  # annotations are judged on a usable mesh only
        a_find, labels = _annotation_findings(anatomy, ann or source, require_annotations,
                                              with_regions)
    else:
        a_find, labels = [], []
    return Inspection(anatomy, report, findings + a_find, ann, labels)


def load(spec: str, annotations: str | None = None, units: str = "mm",
         faces: int | None = None, *, keep_largest: bool = False, cap: bool = False) -> Anatomy:
    """The Anatomy of a phantom name (`classic`, `bovine`, `vertebral`, at `faces`) or a
    .stl/.obj/.ply path (annotations from `<stem>.mrk.json` beside it or `annotations`).

    Raises InputError listing every problem the planner cannot live with; automatic
    repairs (flipped normals) are logged as warnings on the `navigator.anatomy` logger.
    """
    res = inspect(spec, annotations, units, faces, keep_largest=keep_largest, cap=cap)
    res.raise_errors()
    for f in res.findings:
        if f.severity == "warning":
            log.warning(f.message)
    return res.anatomy


def save(anatomy: Anatomy, path: str | Path) -> list[Path]:
    """Write the mesh (format from the suffix) and `<stem>.mrk.json` beside it; the paths."""
    from navigator.anatomy.slicer import write_markups

    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"{path}: unsupported mesh format {path.suffix!r}; use "
                         f"{', '.join(MESH_SUFFIXES)}")
    import trimesh

    path.parent.mkdir(parents=True, exist_ok=True)
    mesh = trimesh.Trimesh(anatomy.vertices, anatomy.faces, process=False)
    kind = path.suffix.lower()[1:]
    if kind == "ply":  # PLY keeps the cap flags as a face property; STL/OBJ re-detect them
        mesh.face_attributes["cap"] = anatomy.cap_faces.astype(np.uint8)
        data = mesh.export(file_type="ply", include_attributes=True)
    else:
        data = mesh.export(file_type=kind)
    path.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8"))
    written = [path]
    written.append(write_markups(anatomy.landmarks, annotation_path_for(path),
                                 name=anatomy.name or path.stem))
    return written
