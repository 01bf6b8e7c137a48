"""Recordings: what is written is read back exactly; bad or partial files are handled."""

import json
import warnings

import cv2
import numpy as np
import pytest

from navigator.errors import InputError
from navigator.recording import (
    Recording,
    RecordingWriter,
    anatomy_reference,
    anatomy_sha256,
    check_anatomy,
    open_recording_source,
    read_jsonl,
)


def _img8(i, shape=(48, 64)):
    rng = np.random.default_rng(i)
    return rng.integers(0, 256, size=shape, dtype=np.uint8)


def _img16(i, shape=(40, 30)):
    rng = np.random.default_rng(100 + i)
    return rng.integers(0, 65536, size=shape, dtype=np.uint16)


class _Anat:
    def __init__(self, v, f, name="cube"):
        self.vertices, self.faces, self.name, self.source = v, f, name, ""


@pytest.mark.parametrize("background", [True, False])
def test_recording_round_trip_is_lossless_for_8_and_16_bit_frames_and_events(tmp_path, background):
    rec_dir = tmp_path / "rec"
    session = {"target": "RCCA", "plan": {"nodes": [{"point": [0, 0, 0], "primitive": "start"}]},
               "calibration": {"K": np.eye(3)}, "registration": None}
    frames = {0: _img8(0), 1: _img16(1), 2: _img8(2, (48, 64, 3))}
    with RecordingWriter(rec_dir, session, background=background) as w:
        for i, img in frames.items():
            rel = w.write_frame(i, 0.1 * i, img)
            assert rel == f"frames/{i:06d}.png"
            w.append_event({"kind": "frame", "index": i, "t": 0.1 * i, "frame": rel,
                            "detection": {"found": True, "tip_px": np.array([1.5, 2.5])}})
        w.append_event({"kind": "decision", "decision": "continue", "value": np.float32(0.25)})
        w.update_session({"registration": {"R": np.eye(3), "t": [1.0, 2.0, 3.0]}})
    rec = Recording.open(rec_dir)
    assert rec.session["target"] == "RCCA"
    assert rec.session["registration"]["t"] == [1.0, 2.0, 3.0]
    assert rec.session["format"] == "navigator-recording"
    got = list(rec.frames())
    assert [g[0] for g in got] == [0, 1, 2]
    for idx, ts, img in got:
        assert ts == pytest.approx(0.1 * idx)
        assert img.dtype == frames[idx].dtype
        np.testing.assert_array_equal(img, frames[idx])
    ev = rec.events()
    assert [e["kind"] for e in ev] == ["frame", "frame", "frame", "decision"]
    assert [e["seq"] for e in ev] == [0, 1, 2, 3]
    assert ev[0]["detection"]["tip_px"] == [1.5, 2.5]
    assert ev[3]["value"] == 0.25
    assert set(rec.frame_events()) == {0, 1, 2}


def test_reader_skips_a_torn_last_event_line_with_a_warning(tmp_path):
    with RecordingWriter(tmp_path / "r", {}) as w:
        for i in range(3):
            w.append_event({"kind": "frame", "index": i})
    p = tmp_path / "r" / "events.jsonl"
    with open(p, "a") as fh:
        fh.write('{"kind": "frame", "index": 3, "detec')  # the writer died mid-line
    with pytest.warns(UserWarning, match="torn"):
        rec = Recording.open(tmp_path / "r")
    assert [e["index"] for e in rec.events()] == [0, 1, 2]


def test_reader_rejects_a_corrupt_line_in_the_middle_naming_the_line(tmp_path):
    p = tmp_path / "events.jsonl"
    p.write_text('{"a": 1}\nnot json\n{"a": 2}\n')
    with pytest.raises(InputError, match="line 2"):
        read_jsonl(p)


def test_writer_refuses_to_overwrite_an_existing_recording(tmp_path):
    RecordingWriter(tmp_path / "r", {}).close()
    with pytest.raises(InputError, match="already holds a recording"):
        RecordingWriter(tmp_path / "r", {})


def test_writer_refuses_float_frames_rather_than_recording_them_lossily(tmp_path):
    with RecordingWriter(tmp_path / "r", {}, background=False) as w:
        with pytest.raises(InputError, match="uint8/uint16"):
            w.write_frame(0, 0.0, np.zeros((4, 4), np.float32))


def test_user_assembled_folder_of_tiff_and_png_frames_reads_in_natural_order(tmp_path):
    d = tmp_path / "user"
    d.mkdir()
    imgs = {}
    for i, name in enumerate(["img2.png", "img10.tif", "img1.png"]):
        imgs[name] = _img8(i)
        cv2.imwrite(str(d / name), imgs[name])
    (d / "session.json").write_text(json.dumps({"plan": {"nodes": []}, "frames": {"fps": 10}}))
    rec = Recording.open(d)
    got = list(rec.frames())
    assert [fe.path.name for fe in rec.frame_entries] == ["img1.png", "img2.png", "img10.tif"]
    assert [t for _, t, _ in got] == pytest.approx([0.0, 0.1, 0.2])
    np.testing.assert_array_equal(got[2][2], imgs["img10.tif"])
    assert rec.events() == []


def test_open_without_session_json_says_what_is_missing(tmp_path):
    with pytest.raises(InputError, match="session.json"):
        Recording.open(tmp_path)


def test_recording_source_yields_frames_with_index_meta_then_end(tmp_path):
    with RecordingWriter(tmp_path / "r", {}) as w:
        for i in range(3):
            w.write_frame(i, 1.0 + i, _img8(i))
            w.append_event({"kind": "frame", "index": i, "t": 1.0 + i, "decision": f"d{i}"})
    with open_recording_source(tmp_path / "r") as src:
        out = [src.read() for _ in range(4)]
    assert [f.meta["index"] for f in out[:3]] == [0, 1, 2]
    assert [f.timestamp for f in out[:3]] == [1.0, 2.0, 3.0]
    assert out[1].meta["event"]["decision"] == "d1"
    np.testing.assert_array_equal(out[2].image, _img8(2))
    assert out[3].kind == "end"


def test_anatomy_hash_detects_a_different_mesh(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    f = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    ref = anatomy_reference(_Anat(v, f), spec="tetra")
    assert ref["sha256"] == anatomy_sha256(v.copy(), f.copy())
    check_anatomy({"anatomy": ref}, _Anat(v, f))  # same mesh: fine
    v2 = v.copy()
    v2[3, 2] += 1e-9
    with pytest.raises(InputError, match="does not match"):
        check_anatomy({"anatomy": ref}, _Anat(v2, f))


def _tetra_anatomy():
    from navigator.anatomy.model import Anatomy

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) * 30.0 + 0.1 / 3
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return Anatomy(v, f, {"start": [[1.0, 1.0, 1.0]], "RCCA": [[2.0, 2.0, 2.0], [3, 3, 3]]},
                   np.array([False, False, True, False]), "tetra", "test:tetra")


def test_a_recording_keeps_its_exact_mesh_and_replay_loads_that_copy(tmp_path):
    """The phantom named in the session (classic) is not the recorded mesh: the copy wins,
    bit for bit, with its caps, landmarks, name and source."""
    from navigator.recording import recorded_anatomy

    a = _tetra_anatomy()
    with RecordingWriter(tmp_path / "r", {"anatomy": anatomy_reference(a, spec="classic")},
                         anatomy=a) as w:
        w.write_frame(0, 0.0, _img8(0))
    rec = Recording.open(tmp_path / "r")
    assert rec.session["anatomy"]["file"] == "anatomy.npz"
    b = recorded_anatomy(rec.session, rec.dir)
    assert b.vertices.tobytes() == a.vertices.tobytes()
    np.testing.assert_array_equal(b.faces, a.faces)
    np.testing.assert_array_equal(b.cap_faces, a.cap_faces)
    assert {k: v.tolist() for k, v in b.landmarks.items()} == {
        k: v.tolist() for k, v in a.landmarks.items()}
    assert (b.name, b.source) == ("tetra", "test:tetra")
    assert not list((tmp_path / "r").glob(".*.tmp"))


def test_a_damaged_or_missing_mesh_copy_is_reported_or_falls_back_to_the_spec(tmp_path):
    from navigator.recording import recorded_anatomy

    a = _tetra_anatomy()
    with RecordingWriter(tmp_path / "r", {"anatomy": anatomy_reference(a, spec="classic")},
                         anatomy=a):
        pass
    rec = Recording.open(tmp_path / "r")
    (rec.dir / "anatomy.npz").write_bytes(b"PK\x03\x04 torn")
    with pytest.raises(InputError, match="anatomy.npz: not a readable recorded anatomy"):
        recorded_anatomy(rec.session, rec.dir)
    (rec.dir / "anatomy.npz").unlink()  # without it: the spec, checked against the hash
    with pytest.raises(InputError, match="does not match the recording"):
        recorded_anatomy(rec.session, rec.dir)


def test_frame_listed_nowhere_but_present_under_its_final_name_is_still_read(tmp_path):
    with RecordingWriter(tmp_path / "r", {}) as w:
        w.write_frame(0, 0.0, _img8(0))
    # simulate a crash between os.replace of frame 1 and its frames.jsonl line
    cv2.imwrite(str(tmp_path / "r" / "frames" / "000001.png"), _img8(1))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rec = Recording.open(tmp_path / "r")
    assert [i for i, _, _ in rec.frames()] == [0, 1]


@pytest.mark.parametrize("background", [True, False])
def test_a_second_planes_frames_are_kept_apart_from_the_main_planes(tmp_path, background):
    """plane "b" frames go to frames_b/ with their own index, losslessly; the main plane's
    frames and count are untouched; one renamed into place but never indexed (a crash)
    is still listed, a recording without any has none."""
    with RecordingWriter(tmp_path / "r", {}, background=background) as w:
        w.write_frame(0, 0.0, _img8(0))
        assert w.write_frame(7, 0.25, _img16(7), plane="b") == "frames_b/000007.png"
        w.write_frame(1, 0.5, _img8(1))
        w.flush()
        assert w.n_frames_written == 2
    cv2.imwrite(str(tmp_path / "r" / "frames_b" / "000009.png"), _img8(9))
    rec = Recording.open(tmp_path / "r")
    assert [i for i, _, _ in rec.frames()] == [0, 1]
    b = rec.plane_b_frames()
    assert sorted(b) == [7, 9] and b[7].timestamp == 0.25 and np.isnan(b[9].timestamp)
    np.testing.assert_array_equal(cv2.imread(str(b[7].path), cv2.IMREAD_UNCHANGED), _img16(7))
    with RecordingWriter(tmp_path / "one", {}) as w:
        w.write_frame(0, 0.0, _img8(0))
    assert Recording.open(tmp_path / "one").plane_b_frames() == {}
    assert not (tmp_path / "one" / "frames_b").exists()


def test_frame_event_serialises_detections_and_drops_empty_fields(tmp_path):
    from navigator.recording import frame_event

    class Det:
        def to_dict(self):
            return {"found": True, "tip_px": [3.0, 4.0], "centerline_px": [[0.0, 0.0], [3.0, 4.0]]}

    ev = frame_event(7, 0.35, frame="frames/000007.png", detection=Det(), node_index=2,
                     truth={"guidewire_tip": np.array([1.0, 2.0, 3.0])})
    assert ev["kind"] == "frame" and ev["detection"]["tip_px"] == [3.0, 4.0]
    assert "tracker" not in ev and ev["plan_id"] == 0 and ev["node_index"] == 2
    with RecordingWriter(tmp_path / "r", {}) as w:
        w.append_event(ev)
    back = Recording.open(tmp_path / "r").frame_events()[7]
    assert back["truth"]["guidewire_tip"] == [1.0, 2.0, 3.0]
