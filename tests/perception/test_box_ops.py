import numpy as np
import pytest

from common.errors import ConfigError
from drone_agent.perception.box_ops import ios_matrix, iou_matrix, nms

A = (0, 0, 10, 10)
A_SHIFT = (1, 0, 11, 10)      # IoU with A = 90 / 110 = 0.818
A_HALF = (5, 0, 15, 10)       # IoU with A = 50 / 150 = 0.333
FAR = (100, 100, 110, 120)


@pytest.mark.parametrize(
    "boxes, scores, iou_thr, score_thr, expected",
    [
        ([], [], 0.5, 0.0, []),
        ([A], [0.3], 0.5, 0.0, [0]),
        ([A, A_SHIFT], [0.4, 0.9], 0.5, 0.0, [1]),               # the higher score wins
        ([A, A_HALF], [0.9, 0.8], 0.5, 0.0, [0, 1]),             # below the IoU threshold: both kept
        ([A, A_HALF], [0.9, 0.8], 0.3, 0.0, [0]),
        ([A, A_SHIFT, FAR], [0.9, 0.8, 0.7], 0.5, 0.0, [0, 2]),
        ([A, FAR], [0.9, 0.05], 0.5, 0.1, [0]),                  # score threshold
        ([A, A], [0.5, 0.5], 0.5, 0.0, [0]),                     # ties: lower index first
        ([A_SHIFT, A, A_HALF], [0.5, 0.9, 0.6], 0.5, 0.0, [1, 2]),  # A suppresses A_SHIFT, not A_HALF
    ],
)
def test_nms_cases(boxes, scores, iou_thr, score_thr, expected):
    keep = nms(np.array(boxes, dtype=np.float32).reshape(-1, 4), np.array(scores, dtype=np.float32), iou_thr, score_thr)
    assert keep.dtype == np.int64
    assert keep.tolist() == expected


def test_iou_matrix_values_and_degenerate_boxes():
    iou = iou_matrix(np.array([A, (3, 3, 3, 9)]), np.array([A_SHIFT, A_HALF, A]))
    np.testing.assert_allclose(iou[0], [90 / 110, 50 / 150, 1.0])
    np.testing.assert_allclose(iou[1], 0.0)  # zero-area box
    assert iou_matrix(np.zeros((0, 4)), np.array([A])).shape == (0, 1)


def test_ios_matrix_is_one_for_a_box_inside_another():
    inner = (2, 2, 6, 6)
    ios = ios_matrix(np.array([inner, A_HALF, (3, 3, 3, 9)]), np.array([A]))
    np.testing.assert_allclose(ios[:, 0], [1.0, 0.5, 0.0])
    np.testing.assert_allclose(ios_matrix(np.array([A]), np.array([inner])), [[1.0]])  # symmetric


def test_bad_input():
    with pytest.raises(ConfigError):
        nms(np.zeros((2, 4)), np.zeros(3))
    with pytest.raises(ConfigError):
        nms(np.zeros((1, 4)), np.zeros(1), iou_thr=1.5)
    with pytest.raises(ConfigError, match="group"):
        nms(np.zeros((2, 4)), np.zeros(2), groups=np.zeros(3))


def test_set_nms_keeps_the_boxes_of_one_group_together():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [0, 1, 10, 11], [30, 0, 40, 10]], np.float32)  # 0-2 overlap
    scores = np.array([0.9, 0.8, 0.7, 0.6], np.float32)
    assert nms(boxes, scores, 0.5).tolist() == [0, 3]
    # boxes 0 and 1 came from one proposal: 1 survives 0; box 2 (another proposal) still goes, dropped by 0
    assert nms(boxes, scores, 0.5, groups=np.array([0, 0, 1, 2])).tolist() == [0, 1, 3]
    assert nms(boxes, scores, 0.5, groups=np.arange(4)).tolist() == [0, 3]  # one box per group: plain NMS


def test_centre_hits_says_whose_box_holds_each_centre_and_how_far_the_centres_are():
    from drone_agent.perception.box_ops import centre_hits

    a = np.array([[22, 30, 30, 42], [60, 60, 70, 70]], float)  # centres (26, 36) and (65, 65)
    b = np.array([[0, 0, 30, 60], [20, 10, 50, 70], [100, 100, 130, 160]], float)  # centres (15, 30), (35, 40), (115, 130)
    inside, d2 = centre_hits(a, b)
    assert inside.tolist() == [[True, True, False], [False, False, False]]
    np.testing.assert_allclose(d2[0], [11 ** 2 + 6 ** 2, 9 ** 2 + 4 ** 2, 89 ** 2 + 94 ** 2])
    assert centre_hits(np.zeros((0, 4)), b)[0].shape == (0, 3)
