"""A person's picture on demand: crop rectangle, JPEG budget, the ring of recent frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from drone_agent.crops import MAX_CROP_BYTES, FrameRing, crop_box, encode_crop


@pytest.mark.parametrize("xyxy, frame_wh, want", [
    ((100, 100, 110, 130), (640, 480), (93, 91, 117, 139)),  # grown 1.6x, at least 24 px wide
    ((0, 0, 20, 40), (640, 480), (0, 0, 26, 52)),  # clipped at the top-left corner
    ((630, 470, 640, 480), (640, 480), (623, 463, 640, 480)),  # and at the bottom-right one
    ((5, 5, 5, 5), (8, 8), (0, 0, 8, 8)),  # a degenerate box in a tiny frame
])
def test_crop_box(xyxy, frame_wh, want) -> None:
    assert crop_box(xyxy, frame_wh) == want


@pytest.mark.parametrize("box", [(300, 200, 312, 230), (0, 0, 959, 543), (950, 530, 960, 544)])
def test_crop_is_a_jpeg_under_budget_even_of_noise(box) -> None:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (544, 960, 3), np.uint8)  # the worst case for JPEG
    data = encode_crop(image, box)
    assert data[:2] == b"\xff\xd8" and len(data) <= MAX_CROP_BYTES
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert decoded is not None and max(decoded.shape[:2]) <= 192


def test_ring_answers_the_newest_frame_with_the_track() -> None:
    ring = FrameRing(capacity=2)
    assert ring.answer("track=1") == (None, "expected a person with track 1 in the last 2 frames (or lost within 30 s), got none")
    dark, mid, light = (np.full((100, 100, 3), v, np.uint8) for v in (10, 128, 250))
    ring.add(dark, np.array([[10, 10, 30, 50]]), np.array([1]), 1)
    ring.add(mid, np.array([[10, 10, 30, 50], [50, 50, 70, 90]]), np.array([1, 2]), 2)
    data, why = ring.answer("track=1")
    assert why is None and abs(int(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE).mean()) - 128) < 3
    ring.add(light, np.zeros((0, 4)), None, 3)  # a frame without people
    assert ring.answer("track=2")[0] is not None  # still in the frame before
    ring.add(light, np.zeros((0, 4)), None, 4)  # that frame leaves the ring: track 2's region is kept
    data, why = ring.answer("track=2")
    assert why is None and abs(int(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE).mean()) - 128) < 3
    assert ring.answer("track=3")[0] is None  # never seen
    for bad in ("", "track=", "track=-1", "track=abc", "x=1", "track=12345678901"):
        data, why = ring.answer(bad)
        assert data is None and why.startswith("expected parameters track=<n>")
    assert ring.crops_sent == 3


def test_ring_keeps_lost_tracks_bounded_in_number_and_age() -> None:
    from drone_agent.crops import KEEP_S, KEEP_TRACKS

    ring = FrameRing(capacity=1)
    image = np.full((60, 60, 3), 99, np.uint8)
    for i in range(KEEP_TRACKS + 10):  # one new track a frame, each gone in the next
        ring.add(image, np.array([[10, 10, 20, 30]]), np.array([i]), i)
    assert ring.answer("track=0")[0] is None and ring.answer(f"track={KEEP_TRACKS + 5}")[0] is not None
    ring.add(image, np.zeros((0, 4)), None, int(KEEP_S * 1000) + 10_000)  # much later
    assert ring.answer(f"track={KEEP_TRACKS + 5}")[0] is None
