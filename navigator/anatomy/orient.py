"""Put a mesh in our LPS world frame by its landmarks: the C-arm's angles assume it.

A mesh made elsewhere may use other axes (the stEVE DualDeviceNav files run superior along
-x, patient left along +y): imaged as if it were LPS, the twin's LAO 45 deg view looks
obliquely along the neck, the two carotids overlap in the image and are foreshortened by a
quarter. `lps_rotation` finds the relabelling of axes (a proper rotation whose entries are
0 or +-1: exact, nothing resampled) that best makes
- superior: from the descending aorta's points to the carotid goals,
- left: from the RCCA's goal to the LCCA's,
- left and posterior: from the ascending aorta to the descending aorta (the arch),
and `oriented` applies it. A mesh only tilted (a patient not square on the table) keeps
its tilt: each phantom comes out as it is.
"""

from __future__ import annotations

from itertools import permutations, product

import numpy as np

from navigator.anatomy.model import Anatomy
from navigator.errors import InputError

NEEDED = ("descending_aorta", "ascending_aorta", "LCCA", "RCCA")
_LEFT_POSTERIOR = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)


def _proper_axis_rotations() -> list[np.ndarray]:
    """The 24 signed permutation matrices of determinant +1."""
    out = []
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[range(3), perm] = signs
            if np.linalg.det(m) > 0:
                out.append(m)
    return out


_AXIS_ROTATIONS = tuple(_proper_axis_rotations())


def in_lps(rotation: np.ndarray) -> bool:
    """`lps_rotation` found nothing to relabel: the mesh is in LPS already."""
    return bool(np.allclose(rotation, np.eye(3)))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def lps_rotation(anatomy: Anatomy) -> np.ndarray:
    """(3, 3) R, entries 0 / +-1, det +1: R @ p is point p (mm) in LPS by the landmarks."""
    marks = anatomy.landmarks
    missing = [k for k in NEEDED if k not in marks]
    if missing:
        raise InputError(f"{anatomy.source or anatomy.name}: cannot tell the patient's axes "
                         f"without the {', '.join(missing)} landmark(s); orienting needs "
                         f"{', '.join(NEEDED)}")
    superior = _unit((marks["LCCA"][-1] + marks["RCCA"][-1]) / 2
                     - marks["descending_aorta"].mean(0))
    left = _unit(marks["LCCA"][-1] - marks["RCCA"][-1])
    arch = _unit(marks["descending_aorta"][0] - marks["ascending_aorta"][0])

    def score(r: np.ndarray) -> float:
        return (r @ superior)[2] + (r @ left)[0] + (r @ arch) @ _LEFT_POSTERIOR

    return max(_AXIS_ROTATIONS, key=score)


def oriented(anatomy: Anatomy, rotation: np.ndarray) -> Anatomy:
    """The anatomy with vertices and landmarks rotated by `rotation` (3, 3) about the
    origin (a proper rotation keeps the faces' winding: normals still out of the lumen)."""
    r = np.asarray(rotation, float)
    return Anatomy(anatomy.vertices @ r.T, anatomy.faces,
                   {k: v @ r.T for k, v in anatomy.landmarks.items()},
                   anatomy.cap_faces, anatomy.name, anatomy.source)


def describe(rotation: np.ndarray) -> str:
    """'x <- +y, y <- -z, z <- -x': where each LPS axis comes from."""
    names = "xyz"
    parts = []
    for i, row in enumerate(np.asarray(rotation)):
        j = int(np.argmax(np.abs(row)))
        parts.append(f"{names[i]} <- {'+' if row[j] > 0 else '-'}{names[j]}")
    return ", ".join(parts)
