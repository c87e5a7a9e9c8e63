"""The box generator: the round trip boxes -> ground-truth maps -> boxes, edge cases, mapping."""

import numpy as np
import pytest

from common.errors import ConfigError, WeightsError
from drone_agent.perception.boxes import BoxConfig, generate_boxes, map_boxes_to_frame
from drone_agent.training.targets import encode_targets

H, W = 40, 60  # map cells


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix (len(a), len(b))."""
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = lambda c: (c[:, 2] - c[:, 0]) * (c[:, 3] - c[:, 1])  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None, :] - inter)


def random_layout(rng: np.random.Generator) -> np.ndarray:
    """Cell-aligned person-like boxes (1 to 12 cells tall, tiny ones included). Groups do not
    touch each other; inside a group a second person stands right of the first, either touching
    it (shifted up or down by up to one cell) or overlapping it by up to half its width and one
    cell higher, so that no person's corner cell is hidden by the other (a hidden corner cannot
    be found: that person comes back cut to what is visible)."""
    boxes: list[list[float]] = []
    for _ in range(rng.integers(0, 9)):
        bh = int(rng.choice([1, 2, 3, 5, 8, 12]))
        bw = max(1, round(bh * rng.uniform(0.3, 1.0)))
        x0, y0 = int(rng.integers(0, W - bw)), int(rng.integers(0, H - bh))
        group = [[x0, y0, x0 + bw, y0 + bh]]
        if rng.random() < 0.4:
            overlap = 0 if rng.random() < 0.5 or bw < 2 else int(rng.integers(1, bw // 2 + 1))
            xb, dy = x0 + bw - overlap, (int(rng.integers(-1, 2)) if overlap == 0 else -1)
            group.append([xb, y0 + dy, xb + bw, y0 + bh + dy])
        g = np.array(group, float)
        g[:, [0, 2]] = np.clip(g[:, [0, 2]], 0, W)
        g[:, [1, 3]] = np.clip(g[:, [1, 3]], 0, H)
        g = g[(g[:, 2] > g[:, 0]) & (g[:, 3] > g[:, 1])]
        hull = [g[:, 0].min() - 1, g[:, 1].min() - 1, g[:, 2].max() + 1, g[:, 3].max() + 1]
        if all(not (hull[0] < o[2] and o[0] < hull[2] and hull[1] < o[3] and o[1] < hull[3]) for o in boxes):
            boxes += g.tolist()
    return np.array(boxes, float).reshape(-1, 4)


def test_round_trip_on_many_random_layouts():
    rng = np.random.default_rng(2024)
    ious, touching = [], 0
    extra = {False: [0, 0], True: [0, 0]}  # overlapping layout? -> [found boxes, matching nobody]
    for _ in range(400):
        boxes = random_layout(rng)
        seg, reg = encode_targets(boxes * 4, (H, W), 4)
        found, scores = generate_boxes(seg, reg)
        if len(boxes) == 0:
            assert len(found) == 0
            continue
        assert len(found) > 0 and ((scores > 0) & (scores <= 1)).all()
        m = iou(boxes, found.astype(float))
        ious += list(m.max(axis=1))
        touching += int((iou(boxes, boxes + [[-0.5, -0.5, 0.5, 0.5]]) > 0).sum() - len(boxes))
        overlapping = bool((iou(boxes, boxes) > 0).sum() > len(boxes))
        extra[overlapping][0] += len(found)
        extra[overlapping][1] += int((m.max(axis=0) < 0.9).sum())
    ious = np.array(ious)
    assert len(ious) > 800 and touching > 50  # the layouts do hold many touching people
    assert (ious >= 0.9).mean() >= 0.995, f"{(ious < 0.9).sum()} of {len(ious)} people not recovered"
    # extra boxes: rare where people only touch; more where they overlap (the known limit)
    assert extra[False][1] <= 0.05 * extra[False][0], extra
    assert extra[True][1] <= 0.3 * extra[True][0], extra


@pytest.mark.parametrize(
    "boxes",
    [
        [[10, 10, 11, 11]],  # a single cell
        [[10, 10, 11, 12], [11, 10, 12, 12]],  # two 1-cell-wide people side by side
        [[5, 5, 9, 15], [9, 5, 13, 15]],  # touching, same height
        [[5, 5, 9, 15], [8, 4, 12, 14]],  # overlapping by one column, one cell higher
        [[20, 20, 23, 27], [23, 22, 26, 29], [26, 20, 29, 27]],  # three in a row
    ],
)
def test_hand_layouts_come_back_exactly(boxes):
    b = np.array(boxes, float)
    seg, reg = encode_targets(b * 4, (H, W), 4)
    found, scores = generate_boxes(seg, reg)
    top = found[np.argsort(-scores, kind="stable")[: len(b)]].astype(float)
    # the best-scored len(b) boxes are the people (an extra box where people overlap or touch
    # side by side, p1 of one paired with p2 of another, scores lower: R does not fit it)
    m = iou(b, top)
    assert (m.max(axis=1) >= 0.99).all() and (m.max(axis=0) >= 0.99).all()
    assert len(found) <= len(b) + 1


@pytest.mark.parametrize("refine, mean_iou", [("none", 0.75), ("diagonal", 0.8)])
def test_sub_cell_boxes_keep_most_of_their_overlap(refine, mean_iou):
    """Isolated boxes at arbitrary sub-cell positions: the cells quantise them; the refinement
    recovers part of the sub-cell extent (measured means: 0.78 none, 0.83 diagonal)."""
    rng = np.random.default_rng(7)
    ious = []
    for _ in range(300):
        bh = rng.uniform(1.5, 12)
        bw = max(1.0, bh * rng.uniform(0.35, 0.8))
        x0, y0 = rng.uniform(1, W - bw - 1), rng.uniform(1, H - bh - 1)
        b = np.array([[x0, y0, x0 + bw, y0 + bh]])
        seg, reg = encode_targets(b * 4, (H, W), 4)
        found, _ = generate_boxes(seg, reg, BoxConfig(refine=refine))
        ious.append(iou(b, found.astype(float)).max() if len(found) else 0.0)
    ious = np.array(ious)
    assert (ious >= 0.5).mean() >= 0.9 and ious.mean() >= mean_iou


def test_bad_modes_and_retired_settings():
    for bad in ({"refine": "cubic"}, {"refine": "plane"}, {"decoder": "magic"}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            BoxConfig(**bad)
    old = {**BoxConfig().to_dict(), "plane_ridge": 0.02, "component_boxes": False, "soft_mask": True}
    assert BoxConfig.from_dict(old) == BoxConfig()  # a checkpoint from before, with the removed modes off
    for on in ({"component_boxes": True}, {"soft_mask": False}):
        with pytest.raises(WeightsError, match=next(iter(on))):
            BoxConfig.from_dict({**old, **on})


def test_empty_and_below_threshold_maps():
    for seg in (np.zeros((H, W), np.float32), np.full((H, W), 0.4, np.float32)):
        b, s = generate_boxes(seg, np.zeros((2, H, W), np.float32))
        assert b.shape == (0, 4) and s.shape == (0,)
    b, s = generate_boxes(np.zeros((0, 0), np.float32), np.zeros((2, 0, 0), np.float32))
    assert b.shape == (0, 4)


def test_delta_rejects_a_box_that_is_mostly_background():
    seg, reg = encode_targets(np.array([[4, 4, 40, 40]]), (H, W), 4)  # 9 x 9 cells
    seg[3:8, 3:8] = 0.0  # punch a hole of 25 of 81 cells
    b, _ = generate_boxes(seg, reg, BoxConfig(delta=0.9))
    assert len(b) == 0
    b, _ = generate_boxes(seg, reg, BoxConfig(delta=0.6))
    assert len(b) == 1


def test_small_components_are_dropped():
    seg, reg = encode_targets(np.array([[8, 8, 12, 12], [40, 40, 60, 60]]), (H, W), 4)
    b, _ = generate_boxes(seg, reg, BoxConfig(min_component_cells=2))
    assert len(b) == 1 and b[0][0] == pytest.approx(10)


def test_bad_shapes():
    with pytest.raises(ValueError, match="expected seg"):
        generate_boxes(np.zeros((4, 4)), np.zeros((1, 4, 4)))


@pytest.mark.parametrize(
    "boxes_map, stride, scale_xy, frame_wh, expected",
    [
        (np.zeros((0, 4)), 4, (1.0, 1.0), (960, 544), np.zeros((0, 4))),
        ([[1, 2, 3, 4]], 4, (1.0, 1.0), (960, 544), [[4, 8, 12, 16]]),
        ([[1, 2, 3, 4]], 4, (0.5, 0.5), (1920, 1088), [[8, 16, 24, 32]]),
        ([[1, 2, 3, 4]], 8, (2.0, 1.0), (960, 544), [[4, 16, 12, 32]]),
        ([[-1, -1, 300, 300]], 4, (1.0, 1.0), (960, 544), [[0, 0, 960, 544]]),  # clipped to the frame
    ],
)
def test_map_boxes_to_frame(boxes_map, stride, scale_xy, frame_wh, expected):
    out = map_boxes_to_frame(np.array(boxes_map, float), stride, scale_xy, frame_wh)
    assert out.dtype == np.float32 and np.allclose(out, np.array(expected, float).reshape(-1, 4))


def test_map_boxes_to_frame_rejects_bad_scale():
    with pytest.raises(ValueError, match="scale"):
        map_boxes_to_frame(np.zeros((1, 4)), 4, (0.0, 1.0), (10, 10))


def test_moment_decoder_recovers_filled_and_blurred_boxes():
    import cv2

    truth = np.array([[5, 4, 9, 16], [30, 10, 33, 13], [44, 20, 56, 25]], float)  # separated people
    seg = np.zeros((H, W), np.float32)
    for x0, y0, x1, y1 in truth.astype(int):
        seg[y0:y1, x0:x1] = 0.9
    exact = BoxConfig(decoder="moments", moment_k=float(np.sqrt(12.0)), moment_threshold=0.5)
    boxes, scores = generate_boxes(seg, np.zeros((2, H, W), np.float32), exact)
    order = np.argsort(boxes[:, 0])
    np.testing.assert_allclose(boxes[order], truth, atol=1e-4)  # uniform box: side = sqrt(12) sigma
    np.testing.assert_allclose(scores, 0.9, atol=1e-6)
    blurred = cv2.GaussianBlur(seg, (0, 0), 0.8)  # how a trained network's S looks
    boxes, _ = generate_boxes(blurred, np.zeros((2, H, W), np.float32), BoxConfig(decoder="moments"))
    assert len(boxes) == 3 and iou(boxes, truth).max(axis=1).min() >= 0.6


def test_pooled_decoders_and_a_bad_decoder_name():
    seg, reg = encode_targets(np.array([[8, 8, 24, 48], [100, 40, 120, 72]], float), (H, W), 4)
    corners, _ = generate_boxes(seg, reg, BoxConfig())
    both, _ = generate_boxes(seg, reg, BoxConfig(decoder="both"))
    assert len(corners) == len(both) == 2  # the moment boxes of the same people are deduplicated
    with pytest.raises(ConfigError, match="decoder"):
        BoxConfig(decoder="magic")


def test_moment_decoder_splits_touching_people_at_a_dip():
    import cv2

    truth = np.array([[10, 10, 14, 20], [15, 10, 19, 20]], float)  # side by side, one column apart
    seg = np.zeros((H, W), np.float32)
    for x0, y0, x1, y1 in truth.astype(int):
        seg[y0:y1, x0:x1] = 1.0
    seg = cv2.GaussianBlur(seg, (0, 0), 0.8)  # blurred like a network's S: the blobs touch
    rz = np.zeros((2, H, W), np.float32)
    joined, _ = generate_boxes(seg, rz, BoxConfig(decoder="moments"))
    split, _ = generate_boxes(seg, rz, BoxConfig(decoder="moments", moment_split_dip=0.8))
    assert len(joined) == 1 and len(split) == 2
    assert iou(split, truth).max(axis=1).min() >= 0.6


def test_moment_decoder_drops_components_below_the_minimum_size_split_or_not():
    seg = np.zeros((H, W), np.float32)
    seg[5, 5] = 0.9  # a one-cell speck
    seg[20:30, 20:24] = 0.9
    for dip in (0.0, 0.6):
        cfg = BoxConfig(decoder="moments", min_component_cells=3, moment_split_dip=dip)
        boxes, _ = generate_boxes(seg, np.zeros((2, H, W), np.float32), cfg)
        assert len(boxes) == 1 and boxes[0, 0] > 15


def test_the_moment_decoder_needs_no_r_and_the_corner_decoders_do():
    seg = np.zeros((H, W), np.float32)
    seg[10:20, 10:14] = 0.9
    with_r, _ = generate_boxes(seg, np.zeros((2, H, W), np.float32), BoxConfig(decoder="moments"))
    without, _ = generate_boxes(seg, None, BoxConfig(decoder="moments"))
    np.testing.assert_array_equal(with_r, without)
    for decoder in ("corners", "both"):
        with pytest.raises(ValueError, match="reg"):
            generate_boxes(seg, None, BoxConfig(decoder=decoder))
