"""A second look at each box: POINet's box refiner (not in the paper).

The moment decoder finds most people but sizes their boxes from the spread of a blurred S, so
many land between IoU 0.3 and 0.5 of the truth. The refiner looks again at each box: bilinear
crops around the expanded square box of F_t and S (8 x 8, stride-4 cells) and of the network's
input image (16 x 16, for the edges a stride-4 map cannot see), two small conv branches, then an
MLP to a correction of the box in the R-CNN parametrisation: centre shift over the square's side,
log width and height ratios. It changes the boxes, never the scores or the set of boxes.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from drone_agent.perception.crops import crop_features, expand_square

REFINE_EXPAND = 2.0  # side of the square crop / the box's longer side
MAX_LOG_SCALE = 1.0  # |log size ratio| the refiner may apply (e = 2.7x)


def _branch(c_in: int, widths: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, c in enumerate(widths):
        layers += [nn.Conv2d(c_in, c, 3, 2 if i else 1, 1), nn.ReLU(inplace=True)]
        c_in = c
    return nn.Sequential(*layers)


class BoxRefiner(nn.Module):
    def __init__(self, feat_channels: int, hidden: int = 128):
        super().__init__()
        self.maps = _branch(feat_channels + 1, (32, 32))  # F_t + S, 8 x 8 -> 4 x 4
        self.image = _branch(3, (16, 32, 32))  # RGB, 16 x 16 -> 4 x 4
        self.mlp = nn.Sequential(nn.Linear(2 * 32 * 16 + 2, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 4))
        nn.init.zeros_(self.mlp[-1].weight)  # starts as the identity
        nn.init.zeros_(self.mlp[-1].bias)

    def inputs(self, features: Tensor, seg_prob: Tensor, image: Tensor, boxes_px: Tensor, batch_idx: Tensor,
               stride: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(map crops (N, C + 1, 8, 8), image crops (N, 3, 16, 16), log box size (N, 2), squares (N, 4))
        for boxes in input pixels; features (B, C, h, w), seg_prob (B, 1, h, w), image (B, 3, H, W) in [0, 1]."""
        sq = expand_square(boxes_px, REFINE_EXPAND)
        maps = crop_features(torch.cat([features, seg_prob], dim=1), sq, batch_idx, stride, 8)
        img = crop_features(image, sq, batch_idx, 1, 16) - 0.5
        wh = (boxes_px[:, 2:] - boxes_px[:, :2]).clamp(min=1.0)
        return maps, img, torch.log(wh / float(stride)), sq

    def forward(self, maps: Tensor, img: Tensor, log_wh: Tensor) -> Tensor:
        """Corrections (N, 4): dx, dy (over the square's side), log w ratio, log h ratio."""
        z = torch.cat([self.maps(maps).flatten(1), self.image(img).flatten(1), log_wh], dim=1)
        return self.mlp(z)


def apply_deltas(boxes_px: Tensor, squares: Tensor, deltas: Tensor) -> Tensor:
    side = squares[:, 2] - squares[:, 0]
    c = (boxes_px[:, :2] + boxes_px[:, 2:]) * 0.5 + deltas[:, :2] * side[:, None]
    wh = (boxes_px[:, 2:] - boxes_px[:, :2]) * torch.exp(deltas[:, 2:].clamp(-MAX_LOG_SCALE, MAX_LOG_SCALE))
    return torch.cat([c - wh * 0.5, c + wh * 0.5], dim=1)


def target_deltas(boxes_px: Tensor, squares: Tensor, truth_px: Tensor) -> Tensor:
    """The corrections that turn each box into its true box (the inverse of ``apply_deltas``)."""
    side = squares[:, 2] - squares[:, 0]
    d_c = ((truth_px[:, :2] + truth_px[:, 2:]) - (boxes_px[:, :2] + boxes_px[:, 2:])) * 0.5 / side[:, None]
    d_s = torch.log((truth_px[:, 2:] - truth_px[:, :2]).clamp(min=0.5) / (boxes_px[:, 2:] - boxes_px[:, :2]).clamp(min=0.5))
    return torch.cat([d_c, d_s.clamp(-MAX_LOG_SCALE, MAX_LOG_SCALE)], dim=1)


@torch.no_grad()
def refine_boxes(refiner: BoxRefiner, features: Tensor, seg_prob: np.ndarray, image: Tensor, boxes_map, stride: int):
    """Refined boxes (N, 4) in map cells (numpy float32) for one image's boxes in map cells;
    features (1, C, h, w), seg_prob (h, w) (S as the box generator saw it), image (1, 3, H, W)."""
    if len(boxes_map) == 0:
        return boxes_map
    b = torch.as_tensor(np.asarray(boxes_map, np.float32)) * stride
    idx = torch.zeros(len(b), dtype=torch.int64)
    seg = torch.from_numpy(np.ascontiguousarray(seg_prob, np.float32))[None, None]
    maps, img, log_wh, sq = refiner.inputs(features, seg, image, b, idx, stride)
    refined = apply_deltas(b, sq, refiner(maps, img, log_wh))
    return (refined / stride).numpy().astype(np.float32)
