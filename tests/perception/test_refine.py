"""POINet's box refiner: deltas round-trip, identity at init, the training stage on tiny data."""

import numpy as np
import torch

from drone_agent.perception.pipeline import Perception, read_checkpoint
from drone_agent.perception.poinet import POINet, POINetConfig
from drone_agent.perception.refine import BoxRefiner, apply_deltas, refine_boxes, target_deltas

torch.set_num_threads(1)


def test_target_deltas_invert_apply_deltas():
    rng = np.random.default_rng(0)
    boxes = torch.tensor(rng.uniform(10, 50, (20, 2)), dtype=torch.float32)
    boxes = torch.cat([boxes, boxes + torch.tensor(rng.uniform(3, 30, (20, 2)), dtype=torch.float32)], 1)
    truth = boxes + torch.tensor(rng.uniform(-3, 3, (20, 4)), dtype=torch.float32)
    sq = boxes * 0 + torch.tensor([0.0, 0.0, 40.0, 40.0])
    back = apply_deltas(boxes, sq, target_deltas(boxes, sq, truth))
    assert torch.allclose(back, truth, atol=1e-4)


def test_a_fresh_refiner_leaves_boxes_alone():
    net = POINet(POINetConfig(box_refiner=True)).eval()
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        out = net(x)
    boxes = np.array([[2.0, 3.0, 6.0, 9.0], [10.0, 1.0, 12.5, 4.0]], np.float32)
    assert np.allclose(refine_boxes(net.box_refiner, out["features"], torch.sigmoid(out["seg_logits"])[0, 0].numpy(), x, boxes, 4), boxes, atol=1e-5)
    assert isinstance(net.box_refiner, BoxRefiner) and POINet(POINetConfig()).box_refiner is None
