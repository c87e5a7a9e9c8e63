"""Training targets and loss of the dense-proposal baseline (the model: perception/dense.py).

A cell is positive where POINet's S is 1 (centre inside a box, smaller box owns overlaps, tiny
boxes own their centre cell); there the ltrb distances (in cells, from the cell centre to the four
sides of the owning box) and the centerness sqrt(min(l, r) / max(l, r) * min(t, b) / max(t, b))
are regressed.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from drone_agent.training.losses import focal_loss


def dense_encode(boxes_px: np.ndarray, map_hw: tuple[int, int], stride: int) -> dict[str, np.ndarray]:
    """{"obj" (1, h, w), "ctr" (1, h, w), "ltrb" (4, h, w) in cells} with POINet's ownership rule."""
    h, w = map_hw
    owner = np.full((h, w), -1, np.int64)
    boxes = np.asarray(boxes_px, np.float64).reshape(-1, 4) / float(stride)
    boxes = boxes[(boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])]
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    for i in np.argsort(-area, kind="stable"):
        x0, y0, x1, y1 = boxes[i]
        ix0, ix1 = max(int(np.ceil(x0 - 0.5)), 0), min(int(np.ceil(x1 - 0.5)), w)
        iy0, iy1 = max(int(np.ceil(y0 - 0.5)), 0), min(int(np.ceil(y1 - 0.5)), h)
        if ix1 <= ix0 or iy1 <= iy0:
            cx, cy = int(np.floor((x0 + x1) / 2)), int(np.floor((y0 + y1) / 2))
            if not (0 <= cx < w and 0 <= cy < h):
                continue
            ix0, ix1, iy0, iy1 = cx, cx + 1, cy, cy + 1
        owner[iy0:iy1, ix0:ix1] = i
    obj = (owner >= 0).astype(np.float32)
    ltrb = np.ones((4, h, w), np.float32)
    ctr = np.zeros((h, w), np.float32)
    ys, xs = np.nonzero(owner >= 0)
    if len(xs):
        b = boxes[owner[ys, xs]]
        cx, cy = xs + 0.5, ys + 0.5
        d = np.stack([cx - b[:, 0], cy - b[:, 1], b[:, 2] - cx, b[:, 3] - cy]).clip(min=0.05)
        ltrb[:, ys, xs] = d
        lr = np.minimum(d[0], d[2]) / np.maximum(d[0], d[2])
        tb = np.minimum(d[1], d[3]) / np.maximum(d[1], d[3])
        ctr[ys, xs] = np.sqrt(lr * tb)
    return {"obj": obj[None], "ctr": ctr[None], "ltrb": ltrb}


def dense_loss(out: dict[str, Tensor], t: dict[str, Tensor]) -> dict[str, Tensor]:
    """Focal loss on objectness, BCE on centerness and L1 on log ltrb, both at positive cells."""
    pos = t["obj"]
    l_obj = focal_loss(out["obj_logits"], pos)
    n = pos.sum().clamp(min=1.0)
    l_ctr = (F.binary_cross_entropy_with_logits(out["ctr_logits"], t["ctr"], reduction="none") * pos).sum() / n
    log_err = torch.abs(torch.log(out["ltrb"].clamp(min=1e-4)) - torch.log(t["ltrb"])) * pos
    l_box = log_err.sum() / (4 * n)
    return {"loss": l_obj + l_ctr + l_box, "seg": l_obj, "ctr": l_ctr, "ltrb": l_box}
