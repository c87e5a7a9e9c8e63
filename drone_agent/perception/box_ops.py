"""The one box toolbox: IoU, intersection over the smaller box (IoS), intersection over a box's area (IoA),
the centre-hit rule and greedy NMS, vectorised numpy (boxes xyxy in any pixel frame). Everything that compares boxes uses it."""

from __future__ import annotations

import numpy as np

from common.errors import ConfigError


def _overlaps(a_xyxy: np.ndarray, b_xyxy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(intersection (N, M), area of a (N,), area of b (M,))."""
    a = np.asarray(a_xyxy, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b_xyxy, dtype=np.float64).reshape(-1, 4)
    ix0 = np.maximum(a[:, None, 0], b[None, :, 0])
    iy0 = np.maximum(a[:, None, 1], b[None, :, 1])
    ix1 = np.minimum(a[:, None, 2], b[None, :, 2])
    iy1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(ix1 - ix0, 0, None) * np.clip(iy1 - iy0, 0, None)
    area_a = np.clip(a[:, 2] - a[:, 0], 0, None) * np.clip(a[:, 3] - a[:, 1], 0, None)
    area_b = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    return inter, area_a, area_b


def iou_matrix(a_xyxy: np.ndarray, b_xyxy: np.ndarray) -> np.ndarray:
    """IoU (N, M) of boxes a (N, 4) against boxes b (M, 4); 0 where a box has no area."""
    inter, area_a, area_b = _overlaps(a_xyxy, b_xyxy)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def ios_matrix(a_xyxy: np.ndarray, b_xyxy: np.ndarray) -> np.ndarray:
    """Intersection over the smaller box's area (N, M): 1 when one box lies inside the other; 0 where a box has no area."""
    inter, area_a, area_b = _overlaps(a_xyxy, b_xyxy)
    small = np.minimum(area_a[:, None], area_b[None, :])
    return np.where(small > 0, inter / np.where(small > 0, small, 1.0), 0.0)


def ioa_matrix(a_xyxy: np.ndarray, b_xyxy: np.ndarray) -> np.ndarray:
    """Intersection over the area of b (N, M): 1 where box b lies inside box a; 0 where b has no area."""
    inter, _, area_b = _overlaps(a_xyxy, b_xyxy)
    return np.where(area_b[None, :] > 0, inter / np.where(area_b[None, :] > 0, area_b[None, :], 1.0), 0.0)


def centre_hits(a_xyxy: np.ndarray, b_xyxy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(inside (N, M): the centre of a[i] lies in box b[j], borders included; d2 (N, M): the squared
    distance between their centres): the centre-hit rule of finding a person whatever the boxes' sizes."""
    a = np.asarray(a_xyxy, np.float64).reshape(-1, 4)
    b = np.asarray(b_xyxy, np.float64).reshape(-1, 4)
    ac = ((a[:, :2] + a[:, 2:]) / 2)[:, None]  # (N, 1, 2)
    inside = np.all((b[None, :, :2] <= ac) & (ac <= b[None, :, 2:]), axis=2)
    return inside, np.sum((ac - ((b[:, :2] + b[:, 2:]) / 2)[None]) ** 2, axis=2)


def nms(xyxy: np.ndarray, scores: np.ndarray, iou_thr: float = 0.5, score_thr: float = 0.0,
        groups: np.ndarray | None = None) -> np.ndarray:
    """Indices (K,) int64 of the boxes kept, by decreasing score.

    A box is dropped when its score is below score_thr or it overlaps a kept, higher-scored box
    with IoU > iou_thr. Ties keep the lower index first (stable sort). With ``groups`` (N,) a kept
    box drops only boxes of other groups (set NMS: the boxes one proposal predicted for different
    people stay together).
    """
    xyxy = np.asarray(xyxy, dtype=np.float64).reshape(-1, 4)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(xyxy) != len(scores):
        raise ConfigError(f"expected one score per box, got {len(scores)} scores for {len(xyxy)} boxes")
    if not 0.0 <= iou_thr <= 1.0:
        raise ConfigError(f"expected iou_thr in [0, 1], got {iou_thr}")
    order = np.argsort(-scores, kind="stable")
    order = order[scores[order] >= score_thr]
    if len(order) == 0:
        return np.zeros((0,), dtype=np.int64)
    over = iou_matrix(xyxy[order], xyxy[order]) > iou_thr
    if groups is not None:
        g = np.asarray(groups).reshape(-1)
        if len(g) != len(xyxy):
            raise ConfigError(f"expected one group per box, got {len(g)} groups for {len(xyxy)} boxes")
        g = g[order]
        over &= g[:, None] != g[None, :]
    suppressed = np.zeros(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(order[i])
        suppressed |= over[i]
    return np.asarray(keep, dtype=np.int64)
