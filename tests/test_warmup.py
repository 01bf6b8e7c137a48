"""The first-run precompile: cold-cache detection and the compile in spawned processes."""

import importlib
import json
import sys

import pytest
from typer.testing import CliRunner

from navigator import warmup
from navigator.app import RunConfig
from navigator.cli import build_app
from navigator.errors import InputError

KERNEL_MODULE = '''
from numba import njit


@njit(cache=True)
def kernel(x):
    return 2.0 * x


def warm():
    kernel(1.0)


def broken():
    raise ValueError("no such kernel")
'''


@pytest.fixture
def cheap_group(tmp_path, monkeypatch):
    """A module with one cached kernel whose numba cache lives in `tmp_path`, standing in for
    the loop's kernels; spawned processes find it through sys.path."""
    (tmp_path / "navigator_warmup_probe.py").write_text(KERNEL_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    mod = importlib.import_module("navigator_warmup_probe")
    monkeypatch.setattr(warmup, "_kernels", lambda: [mod.kernel])
    yield mod
    sys.modules.pop("navigator_warmup_probe", None)


def test_precompile_compiles_a_cold_group_in_another_process_once(cheap_group):
    assert warmup.is_cold()
    said = []
    wall = warmup.precompile(say=said.append, jobs=1, groups=(cheap_group.warm,))
    assert wall > 0
    assert len(said) == 2 and "1 core" in said[0]
    assert cheap_group.kernel.signatures == []  # compiled in the child, not here
    assert not warmup.is_cold()                 # ... and its cache is on disk
    assert warmup.precompile(say=said.append, groups=(cheap_group.warm,)) == 0.0
    assert len(said) == 2                       # warm: nothing compiled, nothing said


def test_bench_warmup_times_cold_serial_precompiled_and_cached_runs(cheap_group, monkeypatch):
    monkeypatch.setattr(warmup, "GROUPS", (cheap_group.warm,))
    res = CliRunner().invoke(build_app(), ["bench", "warmup", "--jobs", "1", "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.output)
    assert r["groups"] == ["warm"] and r["jobs"] == 1
    assert min(r["serial_cold_s"], r["precompile_s"], r["run_after_precompile_s"]) > 0
    assert r["first_run_saved_s"] == pytest.approx(
        r["serial_cold_s"] - r["precompile_s"] - r["run_after_precompile_s"])
    assert cheap_group.kernel.signatures == []  # all of it ran in fresh interpreters


def test_a_failing_warm_up_child_says_why(tmp_path):
    with pytest.raises(RuntimeError, match="ZeroDivisionError"):
        warmup._timed_child("1 / 0", [], 1, str(tmp_path))


def test_a_failing_group_is_reported_and_does_not_stop_the_run(cheap_group):
    said = []
    warmup.precompile(say=said.append, jobs=1, groups=(cheap_group.broken, cheap_group.warm))
    assert "broken: ValueError: no such kernel" in said[-1]
    assert not warmup.is_cold()  # the other group still compiled


def test_an_unreadable_cache_counts_as_cold(monkeypatch):
    monkeypatch.setattr(warmup, "_kernels", lambda: [object()])
    assert warmup.is_cold()


def test_the_loop_kernels_have_a_disk_cache_to_check():
    for disp in warmup._kernels():
        assert callable(disp._cache._cache_file._load_index)


def test_the_warm_up_groups_run_in_process():
    for group in warmup.GROUPS:
        group()
    assert not warmup.is_cold()


@pytest.mark.parametrize("cfg, message", [
    (RunConfig(source="sim", robot="none"), "needs --robot sim"),
    (RunConfig(source="video:run.mp4", robot="none"), "needs --landmarks"),
])
def test_a_run_that_cannot_start_is_refused_before_any_work(cfg, message):
    with pytest.raises(InputError, match=message):
        cfg.check()
