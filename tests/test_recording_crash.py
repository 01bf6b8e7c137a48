"""A writer killed with SIGKILL mid-run leaves a recording whose complete parts all read."""

import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings

import numpy as np
import pytest

from navigator.recording import Recording, read_image, read_jsonl

CHILD = textwrap.dedent("""
    import sys, numpy as np
    from navigator.recording import RecordingWriter
    w = RecordingWriter(sys.argv[1], {"target": "LCCA"}, background=(sys.argv[2] == "bg"))
    i = 0
    while True:  # until killed
        img = np.random.default_rng(i).integers(0, 65536, size=(256, 256), dtype=np.uint16)
        w.write_frame(i, 0.05 * i, img)
        if i % 3 == 0:  # a biplane's second plane, at its looks
            w.write_frame(i // 3, 0.05 * i, img[::-1].copy(), plane="b")
        # a big event so that the kill often lands in the middle of a line
        w.append_event({"kind": "frame", "index": i, "t": 0.05 * i,
                        "detection": {"centerline_px": np.random.rand(3000, 2) * 1000}})
        i += 1
""")


def _expected(i):
    return np.random.default_rng(i).integers(0, 65536, size=(256, 256), dtype=np.uint16)


@pytest.mark.parametrize("mode", ["bg", "sync"])
def test_sigkill_mid_run_leaves_every_completed_frame_and_event_readable(tmp_path, mode):
    rec_dir = tmp_path / "rec"
    env = dict(os.environ, RERUN_ANALYTICS="0")
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(rec_dir), mode], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                pytest.fail(f"writer died on its own: {proc.stderr.read().decode()[-2000:]}")
            idx = rec_dir / "frames.jsonl"
            if idx.exists() and idx.read_bytes().count(b"\n") >= 6:
                break
            time.sleep(0.02)
        else:
            pytest.fail("writer made no progress in 60 s")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a torn tail is expected and allowed
        rec = Recording.open(rec_dir)
        listed = read_jsonl(rec_dir / "frames.jsonl")
        frames = list(rec.frames())
        b = rec.plane_b_frames()
        listed_b = read_jsonl(rec_dir / "frames_b.jsonl")
    assert rec.session["target"] == "LCCA"
    assert len(listed) >= 6
    got = {i: img for i, _, img in frames}
    # every frame whose write completed (listed, or under its final name) reads back exactly
    on_disk = sorted(int(p.stem) for p in (rec_dir / "frames").glob("[0-9]*.png"))
    assert set(e["index"] for e in listed) <= set(on_disk)
    assert sorted(got) == on_disk
    for i in on_disk:
        np.testing.assert_array_equal(got[i], _expected(i))
    # so does every frame of plane B
    on_disk_b = sorted(int(p.stem) for p in (rec_dir / "frames_b").glob("[0-9]*.png"))
    assert on_disk_b and sorted(b) == on_disk_b
    assert set(e["index"] for e in listed_b) <= set(on_disk_b)
    for j in on_disk_b:
        np.testing.assert_array_equal(read_image(b[j].path), _expected(3 * j)[::-1])
    # events parse up to the torn line: consecutive, complete, none missing before the tail
    ev = rec.events()
    assert [e["index"] for e in ev] == list(range(len(ev)))
    assert all(len(e["detection"]["centerline_px"]) == 3000 for e in ev)
    assert len(ev) >= len(listed) - 1
