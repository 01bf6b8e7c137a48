"""The planner's start node and the benchmark's random start points (mm, unit vectors).

The start node is the first wall contact along the wire axis from a start point in the
lumen (section V-A: a passive wire first travels in free space until it touches the wall).
The wire axis is the insertion direction; it is also the root's "previous segment" for the
bend check.
"""

from __future__ import annotations

import math

import numpy as np

from navigator.errors import InputError


def _geometry(backend: str):
    if backend == "reference":
        from navigator.geometry import reference as geo
    else:
        from navigator.geometry import fast as geo
    return geo


def start_node(S, start_point, direction, backend: str = "fast", snap_mm: float = 0.5,
               outside_snap_mm: float = 3.0) -> tuple[np.ndarray, int, np.ndarray]:
    """(q_init (3,) mm, face, n_init (3,)): where the wire first touches the wall.

    From a point in the lumen: the first wall hit of start_point + t direction, unless the
    point is within `snap_mm` of the wall (an observed tip already in contact), which snaps
    to the closest wall point. A point outside the lumen within `outside_snap_mm` (a tip
    registered just beyond the wall) also snaps. Raises InputError when the point is
    farther outside or the axis leaves through an open end.
    """
    geo = _geometry(backend)
    p = np.asarray(start_point, dtype=np.float64).reshape(3)
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    nd = float(np.linalg.norm(d))
    if not np.all(np.isfinite(p)) or not np.isfinite(nd) or nd < 1e-12:
        raise InputError(f"start point {p.tolist()} / direction {d.tolist()}: need finite "
                         "numbers and a non-zero direction")
    d = d / nd
    q, f, dist = geo.closest_point(S, p)
    inside = geo.contains(S, p)
    if f >= 0 and dist <= (snap_mm if inside else outside_snap_mm):
        return np.asarray(q, dtype=np.float64).copy(), int(f), S.normals[f].copy()
    if inside:
        t, f, q = geo.ray_first_hit(S, p, d, math.inf, -1)
        if f >= 0:
            return np.asarray(q, dtype=np.float64).copy(), int(f), S.normals[f].copy()
        raise InputError(f"the wire axis from {np.round(p, 2).tolist()} along "
                         f"{np.round(d, 3).tolist()} leaves the anatomy through an open end "
                         "without touching the wall; give a direction into the vessel")
    raise InputError(f"start point {np.round(p, 2).tolist()} is outside the lumen "
                     f"({dist:.1f} mm from the wall); give a point inside the vessel")


def _landmark_centre(anatomy) -> np.ndarray:
    try:
        pts = anatomy.landmark("descending_aorta")
    except KeyError:
        raise InputError(f"anatomy {anatomy.name or anatomy.source!r} has no "
                         "'descending_aorta' landmark; annotate it (mesh.mrk.json) or give "
                         "a start point") from None
    return pts


def vessel_axis(anatomy, centre: np.ndarray, radius_mm: float) -> np.ndarray:
    """Unit axis (unoriented) of the vessel around `centre`: the direction the wall normals
    within 2.5 radii are most perpendicular to (least eigenvector of sum area n n^T); robust
    for short segments, unlike a PCA of the points."""
    wall = anatomy.wall_faces
    c = anatomy.face_centers[wall]
    n = anatomy.face_normals[wall]
    w = anatomy.face_areas[wall]
    d = np.linalg.norm(c - centre, axis=1)
    sel = d <= 2.5 * radius_mm
    if sel.sum() < 48:
        sel = np.argsort(d)[:48]
    M = (n[sel] * w[sel, None]).T @ n[sel]
    _, vec = np.linalg.eigh(M)
    return vec[:, 0]


def access_axis(anatomy, centre: np.ndarray, radius_mm: float) -> np.ndarray:
    """Unit vessel axis at `centre`, oriented towards the arch (the insertion direction).

    From `centre` to the 'start' landmark when there is one (more than 1 mm away), else
    `vessel_axis`.
    Oriented towards the mean of the other landmarks (the arch and its branches), or +z
    (superior) when there are none.
    """
    start = anatomy.landmarks.get("start")
    if start is not None and np.linalg.norm(start[0] - centre) > 1.0:
        axis = start[0] - centre  # descending_aorta -> start: the access direction
    else:
        axis = vessel_axis(anatomy, centre, radius_mm)
    others = [v for k, v in anatomy.landmarks.items() if k not in ("descending_aorta", "start")]
    toward = (np.vstack(others).mean(axis=0) - centre) if others else np.array([0.0, 0, 1])
    if np.dot(axis, toward) < 0:
        axis = -axis
    return axis / np.linalg.norm(axis)


def default_start(anatomy, S=None) -> tuple[np.ndarray, np.ndarray]:
    """(start point, direction): the 'start' landmark if any, else the descending aorta's,
    along the vessel axis towards the arch.

    When that axis first touches the wall inside a branch band (the wire would start in a
    branch, e.g. straight up into the LSA), the axis is tilted by 2.5, 5, ... 20 degrees in
    12 directions and the smallest tilt whose contact is on the aorta is used.
    """
    from navigator.anatomy.regions import local_radius

    pts = anatomy.landmarks.get("start")
    if pts is None:
        pts = _landmark_centre(anatomy)
    p = np.asarray(pts[0], dtype=np.float64)
    r = float(local_radius(anatomy, p))
    axis = access_axis(anatomy, p, r)
    if S is None:
        return p, axis
    return p, tilted_clear_of(S, p, axis, branch_face_mask(anatomy))


def tilted_clear_of(S, point, axis, bad_faces: np.ndarray, max_tilt_deg: float = 20.0,
                    backend: str = "fast") -> np.ndarray:
    """The wire axis (unit) tilted by the least of 2.5, 5, ... max_tilt_deg degrees (12
    directions each) whose first wall contact from `point` (mm) is not a `bad_faces` (F,)
    bool face; `axis` itself when its contact is clear or no tilt clears it."""
    geo = _geometry(backend)
    p = np.asarray(point, dtype=np.float64)
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    f = geo.ray_first_hit(S, p, axis, math.inf, -1)[1]
    if f >= 0 and not bad_faces[f]:
        return axis
    e1 = np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    for tilt in np.radians(np.arange(2.5, max_tilt_deg + 0.1, 2.5)):
        for ph in np.radians(np.arange(0, 360, 30)):
            d = math.cos(tilt) * axis + math.sin(tilt) * (math.cos(ph) * e1 + math.sin(ph) * e2)
            f = geo.ray_first_hit(S, p, d, math.inf, -1)[1]
            if f >= 0 and not bad_faces[f]:
                return d
    return axis


def branch_face_mask(anatomy) -> np.ndarray:
    """(F,) bool: wall faces in the band of any branch label (BCA, LCCA, ... vertebral)."""
    from navigator.anatomy.regions import BRANCHES, region_faces

    mask = np.zeros(anatomy.n_faces, dtype=bool)
    for b in BRANCHES:
        if b in anatomy.landmarks:
            mask[region_faces(anatomy, anatomy.landmarks[b])] = True
    return mask


def random_starts(anatomy, n: int, seed: int = 0, S=None, offset_frac: float = 0.5,
                  tilt_deg: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """n random (start point, wire axis) pairs in the descending aorta, seeded.

    Points: uniform in a disc of radius offset_frac * local radius across the vessel axis,
    at a random position along the 'descending_aorta' landmark(s) (+- one radius along the
    axis for a single point, see below); axes: the vessel axis tilted by up to tilt_deg (uniform in the
    cone). With a 'start' landmark (a point inside the access vessel), positions run from the
    descending_aorta point to it. Points outside the lumen, or whose axis leaves through an
    open end, or whose first wall contact lies in a branch band (the wire would start in a
    branch, not in the aorta), are redrawn.
    """
    from navigator.anatomy.regions import local_radius
    from navigator.geometry.surface import build_surface

    if S is None:
        S = build_surface(anatomy)
    geo = _geometry("fast")
    in_branch = branch_face_mask(anatomy)
    marks = _landmark_centre(anatomy)
    start = anatomy.landmarks["start"][0] if "start" in anatomy.landmarks else None
    rng = np.random.default_rng(seed)
    P = np.empty((n, 3))
    D = np.empty((n, 3))
    radii = [float(local_radius(anatomy, m)) for m in marks]
    axes = [access_axis(anatomy, m, r) for m, r in zip(marks, radii)]
    k = 0
    tries = 0
    while k < n:
        tries += 1
        if tries > 100 * n + 100:
            raise InputError("could not place start points inside the descending aorta "
                             "around its landmark; check the landmark lies in the lumen")
        j = int(rng.integers(len(marks)))
        c, r, a = marks[j], radii[j], axes[j]
        if len(marks) > 1 and j + 1 < len(marks):
            c = c + rng.random() * (marks[j + 1] - c)
        elif start is not None:
            c = c + rng.random() * (start - c)
        else:
            c = c + (rng.random() * 2 - 1) * r * a
        e1 = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        rho = offset_frac * r * math.sqrt(rng.random())
        ph = 2 * math.pi * rng.random()
        p = c + rho * (math.cos(ph) * e1 + math.sin(ph) * e2)
        if not geo.contains(S, p):
            continue
        cos_t = 1 - rng.random() * (1 - math.cos(math.radians(tilt_deg)))
        sin_t = math.sqrt(max(0.0, 1 - cos_t * cos_t))
        ps = 2 * math.pi * rng.random()
        d = cos_t * a + sin_t * (math.cos(ps) * e1 + math.sin(ps) * e2)
        d = d / np.linalg.norm(d)
        f = geo.ray_first_hit(S, p, d, math.inf, -1)[1]
        if f < 0 or in_branch[f]:
            continue  # leaves through an open end, or would start inside a branch
        P[k] = p
        D[k] = d
        k += 1
    return P, D
