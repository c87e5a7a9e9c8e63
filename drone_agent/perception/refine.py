"""A second look at each box: POINet's box refiner (not in the paper).

The moment decoder finds most people but sizes their boxes from the spread of a blurred S, so
many land between IoU 0.3 and 0.5 of the truth. The refiner looks again at each box: bilinear
crops around the expanded square box of F_t and S (8 x 8, stride-4 cells) and of the network's
input image (``image_crop``, 16 x 16 by default, for the edges a stride-4 map cannot see), two
small conv branches, then an MLP to a correction of the box in the R-CNN parametrisation: centre
shift over the square's side, log width and height ratios. With ``score=True`` a second MLP on the same crops predicts the IoU
the refined box will have with its person (a second-stage score, as in IoU-Net): ``Perception``
then ranks boxes by it and drops the duplicates it exposes (NMS), so the box generator may
propose more boxes than it could rank alone.

Two people side by side often come out of the box generator as one elongated box. With the
post-processing's ``split`` set (postprocess.RefinerPost), every box at least that elongated is also proposed as its two halves along
its longer side, in training and at inference, and the refiner and its score sort them out.

With ``hypotheses`` = 2 (POINetConfig's ``refiner_hypotheses``) the refiner predicts two boxes and two scores
from each proposal, as in "Detection in Crowded Scenes: One Proposal, Multiple Predictions"
(Chu et al., CVPR 2020): a proposal around two touching people may then return both. Training
pairs the two predictions with the proposal's two nearest people in whichever order costs less
(the paper's EMD loss); a proposal with one person nearby trains its other prediction's score
towards 0. Both predictions of every proposal then go to ``rescore`` with the rest (with
``set_nms``, the two do not suppress each other there: set NMS).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from drone_agent.perception.crops import crop_features, expand_square
from drone_agent.perception.postprocess import RefinerPost
from drone_agent.perception.proposals import rescore, split_proposals  # noqa: F401 - re-exported

REFINE_EXPAND = 2.0  # side of the square crop / the box's longer side
MAX_LOG_SCALE = 1.0  # |log size ratio| the refiner may apply (e = 2.7x)


def _branch(c_in: int, widths: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, c in enumerate(widths):
        layers += [nn.Conv2d(c_in, c, 3, 2 if i else 1, 1), nn.ReLU(inplace=True)]
        c_in = c
    return nn.Sequential(*layers)


def _mlp(c_in: int, hidden: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(c_in, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, c_out))


class BoxRefiner(nn.Module):
    def __init__(self, feat_channels: int, hidden: int = 128, score: bool = False, image_crop: int = 16,
                 hypotheses: int = 1):
        super().__init__()
        if image_crop not in (8, 16, 32, 64):
            raise ValueError(f"expected an image crop side of 8, 16, 32 or 64, got {image_crop}")
        if hypotheses not in (1, 2):
            raise ValueError(f"expected 1 or 2 refiner hypotheses, got {hypotheses}")
        self.image_crop, self.hypotheses = image_crop, hypotheses
        self.maps = _branch(feat_channels + 1, (32, 32))  # F_t + S, 8 x 8 -> 4 x 4
        self.image = _branch(3, (16,) + (32,) * (image_crop.bit_length() - 3))  # RGB, image_crop^2 -> 4 x 4
        self.mlp = _mlp(2 * 32 * 16 + 2, hidden, 4 * hypotheses)
        nn.init.zeros_(self.mlp[-1].weight)  # starts as the identity
        nn.init.zeros_(self.mlp[-1].bias)
        self.score = _mlp(2 * 32 * 16 + 2, hidden, hypotheses) if score else None

    def inputs(self, features: Tensor, seg_prob: Tensor, image: Tensor, boxes_px: Tensor, batch_idx: Tensor,
               stride: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(map crops (N, C + 1, 8, 8), image crops (N, 3, image_crop, image_crop), log box size (N, 2), squares (N, 4))
        for boxes in input pixels; features (B, C, h, w), seg_prob (B, 1, h, w), image (B, 3, H, W) in [0, 1]."""
        sq = expand_square(boxes_px, REFINE_EXPAND)
        # crop F_t and S apart and join the crops: joining the whole maps first copies them every frame
        maps = torch.cat([crop_features(features, sq, batch_idx, stride, 8), crop_features(seg_prob, sq, batch_idx, stride, 8)], 1)
        img = crop_features(image, sq, batch_idx, 1, self.image_crop) - 0.5
        wh = (boxes_px[:, 2:] - boxes_px[:, :2]).clamp(min=1.0)
        return maps, img, torch.log(wh / float(stride)), sq

    def forward(self, maps: Tensor, img: Tensor, log_wh: Tensor) -> tuple[Tensor, Tensor | None]:
        """Corrections (N, K, 4) for K = ``hypotheses``: dx, dy (over the square's side), log w ratio,
        log h ratio; and the logits (N, K) of the refined boxes' IoU with their people (None
        without a score head)."""
        z = torch.cat([self.maps(maps).flatten(1), self.image(img).flatten(1), log_wh], dim=1)
        return self.mlp(z).view(-1, self.hypotheses, 4), (self.score(z) if self.score is not None else None)


def apply_hypotheses(boxes_px: Tensor, squares: Tensor, deltas: Tensor) -> Tensor:
    """(N * K, 4): the K corrections (N, K, 4) of every box, applied; box i's come at rows i * K ..."""
    k = deltas.shape[1]
    return apply_deltas(boxes_px.repeat_interleave(k, 0), squares.repeat_interleave(k, 0), deltas.reshape(-1, 4))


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
def refine_boxes(refiner: BoxRefiner, features: Tensor, seg_prob: np.ndarray, image: Tensor, boxes_map,
                 stride: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(refined boxes (N * K, 4) in map cells, predicted IoU (N * K,) or None without a score head),
    numpy float32, for one image's boxes in map cells (box i's K hypotheses come at rows i * K ...);
    features (1, C, h, w), seg_prob (h, w) (S as the box generator saw it), image (1, 3, H, W)."""
    if len(boxes_map) == 0:
        return boxes_map, (np.zeros((0,), np.float32) if refiner.score is not None else None)
    b = torch.as_tensor(np.asarray(boxes_map, np.float32)) * stride
    idx = torch.zeros(len(b), dtype=torch.int64)
    seg = torch.from_numpy(np.ascontiguousarray(seg_prob, np.float32))[None, None]
    maps, img, log_wh, sq = refiner.inputs(features, seg, image, b, idx, stride)
    deltas, logits = refiner(maps, img, log_wh)
    b = apply_hypotheses(b, sq, deltas)
    iou = None if logits is None else torch.sigmoid(logits).reshape(-1).numpy().astype(np.float32)
    return (b / stride).numpy().astype(np.float32), iou


def second_look(refiner: BoxRefiner, post: RefinerPost, features: Tensor, seg_prob: np.ndarray, image: Tensor,
                boxes_map: np.ndarray, scores: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """The refiner on one image's decoded boxes (map cells) and scores: ``split_proposals`` at
    ``post.split``, ``refine_boxes``, then ``rescore``."""
    boxes_map, scores = split_proposals(boxes_map, scores, post.split)
    refined, iou = refine_boxes(refiner, features, seg_prob, image, boxes_map, stride)
    return rescore(post, refiner.hypotheses, refined, np.repeat(scores, refiner.hypotheses), iou)
