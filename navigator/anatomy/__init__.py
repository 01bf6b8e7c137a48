"""Patient anatomy: vessel lumen meshes (mm, LPS) with landmarks, phantoms and regions.

`load(spec, annotations=None, units="mm", faces=None) -> Anatomy` and
`save(anatomy, path) -> list[Path]`; see `navigator.anatomy.io`.
"""

from navigator.anatomy.io import inspect, load, save
from navigator.anatomy.model import LABELS, TARGETS, Anatomy, canonical_label

__all__ = ["Anatomy", "LABELS", "TARGETS", "canonical_label", "inspect", "load", "save"]
