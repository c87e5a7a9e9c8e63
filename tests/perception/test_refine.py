"""POINet's box refiner: deltas round-trip, identity at init, the score head, the second look."""

import numpy as np
import pytest
import torch

from drone_agent.perception.crops import expand_square
from drone_agent.perception.poinet import POINet, POINetConfig
from drone_agent.perception.postprocess import RefinerPost
from drone_agent.perception.refine import (
    REFINE_EXPAND,
    BoxRefiner,
    apply_deltas,
    refine_boxes,
    second_look,
    split_proposals,
    target_deltas,
)
from drone_agent.training.box_refiner import box_iou_pairs, pair_loss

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
    refined, iou = refine_boxes(net.box_refiner, out["features"], torch.sigmoid(out["seg_logits"])[0, 0].numpy(), x, boxes, 4)
    assert np.allclose(refined, boxes, atol=1e-5) and iou is None
    assert isinstance(net.box_refiner, BoxRefiner) and POINet(POINetConfig()).box_refiner is None


def test_box_iou_pairs():
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 1.0, 1.0]])
    b = torch.tensor([[0.0, 0.0, 2.0, 2.0], [1.0, 0.0, 3.0, 2.0], [5.0, 5.0, 6.0, 6.0]])
    assert torch.allclose(box_iou_pairs(a, b), torch.tensor([1.0, 1 / 3, 0.0]))


def _scoring_net(hypotheses: int = 1, **post):
    """A fresh scoring refiner, its post-processing (RefinerPost; NMS off unless given) and one input's maps."""
    net = POINet(POINetConfig(box_refiner=True, refiner_score=True, refiner_hypotheses=hypotheses)).eval()
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        out = net(x)
    return net, RefinerPost(**{"nms_iou": 1.0, **post}), x, out, torch.sigmoid(out["seg_logits"])[0, 0].numpy()


def test_the_score_head_ranks_and_nms_drops_duplicates():
    net, post, x, out, seg = _scoring_net(nms_iou=0.5, score_weight=1.0)
    with torch.no_grad():  # a score head that prefers tall boxes (log h is the last input)
        head = net.box_refiner.score[-1]
        head.weight.zero_(), head.bias.zero_()
        net.box_refiner.score[0].weight.zero_(), net.box_refiner.score[0].bias.zero_()
        net.box_refiner.score[0].weight[0, -1] = 1.0
        head.weight[0, 0] = 1.0
    boxes = np.array([[2.0, 2.0, 6.0, 6.0], [2.0, 2.0, 6.0, 6.5], [14.0, 2.0, 16.0, 12.0]], np.float32)
    refined, iou = refine_boxes(net.box_refiner, out["features"], seg, x, boxes, 4)
    assert iou.shape == (3,) and np.all((iou > 0) & (iou < 1)) and iou[2] > iou[1] > iou[0]
    kept, scores = second_look(net.box_refiner, post, out["features"], seg, x, boxes, np.full(3, 0.9, np.float32), 4)
    assert np.allclose(kept, boxes[[2, 1]], atol=1e-5)  # the first two overlap at IoU 0.89: the lower score goes
    assert np.allclose(scores, iou[[2, 1]], atol=1e-6) and scores.dtype == np.float32


def test_the_score_weight_mixes_the_box_score_in():
    net, post, x, out, seg = _scoring_net(score_weight=0.5)
    boxes = np.array([[2.0, 2.0, 6.0, 6.0]], np.float32)
    _, iou = refine_boxes(net.box_refiner, out["features"], seg, x, boxes, 4)
    _, scores = second_look(net.box_refiner, post, out["features"], seg, x, boxes, np.array([0.25], np.float32), 4)
    assert np.allclose(scores, np.sqrt(0.25 * iou), atol=1e-6)
    empty, s0 = second_look(net.box_refiner, post, out["features"], seg, x, np.zeros((0, 4), np.float32),
                            np.zeros((0,), np.float32), 4)
    assert empty.shape == (0, 4) and s0.shape == (0,)


def test_split_proposals_adds_the_halves_of_elongated_boxes_only():
    boxes = np.array([[0, 0, 20, 10], [0, 0, 10, 10], [5, 0, 9, 16]], np.float32)  # wide 2:1, square, tall 4:1
    scores = np.array([0.9, 0.8, 0.7], np.float32)
    out, s = split_proposals(boxes, scores, 1.6)
    assert np.array_equal(out[:3], boxes) and np.array_equal(s[:3], scores)
    assert sorted(map(tuple, out[3:].tolist())) == [(0, 0, 10, 10), (5, 0, 9, 8), (5, 8, 9, 16), (10, 0, 20, 10)]
    assert sorted(s[3:].tolist()) == pytest.approx([0.7, 0.7, 0.9, 0.9])
    for ratio in (0.0, 4.5):  # off, or nothing that elongated
        same, s2 = split_proposals(boxes, scores, ratio)
        assert np.array_equal(same, boxes) and np.array_equal(s2, scores)
    empty, s3 = split_proposals(np.zeros((0, 4), np.float32), np.zeros((0,), np.float32), 1.6)
    assert empty.shape == (0, 4) and s3.shape == (0,)


def test_second_look_refines_the_split_halves_too():
    net, post, x, out, seg = _scoring_net(split=1.6)  # fresh refiner: identity deltas, NMS off
    boxes = np.array([[2.0, 2.0, 10.0, 6.0]], np.float32)
    kept, scores = second_look(net.box_refiner, post, out["features"], seg, x, boxes, np.array([0.5], np.float32), 4)
    assert sorted(map(tuple, kept.tolist())) == [(2.0, 2.0, 6.0, 6.0), (2.0, 2.0, 10.0, 6.0), (6.0, 2.0, 10.0, 6.0)]
    assert scores.shape == (3,)


def test_a_two_hypothesis_refiner_returns_two_boxes_for_each():
    net, post, x, out, seg = _scoring_net(hypotheses=2, nms_iou=1.0)  # fresh: both hypotheses are the identity
    boxes = np.array([[2.0, 3.0, 6.0, 9.0], [10.0, 1.0, 12.5, 4.0]], np.float32)
    refined, iou = refine_boxes(net.box_refiner, out["features"], seg, x, boxes, 4)
    assert np.allclose(refined, boxes[[0, 0, 1, 1]], atol=1e-5) and iou.shape == (4,)
    kept, scores = second_look(net.box_refiner, post, out["features"], seg, x, boxes, np.array([0.9, 0.8], np.float32), 4)
    assert kept.shape == (4, 4) and scores.shape == (4,)
    with torch.no_grad():  # hypothesis 1 moves its box right by a quarter of the square's side
        net.box_refiner.mlp[-1].bias[4] = 0.25
    refined, _ = refine_boxes(net.box_refiner, out["features"], seg, x, boxes[:1], 4)
    side = 2.0 * 6.0  # REFINE_EXPAND x the longer side, in map cells
    assert np.allclose(refined, [boxes[0], boxes[0] + [0.25 * side, 0, 0.25 * side, 0]], atol=1e-4)
    assert POINet(POINetConfig(box_refiner=True)).box_refiner.hypotheses == 1
    with pytest.raises(ValueError, match="hypotheses"):
        BoxRefiner(8, hypotheses=3)


def _pair_examples(boxes, truth, truth2, matched2):
    sq = expand_square(boxes, REFINE_EXPAND)
    return {"boxes": boxes, "squares": sq, "truth": truth, "truth2": truth2, "targets": target_deltas(boxes, sq, truth),
            "targets2": target_deltas(boxes, sq, truth2), "matched": torch.ones(len(boxes), dtype=torch.bool),
            "matched2": torch.as_tensor(matched2)}


def test_pair_loss_takes_the_cheaper_pairing_and_trains_a_lone_second_score_to_zero():
    boxes = torch.tensor([[0.0, 0.0, 20.0, 20.0], [40.0, 0.0, 50.0, 20.0]])
    truth = torch.tensor([[0.0, 0.0, 10.0, 20.0], [40.0, 0.0, 50.0, 20.0]])
    truth2 = torch.tensor([[10.0, 0.0, 20.0, 20.0], [40.0, 0.0, 50.0, 20.0]])  # the second box has one person
    ex = _pair_examples(boxes, truth, truth2, [True, False])
    # box 0: hypothesis 0 finds the second person, 1 the first (the swap); box 1: hypothesis 0 is exact
    deltas = torch.stack([torch.stack([ex["targets2"][0], ex["targets"][0]]),
                          torch.stack([ex["targets"][1], ex["targets"][1] + 0.3])])
    assert float(pair_loss(deltas, None, ex)) == pytest.approx(0.0, abs=1e-6)
    unswapped = torch.stack([deltas[0].flip(0), deltas[1]])
    assert float(pair_loss(unswapped, None, ex)) == pytest.approx(0.0, abs=1e-6)  # the other pairing is as good
    off = deltas.clone()
    off[0, 0, 0] += 0.2
    assert float(pair_loss(off, None, ex)) > 0.01
    # scores: right when box 0's both hypotheses are sure (IoU 1) and box 1's second is sure it is nobody
    big = 30.0
    logits = torch.tensor([[big, big], [big, -big]])
    assert float(pair_loss(deltas, logits, ex)) < 1e-3
    assert float(pair_loss(deltas, torch.tensor([[big, big], [big, big]]), ex)) > 0.5  # a duplicate scored high


def test_set_nms_keeps_both_hypotheses_of_a_box():
    from dataclasses import replace

    from drone_agent.perception.refine import rescore

    post = RefinerPost(nms_iou=0.5)
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [0, 1, 10, 11], [30, 0, 40, 10]], np.float32)  # two boxes in, two out each
    scores, iou = np.ones(4, np.float32), np.array([0.9, 0.8, 0.7, 0.6], np.float32)
    kept, _ = rescore(post, 2, boxes, scores, iou)
    assert kept.tolist() == boxes[[0]].tolist() + boxes[[3]].tolist()
    kept, s = rescore(replace(post, set_nms=True), 2, boxes, scores, iou)
    assert kept.tolist() == boxes[[0, 1, 3]].tolist() and np.allclose(s, [0.9, 0.8, 0.6])
