"""Tiled inference: a frame cut into overlapping tiles, each seen by the network at its input size.

A frame much larger than the network input (a 4K camera, a 1400 x 1960 still) is shrunk to fit
it, and its people shrink with it below what the detector can find. ``Tiling(cols, rows,
overlap)`` cuts the frame into ``cols x rows`` tiles of one size that overlap by at least
``overlap`` of a tile's width (height) where they meet, the outer tiles flush with the frame's
edges. Each tile goes through the detector like a frame of its own (resized to fit the input,
keeping its aspect), its boxes are mapped back to frame pixels and the tiles' boxes are merged:

- a box that touches an edge its tile shares with another tile (not a frame edge) is "cut": the
  person may go on in the next tile. A cut box that lies mostly (``COVER_IOA``) inside a box of
  another tile that is not cut is dropped: that tile saw the person whole;
- then NMS across tiles (``nms_iou``): of two boxes of different tiles that overlap more, the
  lower-scored one goes. Boxes of one tile never suppress each other here (the tile's own
  post-processing has decided about them).

A person is seen whole by some tile when the overlap is wider (taller) than the person at the
frame's scale; choose the overlap accordingly. All tiles have the same size, so they share one
network input shape (one traced network) and one scale: boxes of the whole frame live in "canvas"
pixels, frame pixels x that scale, which the tracker and ActivityNet of a joint model use.

``Tiling(1, 1)`` is the whole frame: no tiling.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.errors import ConfigError
from drone_agent.perception.box_ops import ioa_matrix, nms
from drone_agent.perception.boxes import map_boxes_to_frame

MAX_TILES_PER_SIDE = 8
MAX_OVERLAP = 0.5
COVER_IOA = 0.7  # a cut box this much inside another tile's whole box is the same person, cut
EDGE_CELLS = 0.5  # a box within this many feature cells of an inner tile edge touches it
INPUT_MULTIPLE = 32
INPUT_SIDE_RANGE = (32, 4096)


@dataclass(frozen=True, slots=True)
class Tiling:
    cols: int = 1
    rows: int = 1
    overlap: float = 0.2  # fraction of a tile's side shared with its neighbour, at least
    nms_iou: float = 0.5  # NMS across tiles

    def __post_init__(self) -> None:
        for name in ("cols", "rows"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_TILES_PER_SIDE:
                raise ConfigError(f"expected tile {name} an integer in [1, {MAX_TILES_PER_SIDE}], got {v!r}")
        if isinstance(self.overlap, bool) or not isinstance(self.overlap, (int, float)) \
                or not 0.0 <= self.overlap <= MAX_OVERLAP:
            raise ConfigError(f"expected a tile overlap in [0, {MAX_OVERLAP}], got {self.overlap!r}")
        if not 0.0 <= self.nms_iou <= 1.0:
            raise ConfigError(f"expected a tile NMS IoU in [0, 1], got {self.nms_iou!r}")

    @property
    def count(self) -> int:
        return self.cols * self.rows

    def to_dict(self) -> dict:
        return {"cols": self.cols, "rows": self.rows, "overlap": self.overlap}


def check_input_wh(input_wh) -> tuple[int, int]:
    """``(w, h)`` as ints, each a multiple of 32 in [32, 4096]; ConfigError otherwise."""
    lo, hi = INPUT_SIDE_RANGE
    try:
        w, h = (int(v) for v in input_wh)
        ok = all(float(v) == int(v) for v in input_wh)
    except (TypeError, ValueError):
        raise ConfigError(f"expected an input size (w, h), got {input_wh!r}") from None
    if not ok or not all(lo <= v <= hi and v % INPUT_MULTIPLE == 0 for v in (w, h)):
        raise ConfigError(f"expected an input size whose sides are multiples of {INPUT_MULTIPLE} in [{lo}, {hi}], "
                          f"got {input_wh!r}")
    return w, h


def _spans(length: int, n: int, overlap: float) -> list[tuple[int, int]]:
    """``n`` intervals [a, a + size) of one size covering [0, length), neighbours sharing at least
    ``overlap`` x size, the first at 0 and the last ending at ``length``."""
    if n == 1:
        return [(0, length)]
    size = min(length, int(np.ceil(length / (n - (n - 1) * overlap))))
    starts = [round(i * (length - size) / (n - 1)) for i in range(n)]
    return [(a, a + size) for a in starts]


def tile_windows(frame_wh: tuple[int, int], tiling: Tiling) -> np.ndarray:
    """(cols x rows, 4) int64 windows x0, y0, x1, y1 in frame pixels, row by row, all of one size."""
    w, h = (int(v) for v in frame_wh)
    if w < 1 or h < 1:
        raise ValueError(f"expected a frame of positive size, got {frame_wh}")
    xs = _spans(w, tiling.cols, tiling.overlap)
    ys = _spans(h, tiling.rows, tiling.overlap)
    return np.array([(x0, y0, x1, y1) for y0, y1 in ys for x0, x1 in xs], dtype=np.int64)


def cut_boxes(xyxy: np.ndarray, tile: np.ndarray, windows: np.ndarray, frame_wh: tuple[int, int],
              margin_px: float) -> np.ndarray:
    """(N,) True where a box comes within ``margin_px`` of an edge of its own tile that is not an
    edge of the frame."""
    b = np.asarray(xyxy, np.float64).reshape(-1, 4)
    win = np.asarray(windows, np.float64)[np.asarray(tile, np.int64)]
    w, h = frame_wh
    inner = np.stack([win[:, 0] > 0, win[:, 1] > 0, win[:, 2] < w, win[:, 3] < h], axis=1)
    near = np.stack([b[:, 0] <= win[:, 0] + margin_px, b[:, 1] <= win[:, 1] + margin_px,
                     b[:, 2] >= win[:, 2] - margin_px, b[:, 3] >= win[:, 3] - margin_px], axis=1)
    return (inner & near).any(axis=1)


def merge_tiles(xyxy: np.ndarray, scores: np.ndarray, tile: np.ndarray, windows: np.ndarray,
                frame_wh: tuple[int, int], margin_px: float, nms_iou: float = 0.5) -> np.ndarray:
    """Indices (K,) of the boxes (frame pixels, each from tile ``tile[i]``) kept for the whole
    frame, by decreasing score (the module docstring gives the rules)."""
    b = np.asarray(xyxy, np.float64).reshape(-1, 4)
    s = np.asarray(scores, np.float64).reshape(-1)
    t = np.asarray(tile, np.int64).reshape(-1)
    if not len(b) == len(s) == len(t):
        raise ConfigError(f"expected one score and one tile per box, got {len(b)} boxes, {len(s)} scores, {len(t)} tiles")
    alive = np.ones(len(b), bool)
    cut = cut_boxes(b, t, windows, frame_wh, margin_px)
    if cut.any() and (~cut).any():
        whole, part = np.flatnonzero(~cut), np.flatnonzero(cut)
        inside = ioa_matrix(b[whole], b[part]) >= COVER_IOA  # (whole, cut): the cut box lies inside
        elsewhere = t[whole][:, None] != t[part][None, :]
        alive[part[(inside & elsewhere).any(axis=0)]] = False
    rows = np.flatnonzero(alive)
    return rows[nms(b[rows], s[rows], nms_iou, groups=t[rows])]


@dataclass(frozen=True)
class RawDetections:
    """Output of the detector stage, before mapping to frame pixels (the torch and the on-board
    pipelines both).

    Tiled (``Tiling``): boxes are the merged ones of the whole frame, in map cells of the "canvas"
    (the frame at the tiles' scale), ``features`` holds one F_t per tile, ``tile`` says which tile
    found each box and ``tile_origin`` where each tile's input starts on the canvas (input pixels).
    """

    boxes_map: np.ndarray  # (N, 4) in map cells
    scores: np.ndarray  # (N,)
    features: Any  # F_t (T, C, h, w), T tiles (1 untiled): a torch tensor or a numpy array
    stride: int
    scale_xy: tuple[float, float]  # network pixels per frame pixel
    frame_wh: tuple[int, int]
    tile: np.ndarray | None = None  # (N,) int64 index into features; None: all 0
    tile_origin: np.ndarray | None = None  # (T, 2) canvas input pixels of each tile's (0, 0); None: (0, 0)

    def to_frame(self) -> np.ndarray:
        return map_boxes_to_frame(self.boxes_map, self.stride, self.scale_xy, self.frame_wh)


def merged_tiles(parts: Sequence[RawDetections], windows: np.ndarray, frame_wh: tuple[int, int], nms_iou: float,
                 concat: Callable[[list], Any]) -> RawDetections:
    """The whole frame's detections from each tile's (``parts``, one per row of ``windows``, all at
    one scale): boxes merged by ``merge_tiles``, the tiles' features joined by ``concat``."""
    stride = parts[0].stride
    sx, sy = parts[0].scale_xy  # one tile size: one scale
    boxes = np.concatenate([p.to_frame().astype(np.float64) + np.array([x0, y0, x0, y0], np.float64)
                            for p, (x0, y0, _, _) in zip(parts, windows)])
    scores = np.concatenate([np.asarray(p.scores, np.float32).reshape(-1) for p in parts])
    tile = np.repeat(np.arange(len(parts), dtype=np.int64), [len(p.scores) for p in parts])
    margin_px = EDGE_CELLS * stride / min(sx, sy)
    keep = merge_tiles(boxes, scores, tile, windows, frame_wh, margin_px, nms_iou)
    boxes_map = (boxes[keep] * np.array([sx, sy, sx, sy]) / stride).astype(np.float32)
    origin = windows[:, :2].astype(np.float64) * np.array([sx, sy])
    return RawDetections(boxes_map, scores[keep], concat([p.features for p in parts]), stride, (sx, sy),
                         frame_wh, tile[keep], origin)
