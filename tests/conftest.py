"""Test-wide settings: headless, no analytics, nothing written to the home directory."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("RERUN_ANALYTICS", "0")
