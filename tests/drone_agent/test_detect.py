"""`drone-agent detect`: output names per source kind, a readable video out, action names in
detections.jsonl, Ultralytics-style drawing, the progress bar, one-line errors, the help."""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.actions import PRIMARY, SECONDARY_WITH_NONE
from drone_agent import annotate, detect
from drone_agent.cli import main as cli_main
from drone_agent.perception.types import Detections
from tests.doubles import FakePerception

FAKE = ["--perception-factory", "tests.doubles:FakePerception"]
CALLS: list[str] = []  # weights the counting factory was called with


class CountingPerception(FakePerception):
    """FakePerception that records each load, to show that a fault stops before the model."""

    def __init__(self, weights=None, threads: int = 2, int8: bool = True):
        CALLS.append(str(weights))
        super().__init__(weights, threads)


class DetectorOnly:
    """Boxes and confidences, no tracks, no actions (like detector-only weights)."""

    model_id = "detector-only"

    def __init__(self, weights=None, threads: int = 2, int8: bool = True):
        pass

    def __call__(self, frame):
        xyxy = np.array([[10, 20, 30, 60], [40, 5, 50, 25]], np.float32)
        return Detections(xyxy, np.array([0.82, 0.1], np.float32))


def run(argv: list[str]) -> int:
    """cli_main's return code, or the exit code of an argparse error."""
    try:
        return cli_main(["detect", *argv])
    except SystemExit as exc:
        return int(exc.code or 0)


def frames_of(n: int, wh=(128, 96)) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (wh[1], wh[0], 3), dtype=np.uint8) for _ in range(n)]


def write_video(path: Path, n: int, fps: float = 12.0, wh=(128, 96)) -> Path:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, wh)
    assert vw.isOpened()
    for f in frames_of(n, wh):
        vw.write(f)
    vw.release()
    return path


def read_jsonl(out: Path) -> list[dict]:
    return [json.loads(s) for s in (out / "detections.jsonl").read_text().splitlines()]


def video_frames(path: Path) -> tuple[int, float, tuple[int, int]]:
    cap = cv2.VideoCapture(str(path))
    fps, wh = cap.get(cv2.CAP_PROP_FPS), (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n, fps, wh


# --------------------------------------------------------------------------- output per source kind


def make_folder(tmp: Path) -> str:
    src = tmp / "imgs"
    src.mkdir()
    for name, f in zip(["b.png", "10.jpg", "2.jpg"], frames_of(3)):
        cv2.imwrite(str(src / name), f)
    (src / "notes.txt").write_text("not an image")
    return str(src)


def make_image(tmp: Path) -> str:
    cv2.imwrite(str(tmp / "one.png"), frames_of(1)[0])
    return str(tmp / "one.png")


@pytest.mark.parametrize("make, extra, want_images", [
    (make_folder, [], ["2.jpg", "10.jpg", "b.png"]),  # natural order, the same names and extensions
    (make_image, [], ["one.png"]),
    (make_folder, ["--max-frames", "2"], ["2.jpg", "10.jpg"]),
])
def test_images_in_give_images_out_under_the_same_names(tmp_path, make, extra, want_images):
    out = tmp_path / "out"
    assert run(["--source", make(tmp_path), "--out", str(out), *FAKE, *extra]) == 0
    lines = read_jsonl(out)
    assert [d["image"] for d in lines] == want_images
    assert [d["source"] for d in lines] == want_images
    assert [d["frame"] for d in lines] == list(range(len(want_images)))
    assert sorted(p.name for p in out.iterdir()) == sorted(want_images + ["detections.jsonl"])
    for d in lines:
        img = cv2.imread(str(out / d["image"]))
        assert img is not None and list(img.shape[1::-1]) == d["frame_wh"] == [128, 96]


def test_an_image_format_opencv_cannot_write_becomes_jpeg(monkeypatch):
    monkeypatch.setattr(cv2, "haveImageWriter", lambda name: not name.endswith(".webp"))
    assert detect.output_image_name("a.webp", {"a.webp"}) == "a.jpg"
    assert detect.output_image_name("a.webp", {"a.webp", "a.jpg"}) == "a.webp.jpg"
    assert detect.output_image_name("a.png", {"a.png"}) == "a.png"


@pytest.mark.parametrize("n, fps, max_frames, want", [(7, 12.0, None, 7), (6, 25.0, 4, 4)])
def test_a_video_in_gives_one_readable_video_out(tmp_path, n, fps, max_frames, want):
    src = write_video(tmp_path / "clip.mp4", n, fps)
    out = tmp_path / "out"
    extra = [] if max_frames is None else ["--max-frames", str(max_frames)]
    assert run(["--source", str(src), "--out", str(out), *FAKE, *extra]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["clip.mp4", "detections.jsonl"]
    got_n, got_fps, wh = video_frames(out / "clip.mp4")
    assert (got_n, wh) == (want, (128, 96)) and got_fps == pytest.approx(fps, abs=0.01)
    lines = read_jsonl(out)
    assert [(d["frame"], d["image"], d["image_frame"], d["source"], d["source_frame"]) for d in lines] == [
        (i, "clip.mp4", i, "clip.mp4", i) for i in range(want)
    ]


def test_a_stream_source_gives_a_video(tmp_path):
    out = tmp_path / "out"
    assert run(["--source", "synthetic:5", "--max-frames", "3", "--out", str(out), *FAKE]) == 0
    assert video_frames(out / "synthetic_5.mp4")[0] == 3
    lines = read_jsonl(out)
    assert [d["image"] for d in lines] == ["synthetic_5.mp4"] * 3 and [d["image_frame"] for d in lines] == [0, 1, 2]


def test_no_images_writes_only_the_jsonl(tmp_path):
    out = tmp_path / "out"
    src = write_video(tmp_path / "clip.mp4", 3)
    assert run(["--source", str(src), "--out", str(out), "--no-images", *FAKE]) == 0
    assert [p.name for p in out.iterdir()] == ["detections.jsonl"]
    assert [d["image"] for d in read_jsonl(out)] == [None] * 3


# --------------------------------------------------------------------------- detections.jsonl


def test_jsonl_names_the_actions_and_keeps_the_numbers(tmp_path):
    out = tmp_path / "out"
    assert run(["--source", make_image(tmp_path), "--out", str(out), *FAKE]) == 0
    people = read_jsonl(out)[0]["people"]
    by_track = {p["track"]: p for p in people}
    assert {t: (p["primary"], p["secondary"]) for t, p in by_track.items()} == {
        1: ("Lying", "none"), 2: ("Walking", "Carrying"), 3: ("Running", "none"),
    }
    for p in people:
        assert set(p) >= {"xyxy", "conf", "track", "primary", "primary_id", "primary_conf", "primary_p",
                          "secondary", "secondary_id", "secondary_conf", "secondary_p"}
        assert PRIMARY[p["primary_id"]] == p["primary"] and SECONDARY_WITH_NONE[p["secondary_id"]] == p["secondary"]
        assert p["primary_conf"] == max(p["primary_p"]) == pytest.approx(0.9)
        assert len(p["primary_p"]) == len(PRIMARY) and len(p["secondary_p"]) == len(SECONDARY_WITH_NONE)


def test_detector_only_weights_give_boxes_without_actions(tmp_path):
    out = tmp_path / "out"
    argv = ["--source", make_image(tmp_path), "--out", str(out), "--perception-factory",
            "tests.drone_agent.test_detect:DetectorOnly"]
    assert run(argv) == 0  # --min-conf 0.3 leaves the 0.1 one out
    assert read_jsonl(out)[0]["people"] == [{"xyxy": [10.0, 20.0, 30.0, 60.0], "conf": 0.82}]
    assert run([*argv, "--min-conf", "0"]) == 0
    assert len(read_jsonl(out)[0]["people"]) == 2


# --------------------------------------------------------------------------- drawing


@pytest.mark.parametrize("person, want", [
    ({"conf": 0.82}, "person 0.82"),
    ({"conf": 0.8249, "track": 3}, "#3 person 0.82"),
    ({"conf": 0.82, "primary": "Walking", "secondary": "Carrying"}, "walking | carrying 0.82"),
    ({"conf": 0.5, "track": 7, "primary": "Walking", "secondary": "none"}, "#7 walking 0.50"),
    ({"conf": 0.91, "primary": "Standing", "secondary": "Pushing/Pulling"}, "standing | pushing/pulling 0.91"),
])
def test_label_text(person, want):
    assert annotate.label_text(person) == want


@pytest.mark.parametrize("shape, want", [((96, 128), 2), ((544, 960), 2), ((1080, 1920), 4), ((2160, 3840), 9)])
def test_line_width_grows_with_the_frame(shape, want):
    assert annotate.line_width(shape) == want


def test_colours_one_per_track_and_grey_for_untracked():
    assert annotate.track_color(None) == annotate.track_color(-1) == annotate.UNTRACKED_BGR
    assert annotate.track_color(1) != annotate.track_color(2)
    assert annotate.track_color(3) == annotate.track_color(3 + len(annotate.PALETTE_BGR))
    img = annotate.draw_people(np.zeros((300, 400, 3), np.uint8), [
        {"xyxy": [50, 100, 90, 200], "conf": 0.9, "track": 4},
        {"xyxy": [250, 100, 290, 200], "conf": 0.8},
    ])
    assert tuple(img[150, 50]) == annotate.track_color(4)  # left edge of each box, mid-height
    assert tuple(img[150, 250]) == annotate.UNTRACKED_BGR
    assert tuple(img[150, 51]) == annotate.track_color(4)  # 2 px wide at this size
    assert not img[150, 70].any()  # inside stays untouched


def test_labels_shrink_on_small_boxes():
    """A label on a box much shorter than it is smaller (so small people are not hidden), down to a floor."""
    blank = np.zeros((765, 1360, 3), np.uint8)  # lines 3 px: full labels are about 30 px tall

    def label_height(h: int) -> int:
        img = annotate.draw_people(blank, [{"xyxy": [600, 300, 612, 300 + h], "conf": 0.9, "track": 1}])
        return 300 - int(_label_rows(img, 606).min())  # the label's filled background sits above the box

    assert 10 <= label_height(8) <= label_height(15) < label_height(60) == label_height(200)


def _label_rows(img: np.ndarray, x: int) -> np.ndarray:
    """Rows where column x is painted."""
    return np.flatnonzero(img[:, x].any(axis=1))


def test_label_above_the_box_or_inside_at_the_top_edge():
    blank = np.zeros((300, 400, 3), np.uint8)
    above = annotate.draw_people(blank, [{"xyxy": [100, 150, 140, 250], "conf": 0.9, "track": 1}])
    rows = _label_rows(above, 120)
    assert rows.min() < 150 - 10  # a filled label of more than 10 px above the box's top
    top = annotate.draw_people(blank, [{"xyxy": [100, 0, 140, 250], "conf": 0.9, "track": 1}])
    inside = _label_rows(top, 120)
    assert inside.min() == 0 and 10 < inside[inside < 100].max() < 100  # the label hangs inside the box
    assert not blank.any()  # the frame itself is not drawn on


def test_label_stays_inside_the_frame_on_the_right():
    img = annotate.draw_people(np.zeros((200, 200, 3), np.uint8), [{"xyxy": [180, 100, 199, 150], "conf": 0.9,
                                                                      "primary": "Walking", "secondary": "Carrying"}])
    assert img[80:100, 0:100].any()  # the label was shifted left to fit


# --------------------------------------------------------------------------- progress


class TtyIO(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("tty, flag, want_bar", [(True, [], True), (True, ["--no-progress"], False), (False, [], False)])
def test_progress_bar_on_a_terminal_only(tmp_path, monkeypatch, tty, flag, want_bar):
    src = write_video(tmp_path / "clip.mp4", 5)
    err = TtyIO() if tty else io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    assert run(["--source", str(src), "--out", str(tmp_path / "o"), *FAKE, *flag]) == 0
    assert ("5/5" in err.getvalue()) == want_bar


def test_progress_total_is_capped_by_max_frames(tmp_path, monkeypatch):
    err = TtyIO()
    monkeypatch.setattr(sys, "stderr", err)
    assert run(["--source", "synthetic:2", "--max-frames", "2", "--out", str(tmp_path / "o"), *FAKE]) == 0
    assert "2/2" in err.getvalue()


# --------------------------------------------------------------------------- errors


def _setup(tmp: Path) -> None:
    (tmp / "empty").mkdir()
    (tmp / "a_file").write_text("x")
    (tmp / "notes.txt").write_text("not a video")
    (tmp / "broken.jpg").write_bytes(b"not a jpeg")
    (tmp / "junk.pt").write_bytes(b"junk")
    cv2.imwrite(str(tmp / "good.png"), frames_of(1)[0])


COUNTING = ["--perception-factory", "tests.drone_agent.test_detect:CountingPerception"]

# (case, source, extra args, out, exit code, words in the one-line message)
ERRORS = [
    ("threads 0", "good.png", ["--threads", "0"], "o", 2, "--threads: expected an integer >= 1, got 0"),
    ("threads negative", "good.png", ["--threads", "-2"], "o", 2, "--threads: expected an integer >= 1, got -2"),
    ("min-conf above 1", "good.png", ["--min-conf", "1.5"], "o", 2, "--min-conf: expected a number in [0, 1], got 1.5"),
    ("min-conf below 0", "good.png", ["--min-conf", "-0.1"], "o", 2, "--min-conf: expected a number in [0, 1]"),
    ("min-conf not a number", "good.png", ["--min-conf", "high"], "o", 2, "expected a number in [0, 1], got 'high'"),
    ("max-frames 0", "good.png", ["--max-frames", "0"], "o", 2, "--max-frames: expected an integer >= 1, got 0"),
    ("missing source", "missing/clip.mp4", [], "o", 2, "that does not exist"),
    ("empty folder", "empty", [], "o", 2, "expected image files"),
    ("undecodable image", "broken.jpg", [], "o", 2, "cannot be decoded"),
    ("not a video", "notes.txt", [], "o", 2, "cannot be opened as a video"),
    ("bad synthetic seed", "synthetic:x", [], "o", 2, "expected synthetic:SEED"),
    ("out is a file", "good.png", [], "a_file", 2, "expected --out to be a folder"),
    ("out under a file", "good.png", [], "a_file/o", 2, "which is a file"),
    ("out is the source folder", "good.png", [], ".", 2, "would overwrite"),
    ("missing weights", "good.png", ["--weights", "none.pt"], "o", 3, "or a torch checkpoint (.pt), got missing path"),
    ("invalid weights", "good.png", ["--weights", "junk.pt"], "o", 3, "unreadable file"),
    ("bad factory", "good.png", ["--perception-factory", "no_such_module:X"], "o", 2, "perception factory"),
]


@pytest.mark.parametrize("case, source, extra, out, code, words", ERRORS, ids=[e[0] for e in ERRORS])
def test_errors_are_one_line_before_any_work(tmp_path, capsys, case, source, extra, out, code, words):
    _setup(tmp_path)
    CALLS.clear()
    src = source if source.startswith("synthetic:") else str(tmp_path / source)
    extra = [str(tmp_path / a) if a.endswith(".pt") else a for a in extra]
    factory = [] if "--weights" in extra or "--perception-factory" in extra else COUNTING
    before = sorted(p.name for p in tmp_path.iterdir())
    assert run(["--source", src, "--out", str(tmp_path / out), *factory, *extra]) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("drone-agent detect: ") and words in err[0], err
    assert CALLS == []  # the model was never loaded
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written, no --out made


def test_help_shows_defaults_and_examples(capsys):
    assert run(["--help"]) == 0
    text = capsys.readouterr().out
    assert "(default: 0.3)" in text and "(default: 2)" in text
    assert "examples:" in text and "drone-agent detect --source" in text
