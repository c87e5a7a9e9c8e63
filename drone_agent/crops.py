"""A person's picture on demand: the agent's short ring of recent frames and the JPEG crop of
one tracked person cut from it.

The crop is the only image that ever leaves a drone, and only when the ground station asks
(``fleet/<uav>/crop?track=<n>``, answered by drone_agent/node.py). The agent's loop adds every
processed frame with its boxes (``FrameRing.add``, a reference, no copy: frames are not written
to after capture); the node's query thread asks ``FrameRing.answer(parameters)``. Both take the
ring's lock only briefly; the JPEG is encoded outside it.

A person the tracker lost a moment ago is still on the operator's map (the ground station keeps
people for a while): when a frame leaves the ring, the crop regions of its tracks that no newer
frame has are kept (the last ``KEEP_TRACKS``, for ``KEEP_S``), so their pictures can still be sent.

Crop: the person's box grown by ``CONTEXT`` around its centre (at least ``MIN_SIDE_PX`` a side),
clipped to the frame, scaled so its longer side is ``TARGET_SIDE_PX`` (small people are made
bigger to be seen, large ones smaller), JPEG at falling quality until it is under
``MAX_CROP_BYTES``.
"""

from __future__ import annotations

import threading
from collections import OrderedDict, deque
from dataclasses import dataclass

import cv2
import numpy as np

RING_FRAMES = 4  # recent frames kept (references to the captured images)
MAX_CROP_BYTES = 20_000
CONTEXT = 1.6
MIN_SIDE_PX = 24
TARGET_SIDE_PX = 192
KEEP_TRACKS = 64  # crop regions kept of tracks that left the ring (the most recent ones)
KEEP_S = 30.0
QUALITIES = (85, 70, 55, 40, 30)


@dataclass(frozen=True, slots=True)
class _Entry:
    image: np.ndarray
    xyxy: np.ndarray  # (N, 4) float frame pixels
    track: np.ndarray  # (N,) int, -1 for untracked
    stamp_ms: int


def crop_box(xyxy, frame_wh: tuple[int, int], context: float = CONTEXT, min_side_px: int = MIN_SIDE_PX) -> tuple[int, int, int, int]:
    """The integer crop rectangle (x0, y0, x1, y1) around a person's box, inside the frame."""
    x0, y0, x1, y1 = (float(v) for v in xyxy)
    w, h = frame_wh
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half_w = max((x1 - x0) * context, min_side_px) / 2
    half_h = max((y1 - y0) * context, min_side_px) / 2
    a0, b0 = max(0, int(np.floor(cx - half_w))), max(0, int(np.floor(cy - half_h)))
    a1, b1 = min(w, int(np.ceil(cx + half_w))), min(h, int(np.ceil(cy + half_h)))
    return a0, b0, max(a1, a0 + 1), max(b1, b0 + 1)


def encode_crop(image: np.ndarray, xyxy, max_bytes: int = MAX_CROP_BYTES, target_side_px: int = TARGET_SIDE_PX,
                context: float = CONTEXT) -> bytes:
    """A JPEG of the person at ``xyxy`` in ``image`` (BGR), under ``max_bytes``."""
    h, w = image.shape[:2]
    x0, y0, x1, y1 = crop_box(xyxy, (w, h), context, MIN_SIDE_PX if context != 1.0 else 1)
    crop = image[y0:y1, x0:x1]
    side = target_side_px
    while True:
        scale = side / max(crop.shape[:2])
        size = (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale)))
        out = cv2.resize(crop, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC)
        for q in QUALITIES:
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, q])
            if ok and len(buf) <= max_bytes:
                return buf.tobytes()
        side = int(side * 0.7)
        if side < 16:
            raise ValueError(f"expected a crop under {max_bytes} bytes, got none at 16 px")


class FrameRing:
    """The last ``capacity`` processed frames with their tracked boxes (thread-safe)."""

    def __init__(self, capacity: int = RING_FRAMES, max_bytes: int = MAX_CROP_BYTES):
        self._frames: deque[_Entry] = deque(maxlen=capacity)
        self._kept: OrderedDict[int, tuple[np.ndarray, int]] = OrderedDict()  # track -> (crop region copy, stamp_ms)
        self._lock = threading.Lock()
        self.max_bytes = max_bytes
        self.crops_sent = 0

    def add(self, image: np.ndarray, xyxy: np.ndarray, track: np.ndarray | None, stamp_ms: int) -> None:
        n = len(xyxy)
        tracks = np.full(n, -1, np.int64) if track is None else np.asarray(track, np.int64).reshape(-1)
        entry = _Entry(image, np.asarray(xyxy, np.float32).reshape(-1, 4), tracks, int(stamp_ms))
        with self._lock:
            if len(self._frames) == self._frames.maxlen:
                self._keep_leaving(self._frames[0], entry)
            self._frames.append(entry)

    def _keep_leaving(self, old: _Entry, new: _Entry) -> None:
        """Copy the crop regions of ``old``'s tracks that no newer frame has (under the lock)."""
        newer = {int(t) for e in [*list(self._frames)[1:], new] for t in e.track}
        h, w = old.image.shape[:2]
        for t, box in zip(old.track, old.xyxy):
            t = int(t)
            if t < 0 or t in newer:
                continue
            x0, y0, x1, y1 = crop_box(box, (w, h))
            self._kept[t] = (old.image[y0:y1, x0:x1].copy(), old.stamp_ms)
            self._kept.move_to_end(t)
        while len(self._kept) > KEEP_TRACKS:
            self._kept.popitem(last=False)
        for t in [t for t, (_, stamp) in self._kept.items() if new.stamp_ms - stamp > KEEP_S * 1000]:
            del self._kept[t]

    def crop(self, track: int) -> bytes | None:
        """The JPEG of ``track`` in the newest frame that has it, or None."""
        with self._lock:
            frames = list(self._frames)
            kept = self._kept.get(track)
        for entry in reversed(frames):
            hit = np.flatnonzero(entry.track == track)
            if len(hit):
                data = encode_crop(entry.image, entry.xyxy[hit[0]], self.max_bytes)
                self.crops_sent += 1
                return data
        if kept is not None:  # the region was cut with its context already: all of it
            region = kept[0]
            data = encode_crop(region, (0, 0, region.shape[1], region.shape[0]), self.max_bytes, context=1.0)
            self.crops_sent += 1
            return data
        return None

    def answer(self, parameters: str) -> tuple[bytes | None, str | None]:
        """The reply to a crop query's parameters (``track=<n>``): ``(jpeg, None)`` or ``(None, why)``."""
        fields = dict(p.partition("=")[::2] for p in str(parameters).replace(";", "&").split("&") if p)
        text = fields.get("track", "")
        if not text.isdigit() or len(text) > 9:
            return None, f"expected parameters track=<n>, got {str(parameters)[:64]!r}"
        data = self.crop(int(text))
        if data is None:
            return None, (f"expected a person with track {int(text)} in the last {self._frames.maxlen} frames "
                          f"(or lost within {KEEP_S:g} s), got none")
        return data, None
