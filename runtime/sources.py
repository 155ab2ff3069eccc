"""Frame sources: cameras, video files, image folders and network streams, as one iterator type.

Every source yields `Frame`s whose image is HxWx3 uint8 BGR, as OpenCV decodes it. Live sources
(cameras, streams) are read on a background thread and handed over through a queue with a
timeout, because `cv2.VideoCapture.read` can block forever on a camera that was unplugged or a
stream that stalled; the consumer never waits longer than `read_timeout`. A live source keeps
only the newest frame, so a slow consumer sees fresh frames rather than a growing backlog.

Other sources (a synthetic renderer with ground truth, for one) subclass `FrameSource` and
implement `_frames()`; `Frame` carries optional ground-truth poses and the camera matrix for them.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import re
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Protocol

import cv2
import numpy as np

from runtime.errors import PoselectrError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = frozenset(
    {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm", ".pnm", ".jp2"}
)
STREAM_SCHEMES = ("rtsp", "rtsps", "rtmp", "http", "https", "udp", "tcp", "srt")


class SourceError(PoselectrError):
    """A frame source cannot be opened, or it failed while streaming."""


class GroundTruthPose(NamedTuple):
    """A known pose of one object in a frame (model-to-camera)."""

    obj_id: int
    R: np.ndarray  # (3, 3) rotation
    t: np.ndarray  # (3,) translation [m]


@dataclass
class Frame:
    """One image from a source.

    Attributes:
        image: (H, W, 3) uint8 BGR image, as OpenCV decodes it.
        index: frame number in the source (for a live source, gaps mean dropped frames).
        timestamp: [s] media time for video files, time since the source opened for live
            sources and folders.
        capture_ms: [ms] how long the consumer waited for this frame.
        K: (3, 3) camera matrix [px] the source knows for this frame (synthetic sources), or None.
        gt: ground-truth poses, where the source knows them.
        path: the file the frame came from, for image folders.
    """

    image: np.ndarray
    index: int
    timestamp: float
    capture_ms: float = 0.0
    K: np.ndarray | None = None
    gt: list[GroundTruthPose] = field(default_factory=list)
    path: str | None = None


class FrameSource:
    """Base class: an iterable of `Frame`s that holds a device or files open until closed."""

    name: str = "source"
    fps: float | None = None  # nominal frame rate, where known (used for writing video)

    def _frames(self) -> Iterator[Frame]:
        raise NotImplementedError

    def __iter__(self) -> Iterator[Frame]:
        return self._frames()

    def close(self) -> None:
        """Release the device or file; idempotent."""

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- image folders ------------------------------------------------------------------------------


def _natural_key(name: str) -> list:
    # frame_2.png sorts before frame_10.png, as a person would expect
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", name)]


class ImageFolderSource(FrameSource):
    """Images of a folder in natural name order (or an explicit list of files).

    Files that are not images by suffix are skipped and counted; images that fail to decode are
    skipped with a warning, so one bad file does not end a long run. A frame's index is its
    position in `files`, so skipped files leave gaps and boxes files stay aligned with names.

    Attributes:
        files: the image files, in order.
        skipped_other: how many files in the folder were not images.
        skipped_corrupt: files that failed to decode (filled while iterating).
    """

    def __init__(self, path: str | os.PathLike | Sequence[str | os.PathLike]) -> None:
        if isinstance(path, (str, os.PathLike)):
            folder = Path(path)
            if not folder.is_dir():
                raise SourceError(f"image folder {folder} does not exist or is not a folder")
            entries = [p for p in folder.iterdir() if p.is_file()]
            self.files = sorted(
                (p for p in entries if p.suffix.lower() in IMAGE_SUFFIXES),
                key=lambda p: _natural_key(p.name),
            )
            self.skipped_other = len(entries) - len(self.files)
            self.name = str(folder)
            if self.skipped_other:
                log.info("%s: skipped %d non-image file(s)", folder, self.skipped_other)
            if not self.files:
                raise SourceError(
                    f"image folder {folder} holds no images ({self.skipped_other} other files; "
                    f"image suffixes: {' '.join(sorted(IMAGE_SUFFIXES))})"
                )
        else:
            self.files = [Path(p) for p in path]
            self.skipped_other = 0
            self.name = str(self.files[0]) if len(self.files) == 1 else f"{len(self.files)} images"
        self.skipped_corrupt: list[str] = []

    def _frames(self) -> Iterator[Frame]:
        t0 = time.monotonic()
        for i, p in enumerate(self.files):
            start = time.perf_counter()
            # imdecode on bytes, not imread: imread cannot tell "missing" from "corrupt", and it
            # fails on non-ASCII paths on some platforms
            try:
                data = np.fromfile(str(p), dtype=np.uint8)
            except OSError as e:
                data, reason = None, f"cannot read it ({e.strerror or e})"
            else:
                reason = "empty file" if data.size == 0 else "corrupt or not a decodable image"
            image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data is not None and data.size else None
            if image is None or image.size == 0:
                self.skipped_corrupt.append(str(p))
                log.warning("skipping %s: %s", p, reason)
                continue
            yield Frame(
                image=image,
                index=i,
                timestamp=time.monotonic() - t0,
                capture_ms=(time.perf_counter() - start) * 1e3,
                path=str(p),
            )


# --- cv2.VideoCapture sources -------------------------------------------------------------------


class Capture(Protocol):
    """The part of `cv2.VideoCapture` the sources use (tests substitute their own)."""

    def isOpened(self) -> bool: ...
    def read(self) -> tuple[bool, np.ndarray | None]: ...
    def release(self) -> None: ...
    def get(self, prop: int) -> float: ...


_END = object()  # the reader thread's end-of-stream marker


class _Reader:
    """One capture device read on a daemon thread into a queue.

    The thread is never joined from the consumer side with an unbounded wait: a capture stuck in
    `read()` cannot be interrupted, so on a stall the reader is abandoned (it releases its capture
    if `read()` ever returns) and a fresh one may be opened.
    """

    def __init__(self, opener: Callable[[], Capture], live: bool) -> None:
        self.queue: queue.Queue = queue.Queue(maxsize=1 if live else 8)
        self.stop = threading.Event()
        self.live = live
        self.opener = opener
        self.open_error: str | None = None  # set before `opened`, when opening failed
        self.error: str | None = None  # set when reading failed with an exception
        self.frames_read = 0
        self.dropped = 0
        self.fps: float | None = None
        self.opened = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True, name="frame-reader")
        self.thread.start()

    def _put(self, item) -> None:
        # the end marker never evicts: the consumer gets the newest frame, then the end
        if self.live and item is not _END:
            # keep only the newest frame: the consumer wants now, not a backlog
            while not self.stop.is_set():
                try:
                    self.queue.put_nowait(item)
                    return
                except queue.Full:
                    try:
                        self.queue.get_nowait()
                        self.dropped += 1
                    except queue.Empty:
                        pass
        else:
            while not self.stop.is_set():
                try:
                    self.queue.put(item, timeout=0.1)
                    return
                except queue.Full:
                    continue

    def _run(self) -> None:
        cap = None
        try:
            try:
                cap = self.opener()
                is_open = cap is not None and cap.isOpened()
            except Exception as e:
                self.open_error = f"could not be opened ({type(e).__name__}: {e})"
                self.opened.set()
                return
            if not is_open:
                self.open_error = "could not be opened"
                self.opened.set()
                return
            fps = cap.get(cv2.CAP_PROP_FPS)
            self.fps = float(fps) if fps and np.isfinite(fps) and fps > 0 else None
            self.opened.set()
            while not self.stop.is_set():
                ok, image = cap.read()
                if self.stop.is_set():
                    break
                if not ok or image is None or image.size == 0:
                    self._put(_END)
                    return
                pos_ms = cap.get(cv2.CAP_PROP_POS_MSEC) if not self.live else None
                self._put((self.frames_read, image, pos_ms, time.monotonic()))
                self.frames_read += 1
        except Exception as e:  # a backend exception must end the stream, not vanish silently
            self.error = f"{type(e).__name__}: {e}"
            self.opened.set()  # (a no-op unless get() failed before it)
            self._put(_END)
        finally:
            if cap is not None:
                try:
                    cap.release()
                except Exception:
                    pass

    def close(self) -> None:
        self.stop.set()
        # a reader blocked in put() sees stop within 0.1 s; one blocked in read() is abandoned
        self.thread.join(timeout=0.2)


class CaptureSource(FrameSource):
    """A `cv2.VideoCapture`-like device read with timeouts (camera, video file or stream).

    Args:
        opener: creates and opens the capture; called again to reconnect.
        name: how messages name the source ("camera 0", a path or URL).
        live: a camera or stream (drop stale frames, reconnect) rather than a file (every frame,
            end at end of file).
        read_timeout: [s] longest wait for one frame before the stream counts as stalled.
        open_timeout: [s] longest wait for the device to open.
        reconnects: for live sources, how many times to reopen after a stall or disconnect
            before giving up.
    """

    def __init__(
        self,
        opener: Callable[[], Capture],
        name: str,
        *,
        live: bool,
        read_timeout: float = 5.0,
        open_timeout: float = 10.0,
        reconnects: int = 0,
        open_hint: str = "",
    ) -> None:
        # a queue wait of inf overflows and one of nan never returns: stall detection needs a number
        if not (math.isfinite(read_timeout) and read_timeout > 0 and math.isfinite(open_timeout) and open_timeout > 0):
            raise SourceError(f"read and open timeouts must be finite seconds > 0, got {read_timeout} and "
                              f"{open_timeout} (to wait longer, give a large number)")
        if reconnects < 0:
            raise SourceError(f"reconnects must be >= 0, got {reconnects}")
        self.name = name
        self.live = live
        self.read_timeout = read_timeout
        self.open_timeout = open_timeout
        self.reconnects = reconnects
        self._opener = opener
        self._open_hint = open_hint
        self._reader: _Reader | None = None
        self._closed = False
        self.reconnections = 0
        self._dropped_before = 0  # frames dropped by readers already closed
        self._open()  # fail at construction, before any processing is set up
        self._t0 = time.monotonic()
        self.fps = self._reader.fps if self._reader else None

    def _open(self) -> None:
        reader = _Reader(self._opener, self.live)
        if not reader.opened.wait(self.open_timeout):
            reader.close()
            raise SourceError(f"{self.name} did not open within {self.open_timeout:g} s")
        if reader.open_error:
            reader.close()
            raise SourceError(f"{self.name} {reader.open_error}{self._open_hint}")
        self._reader = reader

    def _frames(self) -> Iterator[Frame]:
        if self._closed:
            raise SourceError(f"{self.name} is closed")
        t0 = self._t0
        index_offset = 0  # frame numbers continue across reconnects
        last_index = -1
        while True:
            reader = self._reader
            start = time.perf_counter()
            try:
                item = reader.queue.get(timeout=self.read_timeout)
            except queue.Empty:
                problem = f"stalled: no frame for {self.read_timeout:g} s"
            else:
                if item is not _END:
                    i, image, pos_ms, stamp = item
                    last_index = index_offset + i
                    timestamp = pos_ms / 1e3 if pos_ms is not None and pos_ms >= 0 else stamp - t0
                    yield Frame(
                        image=image,
                        index=last_index,
                        timestamp=float(timestamp),
                        capture_ms=(time.perf_counter() - start) * 1e3,
                    )
                    continue
                if not self.live and reader.error is None:
                    return  # end of the video file
                problem = f"failed ({reader.error})" if reader.error else "disconnected"
            # a live source that stalled or dropped out: reopen, or end with a clear error
            self._dropped_before += reader.dropped
            index_offset = last_index + 1
            reader.close()
            self._reader = None
            if not self.live or self.reconnections >= self.reconnects:
                tries = f" after {self.reconnections} reconnect(s)" if self.live else ""
                raise SourceError(
                    f"{self.name} {problem} after frame {last_index}{tries}; ending the stream"
                )
            self.reconnections += 1
            log.warning(
                "%s %s; reconnecting (%d/%d)", self.name, problem, self.reconnections, self.reconnects
            )
            try:
                self._open()
            except SourceError as e:
                raise SourceError(
                    f"{e} (reconnect {self.reconnections}/{self.reconnects}, after frame "
                    f"{last_index})"
                ) from None

    @property
    def dropped(self) -> int:
        """Frames a live source skipped because newer ones arrived before they were consumed."""
        return self._dropped_before + (self._reader.dropped if self._reader else 0)

    def close(self) -> None:
        self._closed = True
        if self._reader is not None:
            self._dropped_before += self._reader.dropped
            self._reader.close()
            self._reader = None


def _camera_hint(index: int) -> str:
    if not Path("/dev").is_dir():
        return ""  # not Linux: no device nodes to point at
    dev = Path(f"/dev/video{index}")
    present = sorted((p.name for p in Path("/dev").glob("video*")), key=_natural_key)
    exists = "" if dev.exists() else f" ({dev} does not exist)"
    cams = f"; video devices here: {', '.join(present)}" if present else "; no video devices found"
    return f"{exists}{cams}"


# --- factory ------------------------------------------------------------------------------------


def open_camera(index: int, **kwargs) -> CaptureSource:
    """A local camera by index (``/dev/video<index>`` on Linux)."""

    def opener() -> cv2.VideoCapture:
        return cv2.VideoCapture(index)

    kwargs.setdefault("reconnects", 3)
    return CaptureSource(
        opener, f"camera {index}", live=True, open_hint=_camera_hint(index), **kwargs
    )


def open_video(path: str | os.PathLike, **kwargs) -> CaptureSource:
    """A video file, every frame in order, ending at its end."""
    path = Path(path)
    if not path.is_file():
        raise SourceError(f"video file {path} does not exist")

    def opener() -> cv2.VideoCapture:
        return cv2.VideoCapture(str(path))

    kwargs.pop("reconnects", None)
    hint = " (not a video that OpenCV's FFmpeg backend can decode)"
    return CaptureSource(opener, f"video {path}", live=False, reconnects=0, open_hint=hint, **kwargs)


def open_stream(url: str, **kwargs) -> CaptureSource:
    """A network stream (RTSP, HTTP MJPEG, ...) through OpenCV's FFmpeg backend."""
    read_timeout = kwargs.get("read_timeout", 5.0)
    open_timeout = kwargs.get("open_timeout", 10.0)

    def opener() -> cv2.VideoCapture:
        # FFmpeg's own timeouts let a stalled connection fail inside the reader, which then
        # releases it, instead of only being abandoned by the consumer's timeout
        params = [
            cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, int(open_timeout * 1e3),
            cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(read_timeout * 1e3),
        ]
        return cv2.VideoCapture(url, cv2.CAP_FFMPEG, params)

    kwargs.setdefault("reconnects", 3)
    hint = " (check the URL, the network and that the server is up)"
    return CaptureSource(opener, f"stream {_redact(url)}", live=True, open_hint=hint, **kwargs)


def _redact(url: str) -> str:
    # rtsp://user:password@host/... must not end up in logs and error messages
    return re.sub(r"//[^/@]*@", "//***@", url)


def open_source(
    spec: str,
    *,
    read_timeout: float = 5.0,
    open_timeout: float = 10.0,
    reconnects: int = 3,
) -> FrameSource:
    """Open a source from a command-line spec.

    Args:
        spec: a camera index ("0"), a stream URL ("rtsp://...", "http://..."), an image folder,
            an image file, or a video file.
        read_timeout: [s] longest wait for one frame before a live source counts as stalled.
        open_timeout: [s] longest wait for a camera or stream to open.
        reconnects: reconnection attempts for cameras and streams.

    Raises:
        SourceError: nothing usable at `spec`.
    """
    spec = str(spec).strip()
    live = {"read_timeout": read_timeout, "open_timeout": open_timeout, "reconnects": reconnects}
    if re.fullmatch(r"\d+", spec):
        return open_camera(int(spec), **live)
    scheme = spec.split("://", 1)[0].lower() if "://" in spec else ""
    if scheme:
        if scheme == "file":
            spec = spec[len("file://") :]
        elif scheme in STREAM_SCHEMES:
            return open_stream(spec, **live)
        else:
            raise SourceError(
                f"unsupported stream scheme {scheme}:// (supported: {', '.join(STREAM_SCHEMES)})"
            )
    path = Path(spec)
    if path.is_dir():
        return ImageFolderSource(path)
    if path.is_file():
        if path.suffix.lower() in IMAGE_SUFFIXES:
            return ImageFolderSource([path])
        return open_video(path, read_timeout=read_timeout, open_timeout=open_timeout)
    raise SourceError(
        f"source {spec!r} is not a camera index, an existing file or folder, or a stream URL"
    )
