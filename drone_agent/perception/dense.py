"""The dense-proposal detector (the baseline POINet is measured against): FCOS-style per-cell objectness, centerness and
ltrb distances on POINet's backbone and neck, decoded by score threshold + NMS.

Same backbone, same F_t and the same stride as POINet, so ActivityNet crops from either, and the
same training command (``--model dense-baseline``), so the two compare at equal budget.
``--stage box-refiner`` gives it POINet's box refiner too (its objectness map in place of S).
Score = sigmoid(objectness) * sigmoid(centerness). Targets and loss: training/baseline.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from drone_agent.perception.box_ops import nms
from drone_agent.perception.poinet import SEG_PRIOR, Head, POINetConfig, Trunk

SCORE_THRESHOLD = 0.05
NMS_IOU = 0.5
TOP_K = 1000


@dataclass(frozen=True, slots=True)
class DenseBaselineConfig(POINetConfig):
    """The same backbone and neck settings as POINet (only the heads differ)."""


class DenseBaseline(Trunk):
    KIND = "dense-baseline"
    OUTPUTS = ("features", "obj_logits", "ctr_logits", "ltrb")
    PERSON_LOGITS = "obj_logits"  # stands in for POINet's S (the box refiner crops it)

    def __init__(self, config: DenseBaselineConfig = DenseBaselineConfig()):
        super().__init__(config)
        c = config.feat_channels
        self.cls_head = Head(c, config.head_channels, 2, bias_init=0.0)  # objectness, centerness
        nn.init.constant_(self.cls_head[-1].bias[0], -math.log((1 - SEG_PRIOR) / SEG_PRIOR))
        self.box_head = Head(c, config.head_channels, 4)  # log ltrb in cells

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        f_t = self.features(x)
        cls = self.cls_head(f_t)
        # log ltrb clamped on both sides: TorchScript's inference fusion fails on a clamp with only an upper bound
        ltrb = torch.exp(self.box_head(f_t).clamp(-20.0, 6.0))
        return {"features": f_t, "obj_logits": cls[:, :1], "ctr_logits": cls[:, 1:], "ltrb": ltrb}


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
    left, top_, right, bottom = (ltrb[k, ys, xs] for k in range(4))
    boxes = np.stack([cx - left, cy - top_, cx + right, cy + bottom], axis=1)
    keep = nms(boxes, s, NMS_IOU)
    return boxes[keep].astype(np.float32), s[keep].astype(np.float32)
