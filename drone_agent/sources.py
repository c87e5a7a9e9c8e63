"""Frame sources of the agent: camera, video file, image folder and a live synthetic scene.

One small interface for all of them, :class:`FrameSource`: ``open()``, ``latest(timeout_s)``
(the newest frame with its capture stamp), ``close()`` and an ``ok`` flag. A grabber thread reads
the device as fast as the device delivers (files are paced to their frame rate) and keeps only
the newest frame in a :class:`LatestSlot`, so processing always works on the newest frame,
nothing queues without bound, and every frame overwritten unprocessed is counted as dropped.
The synthetic scene renders on demand instead (see :class:`SyntheticReader`).

A device that fails (a lost camera, an unreadable file) sets ``ok`` False, counts the failure
and is reopened with exponential backoff. A video file or folder that ends either loops or
ends the source (``ended``; ``latest`` then returns None at once).

Source specs (:func:`make_reader`): ``0`` (camera index), ``rtsp://...`` / ``/dev/video0`` (a
live stream), ``path/to/video.mp4``, ``path/to/folder`` (images, sorted by name),
``synthetic:SEED`` (:class:`drone_agent.data.synth.SceneStream`, rendered at the wall time since
the scene's epoch; endless; each frame carries the scene's camera pose and origin), or
``synthetic:SEED:VIEW``: view VIEW (0, 1, ...) of one world shared by several drones
(:class:`drone_agent.data.world.SharedWorld`: the same people in every view, scripted events).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from common.errors import SourceError
from common.geo import CameraPose
from common.naming import natural_key

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
DEFAULT_PACED_FPS = 10.0  # image folders and the synthetic scene, unless told otherwise
DEFAULT_VIDEO_FPS = 25.0  # a video file whose container states no rate
SYNTHETIC_PREFIX = "synthetic:"

Clock = Callable[[], float]


@dataclass(frozen=True, slots=True)
class GeoPose:
    """A camera pose in a local ENU frame and the frame's origin on the globe."""

    camera: CameraPose
    origin_lat_deg: float
    origin_lon_deg: float


@dataclass(frozen=True, slots=True)
class Frame:
    image: np.ndarray  # BGR uint8 H x W x 3
    stamp_s: float  # capture time, seconds since the epoch
    index: int  # frames delivered by the device so far, 0-based (restarts when a file loops)
    pose: GeoPose | None = None  # the synthetic scene's own pose; None for real devices

    @property
    def frame_wh(self) -> tuple[int, int]:
        return int(self.image.shape[1]), int(self.image.shape[0])


class Reader(Protocol):
    """One device. ``read`` returns the next frame, None at the end of a finite stream, and
    raises SourceError when the device fails. ``period_s`` paces finite / simulated streams
    (None: the device paces itself)."""

    name: str
    period_s: float | None
    rejected: int  # unreadable items skipped (logged)
    on_demand: bool  # simulated: make the next frame only once the last one was taken (no waste)

    def open(self) -> None: ...
    def read(self) -> Frame | None: ...
    def close(self) -> None: ...


# --------------------------------------------------------------------------- readers


class CaptureReader:
    """cv2.VideoCapture on a camera index, a stream URL / device path, or a video file.

    ``live`` (camera, stream): a failed read is a lost device. Not live (file): a failed read
    after the last frame is the end of the file, and reading is paced to the file's rate.
    """

    def __init__(self, target: int | str, *, live: bool, fps: float | None = None, clock: Clock = time.time):
        self.name = f"camera {target}" if isinstance(target, int) else str(target)
        self.rejected = 0
        self.on_demand = False
        self._target = target
        self._live = live
        self._fps = fps
        self._clock = clock
        self._cap = None
        self._index = 0
        self.period_s: float | None = None if live and fps is None else 1.0 / (fps or DEFAULT_VIDEO_FPS)

    def open(self) -> None:
        import cv2

        cap = cv2.VideoCapture(self._target)
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"expected an openable {'device' if self._live else 'video file'}, got {self.name!r} that cannot be opened")
        if self._live:
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # where the backend supports it: no stale frames
        elif self._fps is None:
            file_fps = cap.get(cv2.CAP_PROP_FPS)
            self.period_s = 1.0 / (file_fps if math.isfinite(file_fps) and 1.0 <= file_fps <= 240.0 else DEFAULT_VIDEO_FPS)
        self._cap = cap
        self._index = 0

    def read(self) -> Frame | None:
        if self._cap is None:
            raise SourceError(f"expected an open source, got {self.name!r} closed")
        ok, image = self._cap.read()
        stamp_s = self._clock()
        if not ok or image is None:
            if self._live or self._index == 0:
                raise SourceError(f"expected a frame from {self.name!r}, got a failed read")
            return None
        frame = Frame(image, stamp_s, self._index)
        self._index += 1
        return frame

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class FolderReader:
    """Images of a folder, sorted by file name. Unreadable files are logged, counted, skipped."""

    def __init__(self, folder: str | Path, *, fps: float | None = None, clock: Clock = time.time):
        self.name = str(folder)
        self.rejected = 0
        self.on_demand = False
        self.period_s = 1.0 / (fps or DEFAULT_PACED_FPS)
        self._folder = Path(folder)
        self._clock = clock
        self._paths: list[Path] = []
        self._pos = 0
        self._index = 0

    def open(self) -> None:
        if not self._folder.is_dir():
            raise SourceError(f"expected an image folder, got {self.name!r} that is not a directory")
        paths = sorted((p for p in self._folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()), key=natural_key)
        if not paths:
            raise SourceError(f"expected image files ({', '.join(IMAGE_SUFFIXES)}) in {self.name!r}, got none")
        self._paths = paths
        self._pos = 0
        self._index = 0

    def read(self) -> Frame | None:
        import cv2

        while self._pos < len(self._paths):
            path = self._paths[self._pos]
            self._pos += 1
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                self.rejected += 1
                log.warning("skipping unreadable image %s (%d skipped so far)", path, self.rejected)
                continue
            frame = Frame(image, self._clock(), self._index)
            self._index += 1
            return frame
        return None

    def close(self) -> None:
        self._paths = []


class SyntheticReader:
    """The live synthetic scene of a seed: each read renders the scene at the wall time since
    ``epoch_s`` (default: when the source is opened). Endless; every frame carries the scene's
    camera pose and origin. Rendering costs tens of ms, so it is on demand: the next frame is
    rendered (at most ``fps`` per second) once the last one was taken, in parallel with the
    processing of that one, and no rendered frame is wasted."""

    def __init__(self, seed: int, *, fps: float | None = None, epoch_s: float | None = None,
                 size: tuple[int, int] | None = None, clock: Clock = time.time, view: int | None = None):
        self.name = f"{SYNTHETIC_PREFIX}{seed}" + ("" if view is None else f":{view}")
        self.view = view
        self.rejected = 0
        self.on_demand = True
        self.period_s = 1.0 / (fps or DEFAULT_PACED_FPS)
        self.seed = seed
        self._epoch_s = epoch_s
        self._size = size
        self._clock = clock
        self._stream = None
        self._start_s = 0.0
        self._index = 0
        self._last_t_s = 0.0

    def open(self) -> None:
        from drone_agent.data.synth import SceneStream

        size = {} if self._size is None else {"size": self._size}
        if self.view is None:
            self._stream = SceneStream(self.seed, **size)
        else:
            from drone_agent.data.world import SharedWorld

            self._stream = SharedWorld(self.seed, self.view, **size)
        self._start_s = self._clock() if self._epoch_s is None else self._epoch_s
        self._index = 0
        self._last_t_s = 0.0

    def read(self) -> Frame | None:
        if self._stream is None:
            raise SourceError(f"expected an open source, got {self.name!r} closed")
        stamp_s = self._clock()
        t_s = max(self._last_t_s, stamp_s - self._start_s)  # non-decreasing, as advance_to requires
        self._last_t_s = t_s
        synth = self._stream.advance_to(t_s)
        pose = GeoPose(synth.pose, synth.origin_lat_deg, synth.origin_lon_deg)
        frame = Frame(synth.image, self._start_s + t_s, self._index, pose)
        self._index += 1
        return frame

    def close(self) -> None:
        self._stream = None


def parse_synthetic(spec: str) -> tuple[int, int | None] | None:
    """(seed, view) of a ``synthetic:SEED`` (view None) or ``synthetic:SEED:VIEW`` spec, None for
    other specs, SourceError if malformed."""
    if not spec.startswith(SYNTHETIC_PREFIX):
        return None
    seed, _, view = spec[len(SYNTHETIC_PREFIX):].partition(":")
    if not seed.isdigit() or (_ and not (view.isdigit() and int(view) < 16)):
        raise SourceError(f"expected synthetic:SEED with a non-negative integer seed (or synthetic:SEED:VIEW with a view "
                          f"in [0, 16)), got {spec!r}")
    return int(seed), (int(view) if _ else None)


def parse_synthetic_seed(spec: str) -> int | None:
    """The seed of a ``synthetic:SEED[:VIEW]`` spec, None for other specs, SourceError if malformed."""
    parsed = parse_synthetic(spec)
    return None if parsed is None else parsed[0]


def make_reader(spec: str, *, fps: float | None = None, epoch_s: float | None = None, clock: Clock = time.time) -> Reader:
    """The reader a source spec names (see the module docstring); SourceError if none fits."""
    if not isinstance(spec, str) or not spec:
        raise SourceError(f"expected a source (camera index, video, folder or synthetic:SEED), got {spec!r}")
    parsed = parse_synthetic(spec)
    if parsed is not None:
        return SyntheticReader(parsed[0], fps=fps, epoch_s=epoch_s, clock=clock, view=parsed[1])
    if spec.isdigit():
        return CaptureReader(int(spec), live=True, fps=None, clock=clock)
    if "://" in spec or spec.startswith("/dev/"):
        return CaptureReader(spec, live=True, fps=None, clock=clock)
    path = Path(spec)
    if path.is_dir():
        return FolderReader(path, fps=fps, clock=clock)
    if path.is_file():
        return CaptureReader(spec, live=False, fps=fps, clock=clock)
    raise SourceError(
        f"expected a camera index, a stream URL, a video file, an image folder or synthetic:SEED, got {spec!r}"
    )


# --------------------------------------------------------------------------- latest slot


class LatestSlot:
    """A channel of capacity one: ``put`` replaces an unread item (counted in ``dropped``),
    ``get`` waits for a new item. ``close`` wakes every waiter; ``get`` then returns None."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item = None
        self._closed = False
        self.dropped = 0
        self.put_count = 0

    def put(self, item) -> bool:
        """Store item; True if it replaced one nobody read."""
        with self._cond:
            replaced = self._item is not None
            if replaced:
                self.dropped += 1
            self._item = item
            self.put_count += 1
            self._cond.notify_all()
            return replaced

    def get(self, timeout_s: float | None = None):
        """The newest unread item, waiting up to timeout_s; None on timeout or when closed."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._item is not None or self._closed, timeout_s):
                return None
            item, self._item = self._item, None
            self._cond.notify_all()
            return item

    def wait_taken(self, timeout_s: float | None = None) -> bool:
        """Wait until the slot is empty (its item was read) or closed; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self._item is None or self._closed, timeout_s)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def depth(self) -> int:
        """Items waiting: 0 or 1."""
        return 0 if self._item is None else 1


# --------------------------------------------------------------------------- frame source


@dataclass(frozen=True, slots=True)
class SourceStatus:
    name: str
    ok: bool  # the device is open and the last read succeeded
    ended: bool  # a finite stream ended (no loop)
    frames_read: int
    frames_dropped: int  # overwritten in the latest slot before anyone processed them
    read_failures: int  # failed opens and reads (each one starts a reopen with backoff)
    rejected: int  # unreadable items skipped (image folders)
    last_error: str | None


class FrameSource:
    """A reader behind a grabber thread that keeps only the newest frame."""

    def __init__(self, reader: Reader, *, loop: bool = False, retry_init_s: float = 0.5, retry_max_s: float = 5.0):
        if retry_init_s <= 0 or retry_max_s < retry_init_s:
            raise SourceError(f"expected 0 < retry_init_s <= retry_max_s, got {retry_init_s} and {retry_max_s}")
        self.reader = reader
        self.loop = loop
        self._retry_init_s = retry_init_s
        self._retry_max_s = retry_max_s
        self._slot = LatestSlot()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._ok = False
        self._ended = False
        self._frames_read = 0
        self._read_failures = 0
        self._last_error: str | None = None

    # -- the interface
    def open(self) -> FrameSource:
        """Start grabbing (the device opens in the grabber thread; see ``ok``)."""
        if self._thread is not None:
            raise SourceError(f"expected a source opened once, got a second open of {self.reader.name!r}")
        self._thread = threading.Thread(target=self._grab, name=f"grab {self.reader.name}", daemon=True)
        self._thread.start()
        return self

    def latest(self, timeout_s: float | None = None) -> Frame | None:
        """The newest frame not returned before, waiting up to timeout_s; None if none came
        (or the source ended / closed)."""
        return self._slot.get(timeout_s)

    @property
    def ok(self) -> bool:
        return self._ok

    @property
    def ended(self) -> bool:
        return self._ended

    @property
    def queue_depth(self) -> int:
        return self._slot.depth

    def status(self) -> SourceStatus:
        with self._lock:
            return SourceStatus(
                name=self.reader.name,
                ok=self._ok,
                ended=self._ended,
                frames_read=self._frames_read,
                frames_dropped=self._slot.dropped,
                read_failures=self._read_failures,
                rejected=self.reader.rejected,
                last_error=self._last_error,
            )

    def close(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        self._slot.close()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("grabber of %s did not stop within %.1f s", self.reader.name, timeout_s)

    def __enter__(self) -> FrameSource:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the grabber thread
    def _fail(self, exc: SourceError, backoff_s: float) -> float:
        with self._lock:
            self._ok = False
            self._read_failures += 1
            self._last_error = str(exc)
            failures = self._read_failures
        if failures == 1 or math.log2(failures).is_integer():  # 1, 2, 4, 8 ... : no log flood
            log.warning("%s: %s (failure %d); retrying in %.1f s", self.reader.name, exc, failures, backoff_s)
        self._stop.wait(backoff_s)
        return min(backoff_s * 2.0, self._retry_max_s)

    def _grab(self) -> None:
        reader = self.reader
        opened = False
        backoff_s = self._retry_init_s
        next_s = time.monotonic()
        try:
            while not self._stop.is_set():
                if getattr(reader, "on_demand", False) and not self._slot.wait_taken(0.1):
                    continue
                if not opened:
                    try:
                        reader.open()
                    except SourceError as exc:
                        backoff_s = self._fail(exc, backoff_s)
                        continue
                    opened = True
                    next_s = time.monotonic()
                try:
                    frame = reader.read()
                except SourceError as exc:
                    reader.close()
                    opened = False
                    backoff_s = self._fail(exc, backoff_s)
                    continue
                if frame is None:  # a finite stream ended
                    reader.close()
                    opened = False
                    if self.loop:
                        continue
                    with self._lock:
                        self._ended = True
                    log.info("%s ended after %d frames", reader.name, self._frames_read)
                    break
                backoff_s = self._retry_init_s
                with self._lock:
                    self._ok = True
                    self._frames_read += 1
                self._slot.put(frame)
                if reader.period_s is not None:
                    next_s = max(next_s + reader.period_s, time.monotonic())
                    self._stop.wait(max(0.0, next_s - time.monotonic()))
        finally:
            if opened:
                reader.close()
            with self._lock:
                self._ok = False
            self._slot.close()


def open_source(spec: str, *, loop: bool = False, fps: float | None = None, epoch_s: float | None = None,
                clock: Clock = time.time) -> FrameSource:
    """A started FrameSource for a spec (SourceError if the spec names nothing)."""
    return FrameSource(make_reader(spec, fps=fps, epoch_s=epoch_s, clock=clock), loop=loop).open()
