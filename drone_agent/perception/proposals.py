"""Around the box refiner, in numpy (no torch): the split proposals before it and the ranking + NMS
of its refined boxes after it (perception/refine.py tells what they are for)."""

from __future__ import annotations

import numpy as np

from drone_agent.perception.box_ops import nms
from drone_agent.perception.postprocess import RefinerPost


def rescore(post: RefinerPost, hypotheses: int, boxes_map: np.ndarray, scores: np.ndarray,
            iou: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Refined boxes ranked: without a score head (iou None) as they were; with one, score = box
    score^(1 - a) x predicted IoU^a (a = ``post.score_weight``), then NMS at ``post.nms_iou`` (with
    ``post.set_nms``, the ``hypotheses`` boxes of one box in, consecutive rows, do not drop each
    other). Boxes and scores, float32."""
    if iou is None:
        return boxes_map, scores
    a = post.score_weight
    scores = (np.clip(scores, 1e-6, 1.0) ** (1.0 - a) * iou ** a).astype(np.float32)
    groups = np.arange(len(scores)) // hypotheses if hypotheses > 1 and post.set_nms else None
    keep = nms(boxes_map, scores, post.nms_iou, groups=groups)
    return boxes_map[keep], scores[keep]


def split_proposals(boxes: np.ndarray, scores: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """The boxes (N, 4) and scores (N,), then the two halves along the longer side of every box
    whose longer side is at least ``ratio`` times its shorter (a half keeps its box's score).
    ``ratio`` 0 (or below 1) adds nothing."""
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    scores = np.asarray(scores, np.float32).reshape(-1)
    if ratio < 1.0 or len(boxes) == 0:
        return boxes, scores
    w, h = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    wide = w >= ratio * np.maximum(h, 1e-6)
    tall = ~wide & (h >= ratio * np.maximum(w, 1e-6))
    out_boxes, out_scores = [boxes], [scores]
    for pick, lo, hi in ((wide, 0, 2), (tall, 1, 3)):  # cut at the middle of x (wide) or y (tall)
        first, second = boxes[pick], boxes[pick]  # boolean indexing copies
        first[:, hi] = second[:, lo] = 0.5 * (first[:, lo] + first[:, hi])
        out_boxes += [first, second]
        out_scores += [scores[pick]] * 2
    return np.concatenate(out_boxes), np.concatenate(out_scores)
