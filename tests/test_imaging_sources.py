"""Frame sources: files, DICOM, live capture with a vanishing device, the simulator."""

import threading
import time

import cv2
import numpy as np
import pytest

from navigator.errors import InputError
from navigator.imaging.sources import Frame, LiveCaptureSource, SourceEvent, open_source


def _frames(n=5, h=64, w=80, dtype=np.uint8):
    top = 255 if dtype == np.uint8 else 65535
    out = []
    for k in range(n):
        img = np.zeros((h, w), dtype)
        img[:, :] = (np.arange(w)[None, :] * 3 + k * 11) % (top // 2)
        out.append(img)
    return out


def _write_video(path, frames, fourcc="FFV1", fps=10.0):
    h, w = frames[0].shape
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h), isColor=True)
    assert vw.isOpened()
    for f in frames:
        vw.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    vw.release()


def test_ffv1_mkv_reads_back_lossless_grey_frames_with_timestamps(tmp_path):
    frames = _frames()
    _write_video(tmp_path / "a.mkv", frames, fps=10.0)
    with open_source(f"video:{tmp_path / 'a.mkv'}") as src:
        got = list(src.frames())
    assert len(got) == len(frames)
    for k, (f, g) in enumerate(zip(frames, got)):
        assert g.image.ndim == 2
        np.testing.assert_array_equal(f, g.image)
        assert g.timestamp == pytest.approx(k / 10.0)


def test_mp4_video_is_read_as_grey_frames(tmp_path):
    frames = _frames(4, 64, 64)
    _write_video(tmp_path / "a.mp4", frames, fourcc="mp4v")
    with open_source(f"video:{tmp_path / 'a.mp4'}") as src:
        got = list(src.frames())
    assert len(got) == 4 and got[0].image.shape == (64, 64)


def test_truncated_video_gives_events_not_exceptions(tmp_path):
    frames = _frames(30, 64, 80)
    _write_video(tmp_path / "full.avi", frames, fourcc="MJPG")
    data = (tmp_path / "full.avi").read_bytes()
    bad = tmp_path / "cut.avi"
    bad.write_bytes(data[: len(data) // 2] + b"\x00garbage" * 50)
    src = open_source(f"video:{bad}")
    items = [src.read() for _ in range(40)]
    src.close()
    frames_read = [i for i in items if isinstance(i, Frame)]
    events = [i for i in items if isinstance(i, SourceEvent)]
    assert 0 < len(frames_read) < 30
    assert events and events[-1].kind == "end"
    assert any(e.kind == "corrupt" for e in events)       # the truncation is reported


def test_image_folder_keeps_16_bit_and_sorts_names(tmp_path):
    frames = _frames(3, dtype=np.uint16)
    for k, f in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"f{2 - k:02d}.png"), f)       # written in reverse order
    (tmp_path / "broken.png").write_bytes(b"not a png")
    with open_source(f"images:{tmp_path}") as src:
        items = [src.read() for _ in range(5)]
    assert isinstance(items[0], SourceEvent) and items[0].kind == "corrupt"      # broken.png sorts first
    got = [i for i in items if isinstance(i, Frame)]
    assert [g.image.dtype for g in got] == [np.uint16] * 3
    np.testing.assert_array_equal(got[0].image, frames[2])                        # f00 first
    assert items[-1].kind == "end"


def _xa_dataset(frames, spacing=True, frame_time=True):
    import pydicom
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, XRayAngiographicImageStorage, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = XRayAngiographicImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = pydicom.Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = XRayAngiographicImageStorage
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "XA"
    arr = np.stack(frames)
    ds.NumberOfFrames = len(frames)
    ds.Rows, ds.Columns = arr.shape[1:]
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = 16 if arr.dtype == np.uint16 else 8
    ds.BitsStored = ds.BitsAllocated
    ds.HighBit = ds.BitsStored - 1
    ds.PixelRepresentation = 0
    if frame_time:
        ds.FrameTime = 66.7
    if spacing:
        ds.ImagerPixelSpacing = [0.3, 0.3]
        ds.DistanceSourceToDetector = 1100
        ds.DistanceSourceToPatient = 750
    ds.PixelData = arr.tobytes()
    return ds


def test_multiframe_xa_dicom_gives_frames_frame_time_and_pixel_spacing(tmp_path):
    frames = _frames(4, dtype=np.uint16)
    ds = _xa_dataset(frames)
    ds.save_as(tmp_path / "cine.dcm", enforce_file_format=True)
    with open_source(f"dicom:{tmp_path / 'cine.dcm'}") as src:
        got = list(src.frames())
        assert src.mm_per_px() == pytest.approx(0.3 * 750 / 1100)
    assert len(got) == 4
    np.testing.assert_array_equal(got[2].image, frames[2])
    assert got[1].timestamp == pytest.approx(0.0667)
    assert got[0].meta["pixel_spacing_mm"] == [0.3, 0.3]
    assert "PositionerPrimaryAngle" in got[0].meta["missing"]


def test_rle_compressed_dicom_decodes_and_missing_geometry_is_reported_not_fatal(tmp_path):
    from pydicom.uid import RLELossless

    frames = _frames(3, dtype=np.uint8)
    ds = _xa_dataset(frames, spacing=False, frame_time=False)
    ds.compress(RLELossless)                 # pydicom 3 encodes RLE natively
    ds.save_as(tmp_path / "rle.dcm", enforce_file_format=True)
    with open_source(f"dicom:{tmp_path / 'rle.dcm'}") as src:
        assert src.meta["transfer_syntax"] == str(RLELossless)
        assert {"ImagerPixelSpacing", "FrameTime"} <= set(src.meta["missing"])
        assert src.mm_per_px() is None
        got = list(src.frames())
    assert len(got) == 3
    np.testing.assert_array_equal(got[1].image, frames[1])


def test_jpeg_lossless_dicom_as_real_systems_write_it_decodes_exactly():
    """A vendored JPEG Lossless (process 14) file (tests/data/README.md): decoded by
    pylibjpeg, pixel for pixel what the codec gives, missing geometry reported."""
    import pydicom
    from pathlib import Path

    path = Path(__file__).parent / "data" / "jpeg_lossless_p14.dcm"
    ref = pydicom.dcmread(path)
    assert ref.file_meta.TransferSyntaxUID == "1.2.840.10008.1.2.4.70"
    with open_source(f"dicom:{path}") as src:
        assert src.meta["transfer_syntax"] == "1.2.840.10008.1.2.4.70"
        assert "DistanceSourceToDetector" in src.meta["missing"]
        got = list(src.frames())
    assert len(got) == 1 and got[0].image.shape == (1024, 256)
    np.testing.assert_array_equal(got[0].image, ref.pixel_array)
    assert got[0].image.max() > 0


def test_dicom_with_a_damaged_pixel_stream_reports_corrupt_frames(tmp_path):
    frames = _frames(3, dtype=np.uint8)
    ds = _xa_dataset(frames)
    ds.PixelData = ds.PixelData[: len(ds.PixelData) // 2]       # truncated pixel data
    ds.save_as(tmp_path / "cut.dcm", enforce_file_format=True)
    with open_source(f"dicom:{tmp_path / 'cut.dcm'}") as src:
        items = [src.read() for _ in range(4)]
    assert any(isinstance(i, SourceEvent) and i.kind == "corrupt" for i in items)
    assert items[-1].kind == "end"


class FakeCapture:
    """A capture device that delivers `n` frames, then vanishes until `revive` is set."""

    alive = threading.Event()
    opened = 0

    def __init__(self, n):
        type(self).opened += 1
        self.n, self.k = n, 0

    def isOpened(self):
        return self.alive.is_set()

    def read(self):
        time.sleep(0.005)
        if self.k >= self.n or not self.alive.is_set():
            self.alive.clear()
            return False, None
        self.k += 1
        img = np.full((32, 48, 3), self.k % 256, np.uint8)
        return True, img

    def release(self):
        pass


def test_camera_that_disappears_is_lost_then_reconnected_and_only_new_frames_are_handed_out():
    FakeCapture.alive.set()
    src = LiveCaptureSource(0, capture_factory=lambda target: FakeCapture(20), reconnect_s=0.05)
    try:
        first = src.read(timeout_s=2.0)
        assert isinstance(first, Frame) and first.image.shape == (32, 48)
        deadline = time.monotonic() + 10.0               # the device delivers its frames unread
        while FakeCapture.alive.is_set() and time.monotonic() < deadline:   # ... and dies
            time.sleep(0.01)
        assert not FakeCapture.alive.is_set(), "the fake device never ran out of frames"
        kinds = []
        for _ in range(50):
            item = src.read(timeout_s=0.5)
            kinds.append(item.kind if isinstance(item, SourceEvent) else "frame")
            if kinds[-1] == "lost":
                break
        assert "lost" in kinds
        assert src.dropped > 0                           # stale frames were replaced, not queued
        after = [src.read(timeout_s=0.2) for _ in range(2)]     # at most the last frame, then nothing
        assert isinstance(after[-1], SourceEvent) and after[-1].kind == "timeout"
        FakeCapture.alive.set()                          # the device comes back
        seen = [src.read(timeout_s=2.0) for _ in range(3)]
        assert any(isinstance(i, SourceEvent) and i.kind == "reconnected" for i in seen)
        assert any(isinstance(i, Frame) for i in seen)
        stamps = [i.timestamp for i in seen if isinstance(i, Frame)]
        assert all(s <= time.monotonic() for s in stamps)
    finally:
        src.close()


def test_sim_source_renders_scripted_motion_with_truth():
    from navigator.imaging.sources import SimSource
    from navigator.anatomy.phantoms import build_phantom

    an = build_phantom("classic", 1000)
    src = open_source("sim:classic,target=RCCA,faces=1000", noise="low")
    a, b = src.read(), src.read()
    assert isinstance(a, Frame) and a.image.shape == (1024, 1024)
    assert b.timestamp > a.timestamp and "truth_tip_px" in b.meta
    calls = []

    def tools():
        calls.append(1)
        return np.array([[0.0, 0, 0], [10.0, 0, 10]]), np.zeros((0, 3))

    s2 = SimSource(an, tools=tools, n_frames=1)
    assert isinstance(s2.read(), Frame) and calls
    assert s2.read().kind == "end"


def test_bad_specs_and_missing_files_are_input_errors(tmp_path):
    with pytest.raises(InputError):
        open_source("floppy:0")
    with pytest.raises(InputError, match="not found"):
        open_source(f"video:{tmp_path / 'none.mkv'}")
    with pytest.raises(InputError, match="not found"):
        open_source(f"dicom:{tmp_path / 'none.dcm'}")
    (tmp_path / "junk.dcm").write_bytes(b"junk")
    with pytest.raises(InputError, match="DICOM"):
        open_source(f"dicom:{tmp_path / 'junk.dcm'}")
