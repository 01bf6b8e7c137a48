"""Hand-made test geometry (mm), each returned as a closed `Anatomy` with caps marked.

- `straight_tube`: a capped cylinder from the origin along `axis`.
- `bend`: a capped tube: straight, a torus segment (bend), straight.
- `t_junction`: a capped main tube with a side branch, smoothly blended (implicit surface).
- `torus`: a closed ring tube, no caps.

Landmarks (canonical labels so regions/goal code works on them):
- `descending_aorta`: centre of the first end cap (the access end).
- `start`: on the centerline two radii inside the first end.
- `LCCA`: the target, on the centerline one radius before the far end cap (for
  `t_junction`: the branch's far end).
- `RCCA` (`t_junction` only): one radius before the main tube's far end; an alternative
  target, and so an avoid region when LCCA is the target.
Tubes are swept with rings of `n_theta` vertices; `faces` is met to within a few percent.
"""

from __future__ import annotations

import numpy as np

from navigator.anatomy.model import Anatomy


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    if not n > 0:
        raise ValueError(f"direction {v} has zero length")
    return v / n


def _perpendicular(a: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to unit `a` (deterministic)."""
    ref = np.array([0.0, 1.0, 0.0]) if abs(a[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    return _unit(np.cross(a, ref))


def _ring_counts_open(length: float, radius: float, faces: int) -> tuple[int, int]:
    """(n_theta, segments) for an open capped tube with about `faces` faces, square cells."""
    a = length / (np.pi * radius)  # faces = a n^2 + 2 n
    n = int(round((-2 + np.sqrt(4 + 4 * a * faces)) / (2 * a)))
    n = max(n, 8)
    m = max(1, int(round((faces - 2 * n) / (2 * n))))
    return n, m


def _sweep(centers: np.ndarray, normals: np.ndarray, binormals: np.ndarray, radius: float,
           n_theta: int, closed: bool):
    """(vertices, faces, cap_faces): rings of `n_theta` around each centre; caps unless closed."""
    theta = 2 * np.pi * np.arange(n_theta) / n_theta
    ring = (np.cos(theta)[None, :, None] * normals[:, None, :]
            + np.sin(theta)[None, :, None] * binormals[:, None, :])
    verts = (centers[:, None, :] + radius * ring).reshape(-1, 3)
    n_rings = len(centers)
    j = np.arange(n_theta)
    quads = []
    for i in range(n_rings if closed else n_rings - 1):
        i2 = (i + 1) % n_rings
        a, b = i * n_theta + j, i * n_theta + (j + 1) % n_theta
        c, d = i2 * n_theta + (j + 1) % n_theta, i2 * n_theta + j
        quads.append(np.stack([np.c_[a, b, c], np.c_[a, c, d]], axis=1).reshape(-1, 3))
    faces = np.concatenate(quads)
    caps = np.zeros(len(faces), dtype=bool)
    if not closed:
        v0 = len(verts)
        verts = np.vstack([verts, centers[0], centers[-1]])
        first = np.c_[np.full(n_theta, v0), (j + 1) % n_theta, j]
        last_ring = (n_rings - 1) * n_theta
        last = np.c_[np.full(n_theta, v0 + 1), last_ring + j, last_ring + (j + 1) % n_theta]
        faces = np.vstack([faces, first, last])
        caps = np.r_[caps, np.ones(2 * n_theta, dtype=bool)]
    faces = faces.astype(np.int64)
    t = verts[faces]
    vol = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum()
    if vol < 0:
        faces = faces[:, ::-1].copy()
    return verts, faces, caps


def _open_tube_landmarks(first: np.ndarray, first_dir: np.ndarray, last: np.ndarray,
                         last_dir: np.ndarray, radius: float) -> dict[str, np.ndarray]:
    return {
        "descending_aorta": first[None],
        "start": (first + 2 * radius * first_dir)[None],
        "LCCA": (last - radius * last_dir)[None],
    }


def straight_tube(length_mm: float = 60.0, radius_mm: float = 5.0, faces: int = 2000,
                  axis=(0.0, 0.0, 1.0)) -> Anatomy:
    """A capped cylinder from the origin to `length_mm * axis` (mm); see module landmarks."""
    if not (length_mm > 0 and radius_mm > 0):
        raise ValueError(f"length_mm={length_mm} and radius_mm={radius_mm} must be > 0")
    a = _unit(axis)
    n_theta, m = _ring_counts_open(length_mm, radius_mm, faces)
    s = np.linspace(0.0, length_mm, m + 1)
    centers = s[:, None] * a
    nrm = np.tile(_perpendicular(a), (len(s), 1))
    bin_ = np.tile(np.cross(a, nrm[0]), (len(s), 1))
    v, f, caps = _sweep(centers, nrm, bin_, radius_mm, n_theta, closed=False)
    marks = _open_tube_landmarks(centers[0], a, centers[-1], a, radius_mm)
    return Anatomy(v, f, marks, caps, name="straight_tube", source="shapes.straight_tube")


def bend_centerline(bend_radius_mm: float, angle_deg: float, straight_mm: float, s: np.ndarray):
    """(points (N,3), tangents (N,3)) at arc lengths `s` of the bend's centerline.

    Straight up +z from the origin for `straight_mm`, then an arc of radius
    `bend_radius_mm` turning toward +x in the x-z plane by `angle_deg`, then straight.
    """
    R, phi_end = bend_radius_mm, np.radians(angle_deg)
    arc = R * phi_end
    pts = np.zeros((len(s), 3))
    tan = np.zeros((len(s), 3))
    for i, si in enumerate(s):
        if si <= straight_mm:
            pts[i], tan[i] = (0.0, 0.0, si), (0.0, 0.0, 1.0)
        elif si <= straight_mm + arc:
            phi = (si - straight_mm) / R
            pts[i] = (R - R * np.cos(phi), 0.0, straight_mm + R * np.sin(phi))
            tan[i] = (np.sin(phi), 0.0, np.cos(phi))
        else:
            e = np.array([R - R * np.cos(phi_end), 0.0, straight_mm + R * np.sin(phi_end)])
            t = np.array([np.sin(phi_end), 0.0, np.cos(phi_end)])
            pts[i], tan[i] = e + (si - straight_mm - arc) * t, t
    return pts, tan


def bend(bend_radius_mm: float = 30.0, tube_radius_mm: float = 5.0, angle_deg: float = 90.0,
         straight_mm: float = 20.0, faces: int = 3000) -> Anatomy:
    """A capped tube: straight up +z, a torus segment turning toward +x, straight again (mm)."""
    if not (bend_radius_mm > tube_radius_mm > 0):
        raise ValueError(f"need bend_radius_mm={bend_radius_mm} > tube_radius_mm={tube_radius_mm} > 0")
    if not (0 < angle_deg <= 180 and straight_mm >= 0):
        raise ValueError(f"need 0 < angle_deg={angle_deg} <= 180 and straight_mm={straight_mm} >= 0")
    length = 2 * straight_mm + bend_radius_mm * np.radians(angle_deg)
    n_theta, m = _ring_counts_open(length, tube_radius_mm, faces)
    s = np.linspace(0.0, length, m + 1)
    centers, tan = bend_centerline(bend_radius_mm, angle_deg, straight_mm, s)
    bin_ = np.tile([0.0, 1.0, 0.0], (len(s), 1))
    nrm = np.cross(bin_, tan)
    v, f, caps = _sweep(centers, nrm, bin_, tube_radius_mm, n_theta, closed=False)
    marks = _open_tube_landmarks(centers[0], tan[0], centers[-1], tan[-1], tube_radius_mm)
    return Anatomy(v, f, marks, caps, name="bend", source="shapes.bend")


def torus(R: float = 30.0, r: float = 5.0, faces: int = 2000) -> Anatomy:
    """A closed ring tube (no caps) around the z axis in the x-y plane, major radius R (mm).

    Landmarks: `start` at (R, 0, 0), `LCCA` at (-R, 0, 0), both on the centerline.
    """
    if not (R > r > 0):
        raise ValueError(f"need R={R} > r={r} > 0")
    n_theta = max(8, int(round(np.sqrt(faces * r / (2 * R)))))
    m = max(3, int(round(faces / (2 * n_theta))))
    phi = 2 * np.pi * np.arange(m) / m
    centers = np.c_[R * np.cos(phi), R * np.sin(phi), np.zeros(m)]
    nrm = np.c_[np.cos(phi), np.sin(phi), np.zeros(m)]
    bin_ = np.tile([0.0, 0.0, 1.0], (m, 1))
    v, f, caps = _sweep(centers, nrm, bin_, r, n_theta, closed=True)
    marks = {"start": np.array([[R, 0.0, 0.0]]), "LCCA": np.array([[-R, 0.0, 0.0]])}
    return Anatomy(v, f, marks, caps, name="torus", source="shapes.torus")


def t_junction(main_radius_mm: float = 5.0, branch_radius_mm: float = 3.0,
               main_length_mm: float = 60.0, branch_length_mm: float = 30.0,
               angle_deg: float = 90.0, blend_mm: float | None = None,
               faces: int = 4000) -> Anatomy:
    """A capped main tube up +z from the origin with a side branch, one smooth watertight piece.

    The branch leaves the main axis at its midpoint, `angle_deg` from +z toward +x, and runs
    `branch_length_mm` from the main axis. The junction is a smooth fillet `blend_mm` wide
    (default 0.6 * branch radius). Landmarks: see the module docstring.
    """
    from navigator.anatomy._implicit import Tube, mesh_tubes

    if not (main_radius_mm > 0 and branch_radius_mm > 0):
        raise ValueError("main_radius_mm and branch_radius_mm must be > 0")
    if not (0 < angle_deg < 180):
        raise ValueError(f"angle_deg={angle_deg} must be in (0, 180)")
    if branch_length_mm <= main_radius_mm + 2 * branch_radius_mm:
        raise ValueError(f"branch_length_mm={branch_length_mm} must exceed the main radius "
                         f"plus two branch radii ({main_radius_mm + 2 * branch_radius_mm} mm)")
    blend = 0.6 * branch_radius_mm if blend_mm is None else float(blend_mm)
    z_mid = 0.5 * main_length_mm
    n_main = max(2, int(np.ceil(main_length_mm / 2.0)) + 1)
    main_pts = np.c_[np.zeros(n_main), np.zeros(n_main), np.linspace(0, main_length_mm, n_main)]
    a = np.radians(angle_deg)
    d = np.array([np.sin(a), 0.0, np.cos(a)])
    n_br = max(2, int(np.ceil(branch_length_mm / 2.0)) + 1)
    br_pts = np.array([0.0, 0.0, z_mid]) + np.linspace(0, branch_length_mm, n_br)[:, None] * d
    tubes = [Tube(main_pts, np.full(n_main, float(main_radius_mm)), True, True, 0.0),
             Tube(br_pts, np.full(n_br, float(branch_radius_mm)), False, True, blend)]
    h_max = min(main_radius_mm, branch_radius_mm) / 4.0
    v, f, caps, _ = mesh_tubes(tubes, faces, h_max=h_max)
    marks = {
        "descending_aorta": main_pts[0][None],
        "start": (main_pts[0] + [0, 0, 2 * main_radius_mm])[None],
        "LCCA": (br_pts[-1] - branch_radius_mm * d)[None],
        "RCCA": (main_pts[-1] - [0, 0, main_radius_mm])[None],
    }
    return Anatomy(v, f, marks, caps, name="t_junction", source="shapes.t_junction")
