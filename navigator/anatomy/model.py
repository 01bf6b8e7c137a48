"""The patient's vessel lumen: a triangle surface in millimetres plus named landmarks.

Conventions shared by every stage:
- `vertices` (V, 3) float64 mm, `faces` (F, 3) int64, wound so that face normals point
  OUT of the lumen (into the wall): a closed lumen has positive signed volume.
- `cap_faces` (F,) bool marks faces that close an open vessel end (an inlet or outlet
  port). They keep the surface watertight for inside tests, but a ray that reaches one has
  left the anatomy (it hits nothing) and no surface sample or tree node lies on one.
- `face_adjacency[f, k]` is the face across edge k of face f, the edge from
  `faces[f, k]` to `faces[f, (k + 1) % 3]`; -1 where the edge is open.
- `landmarks` maps a canonical label (see `LABELS`) to an (N, 3) array of points in mm
  (one point, or several along a branch, in order). `start` (the wire's start) and
  `common_origin` (on the aorta's centerline where the BCA and the LCCA leave it through
  one ostium: a bovine-type arch) lie inside the lumen, unseen in a frame: `UNSEEN`, never
  registration landmarks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

# Canonical spelling of the label vocabulary; matching is case-insensitive.
LABELS = (
    "ascending_aorta",
    "descending_aorta",
    "BCA",
    "LCCA",
    "RCCA",
    "LSA",
    "RSA",
    "vertebral",
    "common_origin",
    "start",
)
UNSEEN = ("start", "common_origin")  # marks inside the lumen, not landmarks to register by
TARGETS = ("LCCA", "RCCA")


def canonical_label(label: str) -> str | None:
    """The canonical spelling of `label`, or None when it is not in the vocabulary."""
    lowered = label.strip().lower()
    for known in LABELS:
        if known.lower() == lowered:
            return known
    return None


def face_adjacency(faces: np.ndarray) -> np.ndarray:
    """(F, 3) int64: the face across each edge k = (faces[f,k], faces[f,(k+1)%3]), -1 if open.

    A non-manifold edge (more than two faces) pairs the first two faces found and leaves
    the others open.
    """
    faces = np.asarray(faces, dtype=np.int64)
    n = len(faces)
    a = faces.reshape(-1)
    b = faces[:, [1, 2, 0]].reshape(-1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    order = np.lexsort((hi, lo))
    lo_s, hi_s = lo[order], hi[order]
    same = (lo_s[1:] == lo_s[:-1]) & (hi_s[1:] == hi_s[:-1])
    adj = np.full(3 * n, -1, dtype=np.int64)
    idx = np.nonzero(same)[0]
    # skip a pair whose first half is already paired with its predecessor (non-manifold)
    if len(idx):
        keep = np.ones(len(idx), dtype=bool)
        keep[1:] = idx[1:] != idx[:-1] + 1
        idx = idx[keep]
    e0, e1 = order[idx], order[idx + 1]
    adj[e0] = e1 // 3
    adj[e1] = e0 // 3
    return adj.reshape(n, 3)


@dataclass(frozen=True, eq=False)
class Anatomy:
    """A vessel lumen surface (mm) with landmarks; see the module docstring for conventions."""

    vertices: np.ndarray
    faces: np.ndarray
    landmarks: dict[str, np.ndarray] = field(default_factory=dict)
    cap_faces: np.ndarray | None = None
    name: str = ""
    source: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "vertices", np.ascontiguousarray(self.vertices, dtype=np.float64))
        object.__setattr__(self, "faces", np.ascontiguousarray(self.faces, dtype=np.int64))
        caps = (np.zeros(len(self.faces), dtype=bool) if self.cap_faces is None
                else np.asarray(self.cap_faces, dtype=bool))
        if caps.shape != (len(self.faces),):
            raise ValueError(f"cap_faces has shape {caps.shape}, expected ({len(self.faces)},)")
        object.__setattr__(self, "cap_faces", caps)
        marks = {k: np.atleast_2d(np.asarray(v, dtype=np.float64)) for k, v in self.landmarks.items()}
        object.__setattr__(self, "landmarks", marks)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @cached_property
    def triangles(self) -> np.ndarray:
        """(F, 3, 3) float64 mm: the corner coordinates of each face."""
        return self.vertices[self.faces]

    @cached_property
    def _cross(self) -> np.ndarray:
        t = self.triangles
        return np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])

    @cached_property
    def face_areas(self) -> np.ndarray:
        """(F,) float64 mm^2."""
        return 0.5 * np.linalg.norm(self._cross, axis=1)

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(F, 3) unit normals pointing out of the lumen (zero for degenerate faces)."""
        c = self._cross
        norm = np.linalg.norm(c, axis=1, keepdims=True)
        return np.divide(c, norm, out=np.zeros_like(c), where=norm > 0)

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """(V, 3) unit normals out of the lumen at the corners: the area-weighted mean of
        their faces' normals (zero at a corner of degenerate faces only)."""
        n = np.zeros_like(self.vertices)
        for k in range(3):
            np.add.at(n, self.faces[:, k], self._cross)
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)

    @cached_property
    def face_centers(self) -> np.ndarray:
        """(F, 3) float64 mm: face centroids."""
        return self.triangles.mean(axis=1)

    @cached_property
    def face_adjacency(self) -> np.ndarray:
        """(F, 3) int64, see `face_adjacency`."""
        return face_adjacency(self.faces)

    @cached_property
    def signed_volume(self) -> float:
        """mm^3; positive when normals point out of the lumen (meaningful when closed)."""
        t = self.triangles
        return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)

    @cached_property
    def wall_faces(self) -> np.ndarray:
        """(F,) bool: faces of the vessel wall (not caps)."""
        return ~self.cap_faces

    def landmark(self, label: str) -> np.ndarray:
        """(N, 3) mm points of a canonical label; KeyError naming what is present."""
        key = canonical_label(label) or label
        if key not in self.landmarks:
            raise KeyError(f"no landmark {label!r}; present: {sorted(self.landmarks)}")
        return self.landmarks[key]
