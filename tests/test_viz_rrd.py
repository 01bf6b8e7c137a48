"""RunLogger writes a readable .rrd with the documented entity paths; logging is cheap to
call and honours its subsampling settings."""

import os
import shutil
import subprocess

import numpy as np
import pytest

from navigator.viz import RunLogger, covariance_ellipsoid, rrd_entity_paths


class _Anat:
    vertices = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float)
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    cap_faces = np.array([False, False, False, True])
    landmarks = {"LCCA": np.array([[1.0, 1.0, 8.0]]), "descending_aorta": np.array([[1.0, 1, 1]])}


def _log_run(path, n=6, **kw):
    img = np.random.default_rng(0).integers(0, 255, (128, 128), dtype=np.uint8)
    with RunLogger(path, **kw) as lg:
        lg.log_anatomy(_Anat())
        nodes = [{"point": [i, 0, 0], "primitive": p} for i, p in
                 enumerate(["start", "glide", "rebound", "launch"])]
        lg.log_plan(nodes, tree_points=np.random.rand(8, 3), tree_parents=[-1, 0, 1, 1, 2, 3, 4, 5])
        for k in range(n):
            t = 0.1 * k
            lg.log_frame(t, img, detection={"found": True, "tip_px": [60, 60],
                                            "centerline_px": [[10, 10], [60, 60]]},
                         plan_px=np.array([[10, 10], [40, 40], [70, 70]]), frame=k,
                         truth_px=np.array([[11, 11], [61, 61]]))
            lg.log_tip(t, [1, 2, 3], np.diag([1.0, 0.5, 0.2]), frame=k)
            lg.log_true_wire(t, np.random.rand(5, 3), np.random.rand(4, 3), frame=k)
            lg.log_scalars(t, {"error/tracking_mm": 0.2, "error/missing": None}, frame=k)
            lg.log_latency(t, {"segment": 12.0, "total": 20.0}, frame=k)
            lg.log_axes(t, {"guidewire_insertion_mm": k}, {"guidewire_insertion_mm": k + 1}, frame=k)
            lg.log_state(t, f"step {k}", "warn" if k == 3 else "INFO", frame=k)
    return lg


EXPECTED = {
    "/world/anatomy", "/world/landmarks", "/world/plan/path", "/world/plan/nodes",
    "/world/plan/tree", "/world/tip/estimate", "/world/tip/covariance", "/world/truth/guidewire",
    "/world/truth/catheter", "/world/truth/tip", "/fluoro/image", "/fluoro/wire", "/fluoro/tip",
    "/fluoro/plan", "/fluoro/plan/nodes", "/fluoro/truth", "/metrics/error/tracking_mm",
    "/metrics/latency/segment", "/metrics/latency/total", "/metrics/axes/guidewire_insertion_mm",
    "/metrics/command/guidewire_insertion_mm", "/log",
}


def test_rrd_contains_every_documented_entity_path(tmp_path):
    p = tmp_path / "run.rrd"
    lg = _log_run(p)
    paths = rrd_entity_paths(p)
    assert EXPECTED <= paths
    assert "/metrics/error/missing" not in paths  # None values are skipped
    from rerun.chunk import RrdReader

    assert RrdReader(str(p)).blueprints(), "the default blueprint is not in the file"
    assert set(lg.stats()) >= {"log_frame", "log_tip", "log_scalars", "log_state"}


def _image_rows(path):
    from rerun.chunk import RrdReader

    return sum(c.num_rows for c in RrdReader(str(path)).stream()
               if str(c.entity_path) == "/fluoro/image")


def test_image_every_k_logs_every_kth_frame_image_only(tmp_path):
    _log_run(tmp_path / "all.rrd", n=6, image_every=1)
    _log_run(tmp_path / "third.rrd", n=6, image_every=3)
    assert _image_rows(tmp_path / "all.rrd") == 6
    assert _image_rows(tmp_path / "third.rrd") == 2


@pytest.mark.skipif(shutil.which("rerun", path=os.path.dirname(os.sys.executable)) is None,
                    reason="the rerun CLI is not in this venv")
def test_rerun_cli_verifies_the_written_file(tmp_path):
    p = tmp_path / "run.rrd"
    _log_run(p, jpeg_quality=None, image_scale=1)
    exe = shutil.which("rerun", path=os.path.dirname(os.sys.executable))
    env = dict(os.environ, RERUN_ANALYTICS="0", HOME=str(tmp_path))
    r = subprocess.run([exe, "rrd", "verify", str(p)], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr


def test_disabled_logger_writes_nothing_and_accepts_every_call(tmp_path):
    lg = _log_run(None)  # no path and no address: disabled
    assert not lg.enabled and lg.stats() == {}
    assert list(tmp_path.iterdir()) == []


def test_covariance_ellipsoid_reconstructs_the_covariance():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3))
    cov = A @ A.T + 0.1 * np.eye(3)
    half, q = covariance_ellipsoid(cov, n_sigma=1.0)
    x, y, z, w = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(R @ np.diag(half ** 2) @ R.T, cov, atol=1e-9)


KILLED_LOGGER = """
import sys, time
from navigator.viz import RunLogger
lg = RunLogger(sys.argv[1])
for k in range(40):
    lg.log_scalars(0.1 * k, {"error/tracking_mm": 0.01 * k})
lg.flush()
print("flushed", flush=True)
time.sleep(60)
"""


def test_rrd_of_a_killed_run_still_reads_everything_flushed(tmp_path):
    import signal
    import sys
    import warnings

    from rerun.chunk import RrdReader

    p = tmp_path / "killed.rrd"
    env = dict(os.environ, RERUN_ANALYTICS="0")
    proc = subprocess.Popen([sys.executable, "-c", KILLED_LOGGER, str(p)], env=env,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "flushed"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no footer: rerun warns and scans the whole file
        rows = sum(c.num_rows for c in RrdReader(str(p)).stream()
                   if str(c.entity_path) == "/metrics/error/tracking_mm")
    assert rows == 40
