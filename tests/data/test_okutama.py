"""Okutama-Action reader and writer: round trips, quoting, 4K -> 720p scaling, corrupt lines, splits."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.actions import SECONDARY_NONE_INDEX, SECONDARY_WITH_NONE
from common.errors import DataSetError, LabelFormatError
from drone_agent.data.okutama import (
    DataSet,
    format_label_line,
    image_id,
    make_label,
    parse_label_line,
    read_frame,
    read_label_file,
    write_label_file,
)


def _frames(folder: Path, n: int, wh: tuple[int, int]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        cv2.imwrite(str(folder / f"{k}.jpg"), np.zeros((wh[1], wh[0], 3), np.uint8))


def _real_layout(root: Path, videos: dict[str, str], frames: int = 3, label_set: str = "MultiActionLabels") -> Path:
    """A tiny copy of the real Okutama-Action layout: 4K labels, 1280x720 frames in nested folders."""
    for name, text in videos.items():
        part = "TestSetFrames" if name.endswith((".8", ".9")) else "TrainSetFrames"
        lab = root / part / "Labels" / label_set / "3840x2160" / f"{name}.txt"
        lab.parent.mkdir(parents=True, exist_ok=True)
        lab.write_text(text)
        _frames(root / part / "Drone1" / "Morning" / "Extracted-Frames-1280x720" / name, frames, (1280, 720))
    return root


LABELS = [
    make_label(0, (30.0, 60.0, 90.0, 240.0), 0, ("Walking", "Hand Shaking")),
    make_label(0, (33.0, 60.0, 93.0, 240.0), 1, ("Walking", "Hand Shaking"), occluded=True),
    make_label(7, (300.0, 3.0, 330.0, 9.0), 1, ("Sitting",), generated=True),
    make_label(8, (-20.0, 700.0, 10.0, 760.0), 2, ("Lying", "Pushing/Pulling"), lost=True),
    make_label(9, (5.0, 5.0, 6.5, 7.25), 2, ()),
]


@pytest.mark.parametrize("labels", [[], LABELS[:1], LABELS], ids=["empty", "one", "many"])
def test_write_then_read_round_trip_with_4k_to_720p_scaling(tmp_path, labels):
    # the writer writes in the 4K folder's pixels (x3), the reader scales back to the 1280x720 frames
    root = _real_layout(tmp_path, {"1.1.1": ""})
    path = next(root.rglob("1.1.1.txt"))
    assert write_label_file(path, labels, scale_xy=(3.0, 3.0)) == len(labels)
    ds = DataSet.open(root)
    (video,) = ds.videos
    assert video.frame_wh == (1280, 720) and len(video.frame_paths) == 3 and video.poses is None
    got = [lb for k in sorted(video.labels) for lb in video.labels[k]]
    assert len(got) == len(labels)
    for a, b in zip(sorted(labels, key=lambda x: (x.frame, x.track_id)), got):
        # written as integer 4K pixels (halves up), read back / 3
        written = tuple(np.floor(np.asarray(a.xyxy) * 3.0 + 0.5) / 3.0)
        assert b.xyxy == pytest.approx(written, abs=1e-9)
        assert b.xyxy == pytest.approx(a.xyxy, abs=0.5 / 3.0 + 1e-9)
        assert (b.track_id, b.frame, b.lost, b.occluded, b.generated, b.actions, b.primary, b.secondary) == (
            a.track_id, a.frame, a.lost, a.occluded, a.generated, a.actions, a.primary, a.secondary)
    assert all(video.labels[k] == () for k in range(3) if all(lb.frame != k for lb in labels))


def test_real_okutama_line_is_scaled_from_4k_to_the_frames_read(tmp_path):
    line = '3 1500 900 1620 1260 2 0 1 0 "Person" "Standing" "Hand Shaking"\n'
    root = _real_layout(tmp_path, {"1.2.4": line})
    (lb,) = DataSet.open(root).videos[0].labels[2]
    assert lb.xyxy == pytest.approx((500.0, 300.0, 540.0, 420.0))
    assert lb.actions == ("Standing", "Hand Shaking") and lb.primary == 0
    assert SECONDARY_WITH_NONE[lb.secondary] == "Hand Shaking" and lb.occluded and not lb.lost


@pytest.mark.parametrize(
    "line, actions, primary, secondary",
    [
        ('1 0 0 10 10 0 0 0 0 "Person"', (), None, SECONDARY_NONE_INDEX),
        ('1 0 0 10 10 0 0 0 0 "Person" "Hand Shaking"', ("Hand Shaking",), None, 5),
        ('1 0 0 10 10 0 0 0 0 "Person" "Walking" "Hand Shaking"', ("Walking", "Hand Shaking"), 1, 5),
        ('1 0 0 10 10 0 0 0 0 "Person" "Running" "Pushing/Pulling"', ("Running", "Pushing/Pulling"), 2, 1),
        ('1 0 0 10 10 0 0 0 0 Person Lying', ("Lying",), 4, SECONDARY_NONE_INDEX),
    ],
    ids=["no-action", "quoted-space", "primary+secondary", "slash", "unquoted"],
)
def test_quote_aware_parsing(line, actions, primary, secondary):
    lb = parse_label_line(line)
    assert (lb.actions, lb.primary, lb.secondary) == (actions, primary, secondary)
    assert parse_label_line(format_label_line(lb)) == lb


def test_written_coordinates_are_integer_pixels_read_back_within_half_a_pixel(tmp_path):
    """The real data set writes integer pixels (a reader written for it fails on "160.8")."""
    rng = np.random.default_rng(0)
    labels = []
    for t in range(40):
        x0, y0 = rng.uniform(-50, 3000, 2)
        labels.append(make_label(t, (x0, y0, x0 + rng.uniform(1, 300), y0 + rng.uniform(1, 600)), t % 5, ("Walking",)))
    labels.append(make_label(99, (160.8, 20.5, 171.49, 40.51), 0, ()))
    path = tmp_path / "v.txt"
    write_label_file(path, labels)
    lines = path.read_text().splitlines()
    assert any(line.startswith('99 161 21 171 41 0 0 0 0 "Person"') for line in lines)
    for line in lines:
        for field in line.split()[1:5]:
            assert field.lstrip("-").isdigit(), line
    got = {lb.track_id: lb for lb in read_label_file(path)[0]}
    for lb in labels:
        assert got[lb.track_id].xyxy == pytest.approx(lb.xyxy, abs=0.5)
        assert all(v == int(v) for v in got[lb.track_id].xyxy)
    # a box thinner than a pixel keeps 1 px, so the file still reads
    write_label_file(path, [make_label(1, (10.2, 5.0, 10.4, 9.0), 0, ())])
    assert read_label_file(path)[0][0].xyxy == (10.0, 5.0, 11.0, 9.0)
    # fractional coordinates (older files) are still read
    assert parse_label_line('1 160.8 0 170.2 10 0 0 0 0 "Person"').xyxy == pytest.approx((160.8, 0.0, 170.2, 10.0))


CORRUPT = [
    ("", "at least 10 fields"),
    ('1 0 0 10 10 0 0 0 "Person"', "at least 10 fields"),
    ('x 0 0 10 10 0 0 0 0 "Person"', "integer track_id"),
    ('1 0 a 10 10 0 0 0 0 "Person"', "number ymin"),
    ('1 0 0 nan 10 0 0 0 0 "Person"', "finite xmax"),
    ('1 10 0 10 20 0 0 0 0 "Person"', "xmin < xmax"),
    ('1 0 20 10 5 0 0 0 0 "Person"', "ymin < ymax"),
    ('1 0 0 10 10 -1 0 0 0 "Person"', "frame >= 0"),
    ('1 0 0 10 10 0 2 0 0 "Person"', "lost 0 or 1"),
    ('1 0 0 10 10 0 0 yes 0 "Person"', "occluded 0 or 1"),
    ('1 0 0 10 10 0 0 0 0 "Car"', '"Person"'),
    ('1 0 0 10 10 0 0 0 0 "Person" "Dancing"', "an action"),
    ('1 0 0 10 10 0 0 0 0 "Person" "Hand Shaking', "balanced quotes"),
]


@pytest.mark.parametrize("bad, why", CORRUPT[1:], ids=[w for _, w in CORRUPT[1:]])
def test_corrupt_line_names_file_and_line_or_is_skipped_and_counted(tmp_path, bad, why):
    good = '0 30 60 90 120 0 0 0 0 "Person" "Walking"'
    root = _real_layout(tmp_path, {"1.1.2": f"{good}\n\n{bad}\n{good.replace(' 0 0 0 0 ', ' 1 0 0 0 ')}\n"})
    with pytest.raises(LabelFormatError) as err:
        DataSet.open(root)
    assert "1.1.2.txt:3" in str(err.value) and why in str(err.value)
    ds = DataSet.open(root, skip_corrupt=True)
    assert ds.skipped == 1
    assert [len(ds.videos[0].labels[k]) for k in range(3)] == [1, 1, 0]


def test_blank_line_is_not_corrupt():
    with pytest.raises(LabelFormatError, match="at least 10 fields"):
        parse_label_line(CORRUPT[0][0], where="f.txt:1")


def test_empty_label_file_is_a_video_without_people(tmp_path):
    root = _real_layout(tmp_path, {"2.2.2": ""}, frames=4)
    (video,) = DataSet.open(root).videos
    assert len(video.frame_paths) == 4 and all(video.labels[k] == () for k in range(4))


def test_official_okutama_split(tmp_path):
    root = _real_layout(tmp_path, {"1.1.1": "", "1.1.8": "", "2.2.10": "", "1.2.2": "", "1.1.9": ""})
    names = lambda split: [v.name for v in DataSet.open(root, split).videos]  # noqa: E731
    assert names("test") == ["1.1.8", "1.1.9", "2.2.10"]
    assert names("train") == ["1.1.1", "1.2.2"]
    assert names("all") == ["1.1.1", "1.1.8", "1.1.9", "1.2.2", "2.2.10"]


def test_single_action_label_set_is_read(tmp_path):
    root = _real_layout(tmp_path, {"1.1.3": '4 0 0 30 30 0 0 0 0 "Person" "Carrying"\n'}, label_set="SingleActionTrackingLabels")
    with pytest.raises(DataSetError, match="MultiActionLabels"):
        DataSet.open(root)
    (lb,) = DataSet.open(root, label_set="SingleActionTrackingLabels").videos[0].labels[0]
    assert lb.actions == ("Carrying",) and lb.primary is None and lb.secondary == 0


def test_manifest_declares_the_split_of_a_synthetic_set(tmp_path):
    for name in ("a", "b"):
        write_label_file(tmp_path / "Labels" / "MultiActionLabels" / "64x32" / f"{name}.txt", [])
        _frames(tmp_path / "Frames" / name, 2, (64, 32))
    (tmp_path / "Poses").mkdir()
    (tmp_path / "Poses" / "a.jsonl").write_text('{"frame": 0}\n{"frame": 1}\n')
    manifest = {"parameters": {"size": [64, 32]}, "split": {"a": "test", "b": "train"}}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    assert [v.name for v in DataSet.open(tmp_path, "test").videos] == ["a"]
    assert DataSet.open(tmp_path, "test").videos[0].poses == ({"frame": 0}, {"frame": 1})
    assert DataSet.open(tmp_path, "train").videos[0].poses is None
    manifest["split"]["b"] = "val"
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataSetError, match="'val'"):
        DataSet.open(tmp_path, "all")


@pytest.mark.parametrize(
    "setup, kwargs, match",
    [
        (lambda p: None, {"split": "val"}, "split"),
        (lambda p: None, {"label_set": "Other"}, "label_set"),
        (lambda p: None, {}, "label files"),
        (lambda p: write_label_file(p / "Labels" / "MultiActionLabels" / "64x32" / "v.txt", []), {}, "frame folder"),
    ],
    ids=["bad-split", "bad-label-set", "no-labels", "no-frames"],
)
def test_open_errors(tmp_path, setup, kwargs, match):
    setup(tmp_path)
    with pytest.raises(DataSetError, match=match):
        DataSet.open(tmp_path, **kwargs)


def test_open_missing_directory(tmp_path):
    with pytest.raises(DataSetError, match="directory"):
        DataSet.open(tmp_path / "nope")


def test_read_frame(tmp_path):
    _frames(tmp_path, 1, (40, 20))
    assert read_frame(tmp_path / "0.jpg").shape == (20, 40, 3)
    (tmp_path / "bad.jpg").write_bytes(b"not a jpeg")
    for path in (tmp_path / "bad.jpg", tmp_path / "missing.jpg"):
        with pytest.raises(DataSetError, match="readable image"):
            read_frame(path)


def test_image_id_is_deterministic_and_unique():
    ids = {image_id(v, f) for v in range(4) for f in (0, 1, 99_999)}
    assert len(ids) == 12 and image_id(2, 5) == image_id(2, 5)
    for bad in ((-1, 0), (0, -1), (0, 100_000)):
        with pytest.raises(DataSetError):
            image_id(*bad)
