"""Tiled inference: tile geometry, the merge across tiles, and a tiled Perception (plain and joint)
that maps boxes back to frame pixels like an untiled one, with a bright-box test double detector."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.errors import ConfigError
from drone_agent.perception.boxes import BoxConfig
from drone_agent.perception.pipeline import Perception, RawDetections, build_detector, checkpoint_dict
from drone_agent.perception.poinet import POINetConfig
from drone_agent.perception.tiling import Tiling, check_input_wh, cut_boxes, merge_tiles, tile_windows

torch.set_num_threads(1)


@pytest.mark.parametrize("frame_wh", [(1920, 1080), (1436, 1959), (641, 479), (64, 48)])
@pytest.mark.parametrize("cols, rows, overlap", [(1, 1, 0.2), (2, 2, 0.2), (2, 3, 0.25), (3, 2, 0.0), (4, 4, 0.5)])
def test_tiles_cover_the_frame_with_one_size_and_the_overlap(frame_wh, cols, rows, overlap):
    w, h = frame_wh
    win = tile_windows(frame_wh, Tiling(cols, rows, overlap))
    assert win.shape == (cols * rows, 4)
    sizes = {(int(x1 - x0), int(y1 - y0)) for x0, y0, x1, y1 in win}
    assert len(sizes) == 1
    (tw, th), = sizes
    covered = np.zeros((h, w), bool)
    for x0, y0, x1, y1 in win:
        assert 0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h
        covered[y0:y1, x0:x1] = True
    assert covered.all()
    xs, ys = sorted({int(v) for v in win[:, 0]}), sorted({int(v) for v in win[:, 1]})
    assert xs[0] == 0 and ys[0] == 0 and win[:, 2].max() == w and win[:, 3].max() == h
    for starts, size in ((xs, tw), (ys, th)):  # neighbours share at least overlap x the tile's side
        for a, b in zip(starts, starts[1:]):
            assert a + size - b >= overlap * size - 1


@pytest.mark.parametrize("kw", [{"cols": 0}, {"rows": 9}, {"cols": 1.5}, {"overlap": 0.6}, {"overlap": -0.1}])
def test_bad_tilings_are_refused(kw):
    with pytest.raises(ConfigError):
        Tiling(**kw)


@pytest.mark.parametrize("wh, ok", [((960, 544), True), ((32, 4096), True), ((961, 544), False), ((0, 544), False),
                                    ((960,), False), ((5000, 544), False)])
def test_input_sizes(wh, ok):
    if ok:
        assert check_input_wh(wh) == wh
    else:
        with pytest.raises(ConfigError):
            check_input_wh(wh)


# two tiles side by side over a 200 x 100 frame: [0, 120) and [80, 200)
WINDOWS = np.array([[0, 0, 120, 100], [80, 0, 200, 100]])
FRAME_WH = (200, 100)


def test_only_inner_tile_edges_cut_boxes():
    boxes = np.array([[0, 0, 10, 10],      # tile 0 at the frame's left and top edges: whole
                      [100, 10, 120, 40],  # tile 0 at its right edge, inside the frame: cut
                      [80, 10, 95, 40],    # tile 1 at its left edge: cut
                      [180, 60, 200, 100]])  # tile 1 at the frame's corner: whole
    assert cut_boxes(boxes, np.array([0, 0, 1, 1]), WINDOWS, FRAME_WH, 1.0).tolist() == [False, True, True, False]


def test_merge_drops_cut_boxes_another_tile_sees_whole_and_duplicates():
    boxes = np.array([[100, 10, 120, 40],   # 0: tile 0, cut at x = 120; the person is [100, 130) ...
                      [100, 10, 130, 40],   # 1: ... seen whole by tile 1
                      [85, 50, 110, 90],    # 2: tile 0, whole, in the overlap
                      [86, 51, 110, 90],    # 3: tile 1, the same person: a duplicate, lower score
                      [10, 10, 20, 30],     # 4: tile 0
                      [12, 12, 22, 32]])    # 5: tile 0, overlapping 4: the same tile, both stay
    scores = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4])
    tile = np.array([0, 1, 0, 1, 0, 0])
    keep = merge_tiles(boxes, scores, tile, WINDOWS, FRAME_WH, margin_px=1.0)
    assert sorted(keep.tolist()) == [1, 2, 4, 5]


def test_a_cut_box_no_other_tile_sees_whole_stays():
    boxes = np.array([[100, 10, 120, 40]])
    assert merge_tiles(boxes, np.array([0.9]), np.array([0]), WINDOWS, FRAME_WH, margin_px=1.0).tolist() == [0]


# --------------------------------------------------------------------------- a tiled Perception

SMALL = POINetConfig(width=0.5, lateral_channels=4, head_channels=4)


def _bright_boxes(perception):
    """Test double of the detector stage: the box around the bright pixels of the network input
    (input pixels, as the network would see them), in map cells, with real features."""

    def detect_whole(frame):
        x, scale_xy = perception.prepare(frame)
        ys, xs = np.nonzero(x[0, 0].numpy() > 0.9)
        boxes = np.zeros((0, 4), np.float32) if len(xs) == 0 else \
            np.array([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], np.float32)
        h, w = frame.shape[:2]
        feats = perception.network(x)["features"]
        return RawDetections(boxes / perception.stride, np.full(len(boxes), 0.9, np.float32), feats, perception.stride,
                             scale_xy, (w, h))

    return detect_whole


@pytest.fixture(scope="module")
def detector_ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("w") / "det.pt"
    config = {**SMALL.to_dict(), "input_wh": [256, 160], "box": BoxConfig().to_dict()}
    torch.manual_seed(0)
    torch.save(checkpoint_dict("poinet", config, build_detector("poinet", config).state_dict(), {}), path)
    return path


def _frame_with_person(wh, box) -> np.ndarray:
    frame = np.full((wh[1], wh[0], 3), 60, np.uint8)
    x0, y0, x1, y1 = box
    frame[y0:y1, x0:x1] = 255
    return frame


# a 1024 x 640 frame (4x the 256 x 160 input); 2 x 2 tiles of 569 x 356 at overlap 0.2, at x 0 / 455
# and y 0 / 284
@pytest.mark.parametrize("box", [(100, 100, 140, 180),   # inside one tile
                                 (480, 290, 520, 350),   # in the overlap of all four
                                 (540, 100, 600, 180),   # across tile 0's right edge (x 569): whole in tile 1
                                 (900, 520, 960, 600)])  # near the frame's corner
def test_a_tiled_run_finds_the_same_box_as_an_untiled_one(detector_ckpt, monkeypatch, box):
    frame = _frame_with_person((1024, 640), box)
    whole = Perception.load(detector_ckpt, threads=1)
    tiled = Perception.load(detector_ckpt, threads=1, tiling=Tiling(2, 2, 0.2))
    for p in (whole, tiled):
        monkeypatch.setattr(p, "_detect_whole", _bright_boxes(p))
    a, b = whole(frame), tiled(frame)
    assert len(a) == 1 and len(b) == 1  # the tiles' copies and cut parts merged into one
    assert np.abs(a.xyxy[0] - np.asarray(box)).max() <= 1 / whole.network_scale((1024, 640)) + 0.5
    assert np.abs(b.xyxy[0] - np.asarray(box)).max() <= 1 / tiled.network_scale((1024, 640)) + 0.5
    assert tiled.network_scale((1024, 640)) > 1.5 * whole.network_scale((1024, 640))  # the point of tiling


def test_one_tile_is_the_untiled_pipeline(detector_ckpt):
    frame = np.random.default_rng(0).integers(0, 255, (200, 330, 3), dtype=np.uint8)
    a = Perception.load(detector_ckpt, threads=1)(frame)
    b = Perception.load(detector_ckpt, threads=1, tiling=Tiling(1, 1))(frame)
    np.testing.assert_array_equal(a.xyxy, b.xyxy)
    np.testing.assert_array_equal(a.conf, b.conf)


def test_input_size_replaces_the_checkpoint_s(detector_ckpt):
    p = Perception.load(detector_ckpt, threads=1, input_wh=(512, 320))
    assert p.input_wh == (512, 320) and p.network_scale((1024, 640)) == 0.5
    x, _ = p.prepare(np.zeros((640, 1024, 3), np.uint8))
    assert tuple(x.shape[2:]) == (320, 512)
    with pytest.raises(ConfigError):
        Perception.load(detector_ckpt, threads=1, input_wh=(500, 320))


def test_a_tiled_joint_model_tracks_the_merged_boxes_with_its_tiles_features(tmp_path, monkeypatch):
    from tests.perception.test_activity import _joint_checkpoint

    _joint_checkpoint(tmp_path / "joint.pt")  # input 96 x 64
    p = Perception.load(tmp_path / "joint.pt", threads=1, tiling=Tiling(2, 1, 0.2))
    monkeypatch.setattr(p, "_detect_whole", _bright_boxes(p))
    seen = []
    real = p.runtime.net.encode
    monkeypatch.setattr(p.runtime.net, "encode", lambda f, b, i, prev: seen.append((f.shape[0], i.tolist(), b.numpy().copy()))
                        or real(f, b, i, prev))
    box = (300, 40, 330, 100)  # in tile 1 only: tiles of 214 px at x 0 and 170
    frame = _frame_with_person((384, 128), box)
    first, second = p(frame), p(frame)
    assert len(first) == 1 and first.track.tolist() == [-1] and second.track.tolist() == [0]
    np.testing.assert_allclose(second.xyxy[0], box, atol=1 / p.network_scale((384, 128)) + 0.5)
    n_tiles, tiles, local = seen[0]
    sx = p.network_scale((384, 128))
    assert n_tiles == 2 and tiles == [1]  # cropped from tile 1's features ...
    np.testing.assert_allclose(local[0], (np.asarray(box) - [170, 0, 170, 0]) * sx, atol=1.5)  # ... in its pixels
