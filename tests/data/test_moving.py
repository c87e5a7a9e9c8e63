"""label-video: people walking past a fixed camera become boxes of a data set the detector stage reads."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from common.errors import DataSetError
from drone_agent.cli import main
from drone_agent.data.moving import MovingSettings, background_plate, label_video, moving_boxes
from drone_agent.data.okutama import DataSet
from drone_agent.perception.box_ops import iou_matrix

W, H = 320, 240


def _ground(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    g = cv2.resize(rng.integers(60, 200, (30, 40, 3), dtype=np.uint8), (W, H), interpolation=cv2.INTER_LINEAR)
    return cv2.GaussianBlur(g, (5, 5), 0)


def _walkers(t: int) -> list[tuple[int, int, int, int]]:
    """Boxes of three dark 'people' (14 x 40 px): two walking side by side, one alone."""
    x = 20 + 3 * t
    return [(x, 60, x + 14, 100), (x + 16, 60, x + 30, 100), (280 - 2 * t, 150, 294 - 2 * t, 190)]


def _frames(n: int = 40) -> list[np.ndarray]:
    ground = _ground()
    out = []
    for t in range(n):
        f = ground.copy()
        for x0, y0, x1, y1 in _walkers(t):
            cv2.rectangle(f, (x0, y0), (x1 - 1, y1 - 1), (30, 25, 20), -1)
        out.append(f)
    return out


def _write_video(path, frames) -> None:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (W, H))
    for f in frames:
        vw.write(f)
    vw.release()


def test_plate_is_the_empty_scene_and_each_walker_gets_its_own_box():
    frames = _frames()
    plate = background_plate(frames)
    assert np.abs(plate.astype(int) - _ground().astype(int)).max() <= 2  # nobody left in it
    lab = cv2.cvtColor(plate, cv2.COLOR_BGR2LAB).astype(np.int16)
    t = 20
    boxes = moving_boxes(frames[t], lab, MovingSettings(min_area=100))
    truth = _walkers(t)
    assert len(boxes) == 3  # the side-by-side pair is cut in two
    assert (iou_matrix(np.asarray(truth, np.float64), boxes).max(axis=1) > 0.7).all()


def test_an_empty_frame_has_no_boxes():
    frames = _frames()
    lab = cv2.cvtColor(background_plate(frames), cv2.COLOR_BGR2LAB).astype(np.int16)
    assert moving_boxes(_ground(), lab).shape == (0, 4)


def test_label_video_writes_a_training_set(tmp_path):
    video = tmp_path / "walk.avi"
    _write_video(video, _frames())
    out = tmp_path / "set"
    manifest = label_video(video, out, every=2, settings=MovingSettings(min_area=100))
    assert manifest["videos"][0]["frames"] == 20
    ds = DataSet.open(out, split="train")
    (v,) = ds.videos
    assert len(v.frame_paths) == 20 and v.frame_wh == (W, H)
    counts = [len(v.labels[f]) for f in range(20)]
    assert sum(c == 3 for c in counts) >= 16  # MJPG noise may merge or lose a walker now and then
    assert (out / "walk_sheet.jpg").is_file() and (out / "walk_plate.jpg").is_file()
    assert json.loads((out / "manifest.json").read_text())["split"] == {"walk": "train"}


def test_the_last_part_of_the_video_can_be_a_test_video(tmp_path):
    video = tmp_path / "walk.avi"
    _write_video(video, _frames())
    label_video(video, tmp_path / "set", every=2, test_fraction=0.25, settings=MovingSettings(min_area=100))
    (train,) = DataSet.open(tmp_path / "set", split="train").videos
    (test,) = DataSet.open(tmp_path / "set", split="test").videos
    assert (train.name, len(train.frame_paths), test.name, len(test.frame_paths)) == ("walk-train", 15, "walk-test", 5)
    with pytest.raises(DataSetError):
        label_video(video, tmp_path / "x", test_fraction=1.0)


def test_label_video_cli_one_line_on_a_bad_video(tmp_path, capsys):
    bad = tmp_path / "broken.avi"
    bad.write_bytes(b"not a video")
    assert main(["label-video", "--video", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "broken.avi" in err[0]


def test_read_video_refuses_a_missing_file(tmp_path):
    from drone_agent.data.moving import read_video

    with pytest.raises(DataSetError):
        read_video(tmp_path / "none.avi")
