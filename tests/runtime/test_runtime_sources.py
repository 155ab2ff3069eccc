"""Frame sources: folders with junk, video files that end, stalling and vanishing cameras."""

from __future__ import annotations

import logging
import threading
import time

import cv2
import numpy as np
import pytest

from runtime.sources import (
    CaptureSource,
    Frame,
    ImageFolderSource,
    SourceError,
    open_source,
)


def _image(value: int, shape=(24, 32, 3)) -> np.ndarray:
    img = np.full(shape, value, np.uint8)
    img[0, 0] = (value + 1) % 256  # not uniform, so a decoder bug that blanks it would show
    return img


def test_image_folder_skips_junk_and_corrupt(tmp_path, caplog):
    for i in (10, 2, 1):
        cv2.imwrite(str(tmp_path / f"frame_{i}.png"), _image(20 * i))
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "frame_5.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    (tmp_path / "frame_6.png").write_bytes(b"")
    (tmp_path / "sub").mkdir()
    with caplog.at_level(logging.INFO, logger="runtime.sources"):
        src = open_source(str(tmp_path))
        frames = list(src)
    assert isinstance(src, ImageFolderSource)
    assert src.skipped_other == 1
    assert [f.path.rsplit("/", 1)[1] for f in frames] == ["frame_1.png", "frame_2.png", "frame_10.png"]
    assert [int(f.image[5, 5, 0]) for f in frames] == [20, 40, 200]
    assert [f.index for f in frames] == [0, 1, 4]  # positions in name order, gaps for skips
    assert all(f.image.shape == (24, 32, 3) and f.image.dtype == np.uint8 for f in frames)
    assert sorted(p.rsplit("/", 1)[1] for p in src.skipped_corrupt) == ["frame_5.png", "frame_6.png"]
    messages = caplog.text
    assert "skipped 1 non-image file" in messages
    assert "frame_5.png: corrupt" in messages and "frame_6.png: empty file" in messages


def test_image_folder_errors(tmp_path):
    with pytest.raises(SourceError, match="holds no images"):
        ImageFolderSource(tmp_path)
    with pytest.raises(SourceError, match="not a camera index, an existing file or folder"):
        open_source(str(tmp_path / "missing"))
    with pytest.raises(SourceError, match="unsupported stream scheme ftp"):
        open_source("ftp://example.com/video")


def test_single_image_file(tmp_path):
    cv2.imwrite(str(tmp_path / "one.jpg"), _image(90))
    frames = list(open_source(str(tmp_path / "one.jpg")))
    assert len(frames) == 1 and frames[0].index == 0


def test_video_file_ends(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (32, 24))
    assert writer.isOpened()
    for i in range(6):
        writer.write(_image(30 * i + 10))
    writer.release()
    with open_source(str(path)) as src:
        assert src.fps == pytest.approx(10.0)
        frames = list(src)
    assert [f.index for f in frames] == list(range(6))
    # JPEG is lossy: compare the brightness, which orders the frames
    assert [round(float(f.image.mean()) / 30) for f in frames] == [0, 1, 2, 3, 4, 5]
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(6) / 10.0, atol=1e-6)


def test_not_a_video(tmp_path):
    path = tmp_path / "clip.mp4"
    path.write_bytes(b"definitely not a video" * 50)
    with pytest.raises(SourceError, match="could not be opened.*FFmpeg"):
        open_source(str(path))


def test_nonexistent_camera_index():
    t0 = time.monotonic()
    with pytest.raises(SourceError, match="camera 97 could not be opened"):
        open_source("97", open_timeout=5.0)
    assert time.monotonic() - t0 < 5.0


def test_unreachable_stream_fails_fast_without_leaking_the_password():
    t0 = time.monotonic()
    with pytest.raises(SourceError, match=r"stream rtsp://\*\*\*@127.0.0.1:1/cam could not be opened") as e:
        open_source("rtsp://admin:hunter2@127.0.0.1:1/cam", open_timeout=5.0)
    assert "hunter2" not in str(e.value)
    assert time.monotonic() - t0 < 5.0


class FakeCapture:
    """A capture that gives `n` frames, then stalls (blocks in read) or disconnects."""

    def __init__(self, n: int, then: str, release_event: threading.Event, start: int = 0):
        self.n, self.then, self.i, self.start = n, then, 0, start
        self.release_event = release_event
        self.released = False

    def isOpened(self) -> bool:
        return True

    def get(self, prop: int) -> float:
        return 30.0 if prop == cv2.CAP_PROP_FPS else -1.0

    def read(self):
        if self.i < self.n:
            self.i += 1
            return True, _image(self.start + self.i)
        if self.then == "stall":
            self.release_event.wait()  # like a USB camera that stopped answering
            return False, None
        if self.then == "raise":
            raise RuntimeError("backend exploded")
        return False, None

    def release(self) -> None:
        self.released = True


@pytest.fixture
def unblock():
    event = threading.Event()
    yield event
    event.set()  # let abandoned reader threads finish


@pytest.mark.parametrize("timeout", [0.0, float("inf"), float("nan")])
def test_timeouts_must_be_finite_and_positive(timeout):
    # inf overflows queue.get and nan makes it wait forever: either would disable stall detection
    with pytest.raises(SourceError, match="timeouts must be finite seconds > 0"):
        CaptureSource(lambda: None, "camera 9", live=True, read_timeout=timeout)


def test_stalling_camera_never_hangs(unblock):
    caps = []

    def opener():
        caps.append(FakeCapture(2, "stall", unblock))
        return caps[-1]

    src = CaptureSource(opener, "camera 9", live=True, read_timeout=0.5, reconnects=0)
    got = []
    t0 = time.monotonic()
    with pytest.raises(SourceError, match=r"camera 9 stalled: no frame for 0.5 s after frame 1"):
        for f in src:
            got.append(f)
            time.sleep(0.05)  # a consumer slower than the camera, as in a real pipeline
    assert time.monotonic() - t0 < 3.0
    assert 1 <= len(got) <= 2 and isinstance(got[0], Frame)
    src.close()


def test_reconnects_then_gives_up(unblock):
    caps = []

    def opener():
        # first connection stalls after 2 frames, the second disconnects after 3
        caps.append(FakeCapture(2, "stall", unblock) if not caps else FakeCapture(3, "drop", unblock, 100))
        return caps[-1]

    src = CaptureSource(opener, "stream rtsp://cam", live=True, read_timeout=0.3, reconnects=1)
    got = []
    with pytest.raises(SourceError, match=r"disconnected after frame \d after 1 reconnect"):
        for f in src:
            got.append(f)
            time.sleep(0.02)
    assert len(caps) == 2 and caps[1].released
    values = [int(f.image[5, 5, 0]) for f in got]
    assert values[-1] >= 101  # frames from the second connection arrived
    indices = [f.index for f in got]
    assert indices == sorted(set(indices))  # numbering continues across the reconnect
    assert src.reconnections == 1


def test_reader_exception_ends_stream(unblock):
    src = CaptureSource(lambda: FakeCapture(1, "raise", unblock), "camera 3", live=True,
                        read_timeout=1.0, reconnects=0)
    with pytest.raises(SourceError, match="camera 3 failed \\(RuntimeError: backend exploded\\)"):
        list(src)


def test_opener_that_hangs_times_out(unblock):
    def opener():
        unblock.wait()
        return None

    t0 = time.monotonic()
    with pytest.raises(SourceError, match="did not open within 0.3 s"):
        CaptureSource(opener, "camera 5", live=True, open_timeout=0.3)
    assert time.monotonic() - t0 < 2.0


def test_live_source_keeps_the_newest_frame(unblock):
    src = CaptureSource(lambda: FakeCapture(50, "drop", unblock), "camera 1", live=True,
                        read_timeout=1.0, reconnects=0)
    got = []
    with pytest.raises(SourceError, match="disconnected"):
        for f in src:
            got.append(f.index)
            time.sleep(0.2)  # the camera delivers all 50 frames meanwhile
    assert len(got) < 50 and got[-1] == 49 and src.dropped > 0
