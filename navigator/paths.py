"""Where the default rig's calibration files live (one place for every stage)."""

from __future__ import annotations

import os
from pathlib import Path

REPO_CALIBRATION = Path(__file__).resolve().parents[1] / "calibration"


def calibration_file(name: str) -> Path:
    """calibration/<name>: in $NAVIGATOR_CALIBRATION when set, else the repository's
    top-level calibration/ beside the package (installed from a clone, `pip install -e .`)."""
    base = os.environ.get("NAVIGATOR_CALIBRATION")
    return (Path(base) if base else REPO_CALIBRATION) / name
