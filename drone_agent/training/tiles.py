"""Image tiles for diagnostic figures: a scaled crop around some boxes, and a grid of tiles."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

TILE = 128


def box_tile(img: np.ndarray, boxes: list[tuple[np.ndarray, tuple[int, int, int]]], caption: str, size: int = TILE) -> np.ndarray:
    """The region around all ``boxes`` ((xyxy, BGR colour) pairs) with 8 px margin, scaled so its
    longer side is ``size`` px, each box drawn in its colour, ``caption`` below."""
    xyxy = np.asarray([b for b, _ in boxes], np.float64)
    h, w = img.shape[:2]
    x0, y0 = (int(max(0, v - 8)) for v in xyxy[:, :2].min(axis=0))
    x1, y1 = int(min(w, xyxy[:, 2].max() + 8)), int(min(h, xyxy[:, 3].max() + 8))
    crop = img[y0:max(y1, y0 + 1), x0:max(x1, x0 + 1)]
    s = size / max(crop.shape[:2])
    crop = cv2.resize(crop, None, fx=s, fy=s, interpolation=cv2.INTER_NEAREST)
    for b, colour in boxes:
        p = ((np.asarray(b, np.float64) - [x0, y0, x0, y0]) * s).astype(int)
        cv2.rectangle(crop, (int(p[0]), int(p[1])), (int(p[2]), int(p[3])), colour, 1)
    out = np.zeros((size + 14, size + 4, 3), np.uint8)
    out[: crop.shape[0], : crop.shape[1]] = crop[:size, :size]
    cv2.putText(out, caption, (2, size + 11), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1)
    return out


def tile_grid(tiles: list[np.ndarray], cols: int) -> np.ndarray:
    """Tiles of one shape in rows of ``cols``, the last row padded with black."""
    blank = np.zeros_like(tiles[0])
    rows = [tiles[k: k + cols] for k in range(0, len(tiles), cols)]
    return np.vstack([np.hstack(r + [blank] * (cols - len(r))) for r in rows])


def write_grid(path, tiles: list[np.ndarray], cols: int) -> None:
    """``tile_grid(tiles, cols)`` written to ``path`` (its folder made if missing)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), tile_grid(tiles, cols))
