"""Small closed test surfaces as Anatomy (mm, normals out of the lumen, caps marked).

Used by the geometry tests and as the benchmark's fallback when the phantom builder is
not available; the anatomy stage's `shapes` module is the place for real test geometry.
"""

from __future__ import annotations

import math

import numpy as np

from navigator.anatomy.model import Anatomy


def capped_tube(faces: int = 1000, length_mm: float = 100.0, radius_mm: float = 10.0) -> Anatomy:
    """A straight tube along +z from z = 0 with flat fan caps, about `faces` triangles.

    The wall is a grid of n_theta x n_z quads of roughly square shape; each cap is a fan
    of n_theta triangles around its centre, marked in `cap_faces`.
    """
    # faces ~ 2 nt nz (wall) + 2 nt (caps) with square quads: nz ~ nt L / (2 pi R)
    nt = max(3, int(round(math.sqrt(faces * math.pi * radius_mm / length_mm))))
    nz = max(1, int(round((faces - 2 * nt) / (2 * nt))))
    ang = 2.0 * math.pi * np.arange(nt) / nt
    z = np.linspace(0.0, length_mm, nz + 1)
    ring = np.stack([radius_mm * np.cos(ang), radius_mm * np.sin(ang)], axis=1)
    verts = np.concatenate([np.column_stack([ring, np.full(nt, zi)]) for zi in z])
    verts = np.vstack([verts, [0.0, 0.0, 0.0], [0.0, 0.0, length_mm]])
    c0, c1 = len(verts) - 2, len(verts) - 1
    tris = []
    for i in range(nz):
        for j in range(nt):
            a = i * nt + j
            b = i * nt + (j + 1) % nt
            c = a + nt
            d = b + nt
            tris.append((a, b, d))  # counter-clockwise seen from outside: normal outward
            tris.append((a, d, c))
    wall = len(tris)
    for j in range(nt):
        tris.append((c0, (j + 1) % nt, j))  # bottom cap, normal -z
    top = nz * nt
    for j in range(nt):
        tris.append((c1, top + j, top + (j + 1) % nt))  # top cap, normal +z
    tris = np.array(tris, dtype=np.int64)
    caps = np.zeros(len(tris), dtype=bool)
    caps[wall:] = True
    return Anatomy(vertices=verts, faces=tris, cap_faces=caps, name=f"capped_tube_{len(tris)}",
                   landmarks={"descending_aorta": [[0.0, 0.0, 0.1 * length_mm]]})


def icosphere(subdivisions: int = 3, radius_mm: float = 10.0) -> Anatomy:
    """A closed sphere (no caps) from trimesh's icosphere, scaled to radius_mm."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius_mm)
    return Anatomy(vertices=m.vertices, faces=m.faces, name=f"icosphere_{subdivisions}")
