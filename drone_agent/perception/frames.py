"""Frames into the detector's input size, without torch (the torch pipeline and the on-board runtime share it)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np

DEFAULT_INPUT_WH = (960, 544)  # native network input; frames are resized to fit, keeping aspect
NET_MULTIPLE = 32


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def network_size(frame_wh: tuple[int, int], input_wh: tuple[int, int] = DEFAULT_INPUT_WH) -> tuple[tuple[int, int], float]:
    """((resized w, h), scale): the frame scaled to fit ``input_wh`` keeping its aspect, the input
    turned to the frame's orientation (a portrait frame fits 544 x 960 rather than 960 x 544: the
    same pixels, twice the scale). The network input is the resized frame padded right/bottom to
    multiples of 32."""
    w, h = frame_wh
    if w < 1 or h < 1:
        raise ValueError(f"expected a frame of positive size, got {frame_wh}")
    iw, ih = input_wh
    if (h > w) != (ih > iw):
        iw, ih = ih, iw
    scale = min(iw / w, ih / h)
    return (max(1, round(w * scale)), max(1, round(h * scale))), scale


def resize_to(img: np.ndarray, wh: tuple[int, int], scale: float) -> np.ndarray:
    """``img`` resized to ``wh`` (a no-op at its own size). Area averaging where it shrinks the frame
    more than 2 times (bilinear would skip pixels and alias); bilinear otherwise, for a milder
    shrink or an enlargement: on a 960 x 544 frame to 768 x 432, 0.6 ms where area took 3.9."""
    if img.shape[1::-1] == tuple(wh):
        return img
    return cv2.resize(img, tuple(wh), interpolation=cv2.INTER_AREA if scale < 0.5 else cv2.INTER_LINEAR)


def pad_to(n: int) -> int:
    return -(-n // NET_MULTIPLE) * NET_MULTIPLE


def check_frame(frame_bgr) -> None:
    if not isinstance(frame_bgr, np.ndarray) or frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3:
        got = getattr(frame_bgr, "shape", type(frame_bgr).__name__)
        raise ValueError(f"expected a BGR frame (H, W, 3), got {got}")
    if frame_bgr.dtype != np.uint8:
        raise ValueError(f"expected a uint8 BGR frame, got {frame_bgr.dtype}")
