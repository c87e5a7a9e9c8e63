"""Dense-proposal baseline: target encoding, decoding of ideal outputs, forward shapes."""

import numpy as np
import pytest
import torch

from drone_agent.perception.box_ops import iou_matrix
from drone_agent.perception.dense import DenseBaseline, DenseBaselineConfig, decode_dense
from drone_agent.training.baseline import dense_encode, dense_loss

torch.set_num_threads(1)


def ideal_outputs(t: dict) -> dict:
    """Network outputs that reproduce the targets exactly (logits of +-12)."""
    obj = torch.from_numpy(t["obj"])[None]
    ctr = torch.from_numpy(t["ctr"]).clamp(1e-4, 1 - 1e-4)[None]
    return {"obj_logits": (obj * 24 - 12), "ctr_logits": torch.log(ctr / (1 - ctr)), "ltrb": torch.from_numpy(t["ltrb"])[None]}


@pytest.mark.parametrize(
    "boxes_px",
    [
        np.zeros((0, 4)),
        np.array([[16, 16, 40, 80]]),
        np.array([[16, 16, 40, 80], [40, 16, 64, 80], [100, 100, 106, 114]]),  # touching + tiny
    ],
)
def test_ideal_outputs_decode_to_the_boxes(boxes_px):
    t = dense_encode(boxes_px, (40, 40), 4)
    assert t["obj"].shape == (1, 40, 40) and t["ltrb"].shape == (4, 40, 40)
    found, scores = decode_dense(ideal_outputs(t))
    assert len(found) == len(boxes_px)
    if len(boxes_px):
        assert (iou_matrix(boxes_px / 4.0, found).max(axis=1) >= 0.9).all()


def test_forward_shapes_and_loss():
    net = DenseBaseline(DenseBaselineConfig(lateral_channels=4, head_channels=8)).train()
    out = net(torch.rand(2, 3, 64, 64))
    assert out["obj_logits"].shape == (2, 1, 16, 16) and out["ltrb"].shape == (2, 4, 16, 16)
    assert (out["ltrb"] > 0).all()
    t = [dense_encode(np.array([[8, 8, 20, 40]]), (16, 16), 4) for _ in range(2)]
    batch = {k: torch.from_numpy(np.stack([x[k] for x in t])) for k in t[0]}
    losses = dense_loss(out, batch)
    assert set(losses) == {"loss", "seg", "ctr", "ltrb"} and torch.isfinite(losses["loss"])
    losses["loss"].backward()
