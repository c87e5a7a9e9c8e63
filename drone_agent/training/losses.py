"""Detection losses of POINet: S by focal loss, BCE or person-balanced BCE, plus dice; R by L1 masked to the people."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

FOCAL_ALPHA = 0.25
FOCAL_GAMMA = 2.0


def focal_loss(logits: Tensor, target: Tensor, alpha: float = FOCAL_ALPHA, gamma: float = FOCAL_GAMMA) -> Tensor:
    """Sigmoid focal loss summed over cells and divided by the positive count (at least 1)."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    a_t = alpha * target + (1 - alpha) * (1 - target)
    return (a_t * (1 - p_t) ** gamma * ce).sum() / target.sum().clamp(min=1.0)


def bce_loss(logits: Tensor, target: Tensor) -> Tensor:
    """Binary cross-entropy summed over cells and divided by the positive count (at least 1):
    positives and negatives weigh about the same in total, and S stays calibrated (focal loss
    with alpha 0.25 left S near 0.4 on people, under the 0.5 the box generator cuts at)."""
    return F.binary_cross_entropy_with_logits(logits, target, reduction="sum") / target.sum().clamp(min=1.0)


def balanced_bce_loss(logits: Tensor, target: Tensor, weight: Tensor) -> Tensor:
    """Binary cross-entropy in which every person weighs the same, whatever its size: a positive
    cell counts ``weight`` (targets.encode_targets_weighted: 1 / the person's cells) scaled so the
    positives' total stays their count, a negative cell counts 1; divided by the positive count as
    ``bce_loss``. With plain BCE a person 30 px tall owns about 50 cells at stride 4 and one 4 px
    tall owns one, so the loss is made almost wholly of the large people."""
    positives = target.sum()
    pos_w = weight * (positives / weight.sum().clamp(min=1e-6))
    w = torch.where(target > 0.5, pos_w, torch.ones_like(target))
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    return (w * ce).sum() / positives.clamp(min=1.0)


SEG_LOSSES = {"focal": focal_loss, "bce": bce_loss, "balanced": balanced_bce_loss}


def dice_loss(logits: Tensor, target: Tensor, eps: float = 1.0) -> Tensor:
    """1 - soft dice per image, averaged over the batch."""
    p = torch.sigmoid(logits).flatten(1)
    t = target.flatten(1)
    inter = (p * t).sum(1)
    return (1 - (2 * inter + eps) / (p.sum(1) + t.sum(1) + eps)).mean()


def masked_l1(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Mean absolute error of R over the cells where mask (B, 1, h, w) is 1, both channels."""
    m = mask.expand_as(pred)
    return (torch.abs(pred - target) * m).sum() / m.sum().clamp(min=1.0)


def poinet_loss(outputs: dict[str, Tensor], seg: Tensor, reg: Tensor, reg_weight: float = 2.0,
                seg_loss: str = "bce", weight: Tensor | None = None) -> dict[str, Tensor]:
    """{"loss", "seg", "dice", "reg"} for outputs of POINet and targets seg (B, 1, h, w), reg (B, 2, h, w);
    ``weight`` (B, 1, h, w), the person weights of targets.encode_targets_weighted, is what the
    "balanced" S loss needs (the others do not use it)."""
    logits = outputs["seg_logits"]
    if logits.shape != seg.shape or outputs["reg"].shape != reg.shape:
        raise ValueError(f"expected targets of shapes {tuple(logits.shape)} / {tuple(outputs['reg'].shape)}, "
                         f"got {tuple(seg.shape)} / {tuple(reg.shape)}")
    if seg_loss not in SEG_LOSSES:
        raise ValueError(f"expected seg_loss in {tuple(SEG_LOSSES)}, got {seg_loss!r}")
    if seg_loss == "balanced":
        if weight is None or weight.shape != seg.shape:
            raise ValueError(f"expected person weights of shape {tuple(seg.shape)} for the balanced S loss, got "
                             f"{None if weight is None else tuple(weight.shape)}")
        l_seg = balanced_bce_loss(logits, seg, weight)
    else:
        l_seg = SEG_LOSSES[seg_loss](logits, seg)
    l_dice = dice_loss(logits, seg)
    l_reg = masked_l1(outputs["reg"], reg, seg)
    return {"loss": l_seg + l_dice + reg_weight * l_reg, "seg": l_seg, "dice": l_dice, "reg": l_reg}
