"""The network input of a frame: resized to fit keeping its aspect (turned to the frame's orientation),
RGB in [0, 1], zero padding right and bottom up to multiples of 32."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from drone_agent.onboard.pipeline import prepare_input
from drone_agent.perception.frames import network_size, resize_to


def _frame(w: int, h: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


@pytest.mark.parametrize("wh, input_wh, shape", [
    ((960, 544), (768, 448), (448, 768)),   # landscape, shrunk (768 x 435: padded to 448)
    ((1436, 1959), (768, 448), (640, 448)),  # portrait: the input turns to 448 x 768 (448 x 611, padded)
    ((333, 201), (768, 448), (448, 768)),   # small: enlarged to fit
    ((768, 448), (768, 448), (448, 768)),   # its own size: no resize, no padding
])
def test_input_is_rgb_unit_range_with_zero_padding(wh, input_wh, shape):
    frame = _frame(*wh)
    x, (sx, sy) = prepare_input(frame, input_wh)
    assert x.shape == (1, 3) + shape and x.dtype == np.float32 and x.flags.c_contiguous
    (rw, rh), scale = network_size(wh, input_wh)  # the fit, keeping the aspect (tests/perception/test_pipeline.py)
    assert (sx, sy) == (rw / wh[0], rh / wh[1]) and shape == (-(-rh // 32) * 32, -(-rw // 32) * 32)
    assert not x[0, :, rh:, :].any() and not x[0, :, :, rw:].any()  # padding is zero
    resized = resize_to(frame, (rw, rh), scale)
    np.testing.assert_allclose(x[0, :, :rh, :rw], resized[:, :, ::-1].transpose(2, 0, 1) / 255.0, atol=1e-7)
    # the same as OpenCV's blob of the padded picture, which it replaces
    padded = cv2.copyMakeBorder(resized, 0, shape[0] - rh, 0, shape[1] - rw, cv2.BORDER_CONSTANT, value=0)
    np.testing.assert_allclose(x, cv2.dnn.blobFromImage(padded, 1.0 / 255.0, swapRB=True), atol=1e-7)
    b, scale_b = prepare_input(frame, input_wh, np.uint8)  # for an int8 graph that takes the bytes
    assert b.dtype == np.uint8 and scale_b == (sx, sy) and np.array_equal(b, cv2.dnn.blobFromImage(padded, swapRB=True).astype(np.uint8))


def test_bad_frames_are_refused_with_a_clear_error():
    with pytest.raises(ValueError, match="BGR frame"):
        prepare_input(np.zeros((10, 10), np.uint8), (320, 192))
    with pytest.raises(ValueError, match="uint8"):
        prepare_input(np.zeros((10, 10, 3), np.float32), (320, 192))


def test_ego_motion_is_the_same_for_colour_and_float_grey_input():
    from drone_agent.perception.egomotion import GlobalShift

    big = cv2.GaussianBlur(_frame(600, 400, 3), (0, 0), 3)
    a, b = big[40:240, 40:440], big[33:233, 52:452]  # content moves by (-12, 7); correlated at 200 x 100
    for conv in (lambda im: im, lambda im: cv2.cvtColor(im, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0,
                 lambda im: im.astype(np.float64)):
        g = GlobalShift()
        assert g(conv(a)).tolist() == [0.0, 0.0]
        np.testing.assert_allclose(g(conv(b)), [-12, 7], atol=1.0)
