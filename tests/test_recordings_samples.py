"""The sample recordings shipped in recordings/ stay readable, analysable and replayable."""

from pathlib import Path

import pytest

from navigator.analysis.cli import run_analysis
from navigator.recording import Recording
from navigator.replay import replay

SAMPLES = sorted(p for p in (Path(__file__).resolve().parents[1] / "recordings").iterdir()
                 if (p / "session.json").exists())


def test_every_phantom_has_a_small_sample_recording():
    phantoms = {Recording.open(p).session["anatomy"]["spec"] for p in SAMPLES}
    assert phantoms == {"classic", "bovine", "vertebral"}
    total = sum(f.stat().st_size for p in SAMPLES for f in p.rglob("*") if f.is_file())
    assert total < 20e6


@pytest.mark.parametrize("sample", SAMPLES, ids=[p.name for p in SAMPLES])
def test_sample_recording_analyses_and_replays_to_the_same_decisions(sample, tmp_path):
    rec = Recording.open(sample)
    assert len(list(rec.frames())) > 0
    out = run_analysis([sample], out=tmp_path)
    assert out.summary["pooled"]["recordings"] == 1
    rep = replay(sample)
    assert rep["decisions"] > 0 and rep["differences"] == []


def test_a_recording_made_before_a_rule_existed_replays_with_that_rule_off():
    """Limits a recording's configuration does not name were not applied when it was made."""
    import math

    from navigator.loop import LoopLimits
    from navigator.replay import _limits

    old = _limits({"configuration": {"limits": {"correct_mm": 2.5, "tip_lost_s": None}}})
    assert old.wrong_branch_mm == math.inf and old.correct_mm == 2.5
    assert old.goal_stall_mm == math.inf
    assert old.tip_lost_s == math.inf
    assert _limits({}).wrong_branch_mm == LoopLimits().wrong_branch_mm
    # goal_mm was recorded as None (unused) before the along-route goal test: off
    assert _limits({"configuration": {"limits": {"goal_mm": None}}}).goal_mm == math.inf
