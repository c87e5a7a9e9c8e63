"""Ground-truth S and R by the paper's equations, on hand cases."""

import numpy as np
import pytest

from drone_agent.training.targets import encode_targets


def test_empty():
    seg, reg = encode_targets(np.zeros((0, 4)), (6, 8), 4)
    assert seg.shape == (6, 8) and reg.shape == (2, 6, 8)
    assert not seg.any() and not reg.any()


def test_equations_on_an_aligned_box():
    # box of 4 x 2 cells at stride 1: cells x 1..4, y 2..3
    seg, reg = encode_targets(np.array([[1, 2, 5, 4]]), (6, 8), 1)
    assert seg.sum() == 8 and seg[2:4, 1:5].all()
    w, h = 4.0, 2.0
    alpha, cos_t, sin_t = np.hypot(w, h), w / np.hypot(w, h), h / np.hypot(w, h)
    ix, iy = 1.5, 2.5  # centre of the top-left cell
    assert reg[0, 2, 1] == pytest.approx(((5 - ix) * cos_t + (4 - iy) * sin_t) / alpha)
    assert reg[1, 2, 1] == pytest.approx(((ix - 1) * cos_t + (iy - 2) * sin_t) / alpha)
    assert np.allclose((reg[0] + reg[1])[seg > 0], 1.0)
    assert not reg[:, seg == 0].any()
    # r0 is largest at the top-left cell, r1 at the bottom-right one
    assert np.unravel_index(np.argmax(reg[0]), seg.shape) == (2, 1)
    assert np.unravel_index(np.argmax(reg[1]), seg.shape) == (3, 4)


def test_r0_is_1_at_the_top_left_corner_and_r1_at_the_bottom_right():
    # a large box at stride 1: the corner cells' centres are half a cell from the true corners,
    # so r0 at the top-left cell tends to 1 as the box grows
    seg, reg = encode_targets(np.array([[0, 0, 200, 100]]), (100, 200), 1)
    assert reg[0, 0, 0] == pytest.approx(1.0, abs=0.01)
    assert reg[1, 99, 199] == pytest.approx(1.0, abs=0.01)
    assert reg[0, 99, 199] == pytest.approx(0.0, abs=0.01)


def test_stride_divides_pixels():
    seg4, reg4 = encode_targets(np.array([[8, 8, 24, 40]]), (16, 16), 4)
    seg1, reg1 = encode_targets(np.array([[2, 2, 6, 10]]), (16, 16), 1)
    assert np.array_equal(seg4, seg1) and np.allclose(reg4, reg1)


def test_smaller_box_owns_the_overlap():
    big, small = [0, 0, 6, 6], [4, 4, 8, 8]
    for order in ([big, small], [small, big]):
        seg, reg = encode_targets(np.array(order), (10, 10), 1)
        _, reg_small = encode_targets(np.array([small]), (10, 10), 1)
        assert np.allclose(reg[:, 4:8, 4:8], reg_small[:, 4:8, 4:8])


@pytest.mark.parametrize("box", [[10.2, 10.3, 10.9, 11.6], [3.1, 3.1, 3.4, 3.4]])
def test_tiny_box_owns_its_centre_cell(box):
    seg, reg = encode_targets(np.array([box]), (20, 20), 1)
    cx, cy = int((box[0] + box[2]) / 2), int((box[1] + box[3]) / 2)
    assert seg.sum() >= 1 and seg[cy, cx] == 1
    assert reg[0, cy, cx] + reg[1, cy, cx] == pytest.approx(1.0)
    assert 0 <= reg[0, cy, cx] <= 1


@pytest.mark.parametrize("box", [[5, 5, 5, 9], [5, 9, 9, 5], [-20, -20, -10, -10]])
def test_degenerate_or_outside_boxes_are_ignored(box):
    seg, reg = encode_targets(np.array([box]), (12, 12), 1)
    assert not seg.any()


def test_person_weights_sum_to_one_per_person_whatever_its_size():
    from drone_agent.training.targets import encode_targets_weighted

    boxes = np.array([[0, 0, 40, 80], [60, 0, 100, 40], [50, 50, 53, 53], [20, 20, 28, 28]])  # the last inside the first
    seg, reg, weight = encode_targets_weighted(boxes, (32, 32), 4)
    plain_seg, plain_reg = encode_targets(boxes, (32, 32), 4)
    assert np.array_equal(seg, plain_seg) and np.array_equal(reg, plain_reg)
    assert weight.sum() == pytest.approx(4.0) and not weight[seg == 0].any()
    assert weight[15, 2] == pytest.approx(1 / (200 - 4))  # the large one: 10 x 20 cells less the 2 x 2 it lost
    assert weight[5, 5] == pytest.approx(1 / 4) and weight[12, 12] == pytest.approx(1.0)  # the overlap's owner; a 3 px box
    _, _, empty = encode_targets_weighted(np.zeros((0, 4)), (6, 8), 4)
    assert empty.shape == (6, 8) and not empty.any()


def test_balanced_loss_weighs_a_missed_small_person_as_a_missed_large_one():
    import torch

    from drone_agent.training.losses import bce_loss, poinet_loss
    from drone_agent.training.targets import encode_targets_weighted

    boxes = np.array([[0, 0, 64, 64], [100, 100, 104, 104]])  # 256 cells and 1 cell at stride 4
    seg, reg, weight = (torch.from_numpy(a)[None] for a in encode_targets_weighted(boxes, (32, 32), 4))
    seg, weight = seg[:, None], weight[:, None]
    hit = torch.where(seg > 0, 6.0, -6.0)  # every cell right
    miss_small, miss_large = hit.clone(), hit.clone()
    miss_small[0, 0, 25, 25] = -6.0
    miss_large[0, 0, :16, :16] = -6.0
    out = lambda logits: {"seg_logits": logits, "reg": reg.clone()}  # noqa: E731
    balanced = [float(poinet_loss(out(x), seg, reg, seg_loss="balanced", weight=weight)["seg"]) for x in (miss_small, miss_large)]
    plain = [float(bce_loss(x, seg)) for x in (miss_small, miss_large)]
    assert balanced[0] == pytest.approx(balanced[1], rel=0.01)  # each person missed whole: the same loss
    assert plain[1] > 100 * plain[0]  # plain BCE hardly sees the small one
    with pytest.raises(ValueError, match="person weights"):
        poinet_loss(out(hit), seg, reg, seg_loss="balanced")
