"""Training augmentation on BGR frames and their boxes: scale jitter, crop, flip, colour jitter."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True, slots=True)
class AugmentConfig:
    crop_wh: tuple[int, int] = (384, 384)  # multiples of 32
    scale_range: tuple[float, float] = (0.75, 1.35)  # drawn log-uniformly (people appear larger / smaller)
    hflip_p: float = 0.5
    brightness: float = 0.25  # +- fraction
    contrast: float = 0.25
    saturation: float = 0.3
    blur_p: float = 0.15
    min_visible: float = 0.4  # a cut box is kept if at least this fraction of it stays in the crop
    min_side_px: float = 2.0
    focus_p: float = 0.5  # probability that the crop is placed around a random person


def random_crop_boxes(
    image: np.ndarray, boxes_px: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Scaled, cropped (zero padded where the frame is smaller), maybe flipped and recoloured
    image of size cfg.crop_wh and the boxes in its pixels (cut ones clipped or dropped)."""
    boxes = np.asarray(boxes_px, np.float32).reshape(-1, 4).copy()
    lo, hi = cfg.scale_range
    s = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    h, w = image.shape[:2]
    sw, sh = max(1, round(w * s)), max(1, round(h * s))
    sx, sy = sw / w, sh / h
    boxes *= np.array([sx, sy, sx, sy], np.float32)
    cw, ch = cfg.crop_wh
    ox = int(rng.integers(0, max(sw - cw, 0) + 1))
    oy = int(rng.integers(0, max(sh - ch, 0) + 1))
    if len(boxes) and rng.random() < cfg.focus_p:  # people are sparse: centre some crops on one
        b = boxes[int(rng.integers(len(boxes)))]
        cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
        ox = int(np.clip(cx - rng.uniform(0.15, 0.85) * cw, 0, max(sw - cw, 0)))
        oy = int(np.clip(cy - rng.uniform(0.15, 0.85) * ch, 0, max(sh - ch, 0)))
    # only the crop is resampled (the scaled frame is never built): output pixel (u, v) comes from
    # the scaled frame's (ox + u, oy + v); beyond the scaled frame's edge the crop stays zero
    vis_w, vis_h = min(cw, sw - ox), min(ch, sh - oy)
    m = np.array([[sx, 0.0, (sx - 1) / 2 - ox], [0.0, sy, (sy - 1) / 2 - oy]])  # pixel-centre aligned, as cv2.resize
    out = np.zeros((ch, cw, 3), np.uint8)
    out[:vis_h, :vis_w] = cv2.warpAffine(image, m, (vis_w, vis_h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    boxes -= np.array([ox, oy, ox, oy], np.float32)
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    clipped = boxes.copy()
    clipped[:, [0, 2]] = np.clip(clipped[:, [0, 2]], 0, vis_w)
    clipped[:, [1, 3]] = np.clip(clipped[:, [1, 3]], 0, vis_h)
    cw_b, ch_b = clipped[:, 2] - clipped[:, 0], clipped[:, 3] - clipped[:, 1]
    keep = (cw_b >= cfg.min_side_px) & (ch_b >= cfg.min_side_px) & (cw_b * ch_b >= cfg.min_visible * np.maximum(area, 1e-6))
    boxes = clipped[keep]
    if rng.random() < cfg.hflip_p:
        out = out[:, ::-1].copy()
        boxes = np.stack([cw - boxes[:, 2], boxes[:, 1], cw - boxes[:, 0], boxes[:, 3]], axis=1)
    out = colour_jitter(out, rng, cfg)
    if rng.random() < cfg.blur_p:
        out = cv2.GaussianBlur(out, (3, 3), float(rng.uniform(0.3, 1.0)))
    return out, boxes.astype(np.float32)


def colour_jitter(image: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    img = image.astype(np.float32)
    gray = img.mean(axis=2, keepdims=True)
    img = gray + (img - gray) * (1 + rng.uniform(-cfg.saturation, cfg.saturation))
    mean = img.mean()
    img = mean + (img - mean) * (1 + rng.uniform(-cfg.contrast, cfg.contrast))
    img = img * (1 + rng.uniform(-cfg.brightness, cfg.brightness))
    return np.clip(img, 0, 255).astype(np.uint8)
