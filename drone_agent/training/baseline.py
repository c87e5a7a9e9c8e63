"""The dense-proposal baseline: FCOS-style per-cell objectness, centerness and ltrb distances
on POINet's backbone and neck, decoded by score threshold + NMS (cv2.dnn.NMSBoxes).

Same backbone, same F_t, same stride and the same training command (``--model dense-baseline``)
as POINet, so the two compare at equal budget. ``--stage box-refiner`` gives it POINet's box
refiner too (its objectness map in place of S). Targets: a cell is positive where POINet's S is 1
(centre inside a box, smaller box owns overlaps, tiny boxes own their centre cell); there the
ltrb distances (in cells, from the cell centre to the four sides of the owning box) and the
centerness sqrt(min(l, r) / max(l, r) * min(t, b) / max(t, b)) are regressed. Score =
sigmoid(objectness) * sigmoid(centerness).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from drone_agent.perception.backbone import MobileNetV2Backbone
from drone_agent.perception.poinet import IMAGENET_MEAN, IMAGENET_STD, SEG_PRIOR, Head, MultiScaleNeck, POINetConfig
from drone_agent.perception.refine import BoxRefiner
from drone_agent.training.losses import focal_loss

SCORE_THRESHOLD = 0.05
NMS_IOU = 0.5
TOP_K = 1000


@dataclass(frozen=True, slots=True)
class DenseBaselineConfig(POINetConfig):
    """The same backbone and neck settings as POINet (only the heads differ)."""


class DenseBaseline(nn.Module):
    def __init__(self, config: DenseBaselineConfig = DenseBaselineConfig()):
        super().__init__()
        self.config = config
        self.backbone = MobileNetV2Backbone(config.width)
        self.neck = MultiScaleNeck(self.backbone.channels, config.lateral_channels, config.stride,
                                   top_down=config.neck == "fpn")
        c = config.feat_channels
        self.cls_head = Head(c, config.head_channels, 2, bias_init=0.0)  # objectness, centerness
        nn.init.constant_(self.cls_head[-1].bias[0], -math.log((1 - SEG_PRIOR) / SEG_PRIOR))
        self.box_head = Head(c, config.head_channels, 4)  # log ltrb in cells
        # as POINet's (perception/refine.py), with the objectness map in place of S
        self.box_refiner = (BoxRefiner(c, config.refiner_hidden, config.refiner_score, config.refiner_image_crop)
                            if config.box_refiner else None)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        if x.dim() != 4 or x.shape[1] != 3 or x.shape[2] % 32 or x.shape[3] % 32:
            raise ValueError(f"expected input (B, 3, H, W) with H, W multiples of 32, got {tuple(x.shape)}")
        f_t = self.neck(self.backbone((x - self.mean) / self.std))
        cls = self.cls_head(f_t)
        return {"features": f_t, "obj_logits": cls[:, :1], "ctr_logits": cls[:, 1:], "ltrb": torch.exp(self.box_head(f_t).clamp(max=6.0))}


def decode_dense(out: dict[str, Tensor]) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (N, 4) in map cells and scores of image 0 of ``out``: threshold, top-k, NMS."""
    score = (torch.sigmoid(out["obj_logits"][0, 0]) * torch.sigmoid(out["ctr_logits"][0, 0])).numpy()
    ltrb = out["ltrb"][0].numpy()
    ys, xs = np.nonzero(score >= SCORE_THRESHOLD)
    if len(xs) == 0:
        return np.zeros((0, 4), np.float32), np.zeros((0,), np.float32)
    s = score[ys, xs]
    top = np.argsort(-s, kind="stable")[:TOP_K]
    ys, xs, s = ys[top], xs[top], s[top]
    cx, cy = xs + 0.5, ys + 0.5
    l, t, r, b = (ltrb[k, ys, xs] for k in range(4))
    boxes = np.stack([cx - l, cy - t, cx + r, cy + b], axis=1)
    keep = cv2.dnn.NMSBoxes([[float(a), float(c), float(e - a), float(d - c)] for a, c, e, d in boxes],
                            s.astype(float).tolist(), SCORE_THRESHOLD, NMS_IOU)
    keep = np.asarray(keep, int).reshape(-1)
    return boxes[keep].astype(np.float32), s[keep].astype(np.float32)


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
