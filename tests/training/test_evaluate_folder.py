"""`drone-agent evaluate` on a COCO folder (DIR/coco.json), end to end, with the FolderOracle test
double: keys, APs at IoU 0.3 and 0.5, height bands in network-input pixels, intervals over images,
COCO predictions, pictures, one-line faults."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from drone_agent import cli
from drone_agent.training import pictures
from drone_agent.training.tiles import TILE
from tests.training.doubles_perception import FolderOracle
from tests.training.test_evaluate_model import fake_pipeline

SCALE = 0.5  # the double's network scale: frame heights 20 / 40 / 80 px are 10 / 20 / 40 network pixels
# per image: (file name, (w, h)); two sizes, so that the untimed first run of a new size is exercised
IMAGES = (("a/one.png", (320, 240)), ("a/two.png", (320, 240)), ("three.png", (300, 260)))
HEIGHTS = (20, 40, 80)  # one person per height band per image
CATEGORY = 7  # the person category's id in coco.json (written with the predictions)
KEYS = {
    "model", "data", "frames", "people", "det_ap30", "det_ap30_small", "det_ap30_medium", "det_ap30_large",
    "det_ap50", "det_ap50_small", "det_ap50_medium", "det_ap50_large", "bootstrap", "ms_mean", "ms_median",
    "n_gt", "n_pred", "pr_curves", "inference", "weights", "network", "det_ap_centre", "det_ap_centre_recall",
}


def make_folder(root: Path) -> dict[Path, np.ndarray]:
    """Images with dark "people" on noise and their coco.json; {image path: boxes xyxy}."""
    rng = np.random.default_rng(3)
    images, annotations, boxes_by_path = [], [], {}
    for k, (name, (w, h)) in enumerate(IMAGES):
        img = rng.integers(90, 160, (h, w, 3), dtype=np.uint8)
        boxes = []
        for j, bh in enumerate(HEIGHTS):
            x0, y0 = 20 + 90 * j + 3 * k, 120 + 5 * k  # below the pictures' legend
            box = (x0, y0, x0 + bh // 2, y0 + bh)
            img[box[1]:box[3], box[0]:box[2]] = 30
            boxes.append(box)
            annotations.append({"id": len(annotations) + 1, "image_id": 100 + k, "category_id": CATEGORY,
                                "bbox": [x0, y0, bh // 2, bh], "area": bh * bh // 2, "iscrowd": 0})
        annotations.append({"id": len(annotations) + 1, "image_id": 100 + k, "category_id": 99,
                            "bbox": [1, 1, 5, 5], "area": 25, "iscrowd": 0})  # another category: left out
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / name), img)
        images.append({"id": 100 + k, "file_name": name, "width": w, "height": h})
        boxes_by_path[root / name] = np.asarray(boxes, np.float64)
    coco = {"images": images, "annotations": annotations,
            "categories": [{"id": CATEGORY, "name": "person"}, {"id": 99, "name": "bicycle"}]}
    (root / "coco.json").write_text(json.dumps(coco))
    return boxes_by_path


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("coco")
    return root, make_folder(root)


LOADED: list[dict] = []  # the inference options of each load of the double


def _evaluate(monkeypatch, oracle, argv) -> int:
    LOADED.clear()
    fake_pipeline(monkeypatch, lambda weights=None, threads=2, int8=True, **kw: LOADED.append(kw) or oracle)
    return cli.main(["evaluate", "--no-progress", *argv])


def test_a_perfect_detector_scores_one_and_the_bands_are_network_pixels(folder, tmp_path, monkeypatch, capsys):
    root, boxes = folder
    oracle = FolderOracle.from_files(boxes, scale=SCALE)
    out, preds = tmp_path / "r.json", tmp_path / "p.json"
    rc = _evaluate(monkeypatch, oracle, ["--data", str(root), "--json", str(out), "--predictions-out", str(preds),
                                         "--bootstrap", "50"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert KEYS <= res.keys()
    assert res["frames"] == 3 and res["people"] == 9 and res["data"] == {"path": str(root), "format": "coco"}
    for key in ("det_ap30", "det_ap50", "det_ap30_small", "det_ap30_medium", "det_ap30_large", "det_ap50_large",
                "det_ap_centre", "det_ap_centre_recall"):
        assert res[key] == pytest.approx(1.0), key
    assert res["n_gt"] == {"all": 9, "small": 3, "medium": 3, "large": 3}  # 20 / 40 / 80 px at scale 0.5
    assert res["bootstrap"]["resamples"] == 50 and res["bootstrap"]["det_ap30"] == [1.0, 1.0]
    assert res["bootstrap"]["det_ap_centre"] == [1.0, 1.0]
    assert "primary_map" not in res and "primary_ap" not in res  # no action labels, no action figures
    assert oracle.calls == 5  # every image once timed, the first of each size once more before it
    assert res["timed_frames"] == 3 and res["ms_mean"] >= 0
    coco = json.loads(preds.read_text())
    assert {r["image_id"] for r in coco} == {100, 101, 102} and {r["category_id"] for r in coco} == {CATEGORY}
    text = capsys.readouterr().out
    assert "AP30" in text and "AP50" in text and "100.0" in text and "not scored" in text
    assert (tmp_path / "r_pr_det30.png").is_file() and (tmp_path / "r_pr_det.png").is_file()
    assert (tmp_path / "r_pr_det_centre.png").is_file() and "centre-hit AP" in text


def _pycocotools_ap50(coco_json: Path, results: list[dict]) -> float:
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO(str(coco_json))
        ev = COCOeval(gt, gt.loadRes(results), "bbox")
        ev.params.catIds = [CATEGORY]
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return float(ev.stats[1])


def test_misses_and_a_false_positive_lower_the_ap_like_pycocotools(folder, tmp_path, monkeypatch):
    root, boxes = folder
    oracle = FolderOracle.from_files(boxes, scale=SCALE, miss_first=True, false_positive=True)
    out, preds = tmp_path / "r.json", tmp_path / "p.json"
    assert _evaluate(monkeypatch, oracle, ["--data", str(root), "--json", str(out), "--predictions-out", str(preds),
                                           "--bootstrap", "0"]) == 0
    res = json.loads(out.read_text())
    assert 0.0 < res["det_ap50"] < 1.0 and res["det_ap30"] == pytest.approx(res["det_ap50"])
    assert res["det_ap30_small"] == 0.0  # the first (small) person of each image is missed
    assert res["det_ap30_recall"] == pytest.approx(6 / 9)
    assert "bootstrap" not in res
    # the written predictions, scored by pycocotools against coco.json, give the same AP50
    assert _pycocotools_ap50(root / "coco.json", json.loads(preds.read_text())) == pytest.approx(res["det_ap50"], abs=1e-3)


def test_a_coco_folder_gets_1000_image_resamples_unless_told(folder, tmp_path, monkeypatch):
    root, boxes = folder
    oracle = FolderOracle.from_files(boxes, scale=SCALE, miss_first=True)
    assert _evaluate(monkeypatch, oracle, ["--data", str(root), "--json", str(tmp_path / "r.json"), "--max-frames", "2"]) == 0
    res = json.loads((tmp_path / "r.json").read_text())
    b = res["bootstrap"]
    assert res["frames"] == 2 and b["resamples"] == 1000 and b["level"] == 0.95
    for key in ("det_ap30", "det_ap50", "det_ap_centre"):
        assert 0.0 <= b[key][0] <= res[key] <= b[key][1] <= 1.0


def test_pictures_show_found_missed_and_false_boxes(folder, tmp_path, monkeypatch, capsys):
    root, boxes = folder
    oracle = FolderOracle.from_files(boxes, scale=SCALE, miss_first=True, false_positive=True)
    pics = tmp_path / "pics"
    assert _evaluate(monkeypatch, oracle, ["--data", str(root), "--json", str(tmp_path / "r.json"), "--bootstrap", "0",
                                           "--pictures", str(pics)]) == 0
    written = sorted(str(p.relative_to(pics)) for p in pics.rglob("*.jpg"))
    assert written == ["a/one.jpg", "a/two.jpg", pictures.SHEET, "three.jpg"]
    img = cv2.imread(str(pics / "a" / "one.jpg"))
    first = boxes[root / "a" / "one.png"]

    def drawn_in(box, want) -> bool:  # the middle of the box's right edge (labels sit above it)
        x0, y0, x1, y1 = (int(v) for v in box)
        return np.abs(img[(y0 + y1) // 2, x1].astype(int) - np.asarray(want)).max() < 60

    h, w = img.shape[:2]
    assert drawn_in(first[0], pictures.MISSED_BGR) and not drawn_in(first[0], pictures.FOUND_BGR)  # the missed person
    assert drawn_in(first[2], pictures.FOUND_BGR)  # a found one
    assert drawn_in([w - 14, h - 34, w - 4, h - 4], pictures.FALSE_BGR)  # the double's false positive
    sheet = cv2.imread(str(pics / pictures.SHEET))
    assert sheet.shape[:2] == (TILE + 14, (TILE + 4) * 12)  # 9 people + 3 false positives, one row
    out = capsys.readouterr().out
    assert f"pictures: 3 frames in {pics}" in out and "9 of 9 people, 3 of 3 false positives" in out


def test_pictures_leave_out_detections_below_the_score(tmp_path):
    gt_xyxy = np.array([[10, 10, 20, 40], [50, 10, 60, 40]], np.float64)
    det_xyxy = np.array([[10, 11, 20, 41], [50, 10, 60, 40], [80, 80, 90, 90]], np.float64)
    m = pictures.match_frame(gt_xyxy, np.zeros(2, bool), det_xyxy, np.array([0.9, 0.2, 0.5]), min_score=0.3, iou=0.3)
    assert m.det.tolist() == [0, 2] and m.det_truth.tolist() == [0, -1]
    assert m.truth_det.tolist() == [0, -1] and np.isnan(m.truth_best_below[0]) and m.truth_best_below[1] == pytest.approx(0.2)


def test_pictures_of_loose_boxes_find_a_person_by_the_centre():
    """A tight detection in a loose box (shadow included) is a miss at IoU 0.3 and found by its centre;
    of two truths holding its centre, it finds the nearer one."""
    gt_xyxy = np.array([[0, 0, 30, 60], [20, 10, 50, 70], [100, 100, 130, 160]], np.float64)
    det_xyxy = np.array([[22, 30, 30, 42], [60, 60, 70, 70]], np.float64)  # centre (26, 36): inside truths 0 and 1
    by_iou = pictures.match_frame(gt_xyxy, np.zeros(3, bool), det_xyxy, np.array([0.9, 0.8]), min_score=0.3, iou=0.3)
    by_centre = pictures.match_frame(gt_xyxy, np.zeros(3, bool), det_xyxy, np.array([0.9, 0.8]), min_score=0.3, iou=None)
    assert by_iou.truth_det.tolist() == [-1, -1, -1] and by_iou.det_truth.tolist() == [-1, -1]
    assert by_centre.truth_det.tolist() == [-1, 0, -1] and by_centre.det_truth.tolist() == [1, -1]  # truth 1's centre (35, 40) is nearer
    low = pictures.match_frame(gt_xyxy, np.zeros(3, bool), det_xyxy, np.array([0.2, 0.8]), min_score=0.3, iou=None)
    assert low.truth_det.tolist() == [-1, -1, -1] and low.truth_best_below[1] == pytest.approx(0.2)


def _refused_folders(tmp_path: Path, good: Path) -> list[tuple[str, list[str], str]]:
    no_json = tmp_path / "no_json"
    no_json.mkdir()
    cv2.imwrite(str(no_json / "x.png"), np.zeros((8, 8, 3), np.uint8))
    bad = {
        "corrupt": "{not json",
        "no_person": json.dumps({"images": [], "annotations": [], "categories": [{"id": 1, "name": "car"}]}),
        "missing_image": json.dumps({"images": [{"id": 1, "file_name": "gone.png"}], "annotations": [],
                                     "categories": [{"id": 1, "name": "person"}]}),
        "bad_bbox": json.dumps({"images": [{"id": 1, "file_name": "x.png"}], "categories": [{"id": 1, "name": "person"}],
                                "annotations": [{"image_id": 1, "category_id": 1, "bbox": [1, 2, -3, 4]}]}),
    }
    for name, text in bad.items():
        (tmp_path / name).mkdir()
        cv2.imwrite(str(tmp_path / name / "x.png"), np.zeros((8, 8, 3), np.uint8))
        (tmp_path / name / "coco.json").write_text(text)
    ok = str(tmp_path / "ok.json")
    return [
        ("no coco.json", ["--data", str(no_json), "--json", ok], "nor is it a COCO folder: no"),
        ("corrupt coco.json", ["--data", str(tmp_path / "corrupt"), "--json", ok], "expected COCO JSON in"),
        ("no person category", ["--data", str(tmp_path / "no_person"), "--json", ok], "one category named 'person'"),
        ("missing image", ["--data", str(tmp_path / "missing_image"), "--json", ok], "expected the image file"),
        ("bad bbox", ["--data", str(tmp_path / "bad_bbox"), "--json", ok], "expected bbox [x, y, w, h]"),
        ("--split", ["--data", str(good), "--json", ok, "--split", "test"], "expected no --split for a COCO folder"),
        ("--tiles 0x2", ["--data", str(good), "--json", ok, "--tiles", "0x2"], "argument --tiles: expected COLSxROWS"),
        ("--input-size", ["--data", str(good), "--json", ok, "--input-size", "100x64"], "multiples of 32"),
    ]


@pytest.mark.parametrize("case", range(8))
def test_faults_are_one_line_exit_2_before_the_model(folder, tmp_path, monkeypatch, capsys, case):
    name, argv, message = _refused_folders(tmp_path, folder[0])[case]
    rc = None
    try:
        rc = _evaluate(monkeypatch, FolderOracle({}), argv)
    except SystemExit as exc:  # argparse's own refusal (a bad flag value)
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, (name, err)
    assert err.startswith("drone-agent evaluate: ") and err.count("\n") == 1 and message in err, (name, err)
    assert "Traceback" not in err and not (tmp_path / "ok.json").exists()
    assert LOADED == []  # refused before the model is loaded


def test_inference_flags_reach_the_loader_and_the_results(folder, tmp_path, monkeypatch):
    root, boxes = folder
    oracle = FolderOracle.from_files(boxes, scale=SCALE)
    out = tmp_path / "r.json"
    assert _evaluate(monkeypatch, oracle, ["--data", str(root), "--json", str(out), "--bootstrap", "0",
                                           "--tiles", "2x3", "--tile-overlap", "0.25", "--input-size", "640x384"]) == 0
    (kw,) = LOADED
    assert kw["input_wh"] == (640, 384) and (kw["tiling"].cols, kw["tiling"].rows, kw["tiling"].overlap) == (2, 3, 0.25)
    assert json.loads(out.read_text())["inference"]["tiles"] == [2, 3]


def test_pictures_of_an_okutama_set_are_named_by_video_and_frame(tmp_path, monkeypatch, capsys):
    from drone_agent.data.okutama import DataSet
    from tests.training.doubles_perception import OracleConfig, OraclePerception
    from tests.training.test_evaluate_model import make_dataset

    root = make_dataset(tmp_path / "okutama", {"1.1.1": "test", "1.1.2": "test"}, 17)
    oracle = OraclePerception.from_dataset(DataSet.open(root, split="test"), OracleConfig(miss_rate=0.2, seed=1))
    fake_pipeline(monkeypatch, lambda weights=None, threads=2, int8=True: oracle)
    pics = tmp_path / "pics"
    assert cli.main(["evaluate", "--data", str(root), "--json", str(tmp_path / "r.json"), "--no-progress",
                     "--pictures", str(pics), "--pictures-min-score", "0"]) == 0
    assert sorted(p.name for p in (pics / "1.1.2").iterdir()) == sorted(f"{f}.jpg" for f in range(17))
    assert (pics / "1.1.1" / "0.jpg").is_file() and (pics / pictures.SHEET).is_file()
    res = json.loads((tmp_path / "r.json").read_text())
    assert "det_ap30" not in res and res["videos"] == 2  # the Okutama results, as before
    assert f"pictures: 34 frames in {pics}" in capsys.readouterr().out


def _centre(gt_boxes, dets):
    from drone_agent.training.evaluate import GroundTruth, Predictions, centre_ap

    gt = GroundTruth.build([0, 1], [i for i, _ in gt_boxes], [b for _, b in gt_boxes])
    pred = Predictions(np.array([i for i, _, _ in dets]), np.array([b for _, b, _ in dets], float).reshape(-1, 4),
                       np.array([s for _, _, s in dets], float), np.full(len(dets), -1), None, None)
    return centre_ap(gt, pred)


def test_centre_hit_ap_counts_small_boxes_inside_loose_truths_as_found():
    loose = [(0, (0, 0, 40, 80)), (0, (100, 0, 140, 80)), (1, (0, 0, 40, 80))]
    tiny = [(0, (18, 38, 22, 42), 0.9), (0, (118, 38, 122, 42), 0.8), (1, (18, 38, 22, 42), 0.7)]
    r = _centre(loose, tiny)
    assert r.ap == pytest.approx(1.0) and (r.tp, r.fp, r.n_gt) == (3, 0, 3)


def test_centre_hit_ap_finds_each_truth_once_and_ranks_by_score():
    truths = [(0, (0, 0, 40, 80)), (1, (0, 0, 40, 80))]
    dets = [(0, (200, 200, 210, 210), 0.95),  # nobody there: a false positive ranked first
            (0, (15, 35, 25, 45), 0.9), (0, (16, 36, 24, 44), 0.85),  # the second one finds nobody new
            (1, (10, 10, 20, 20), 0.5)]
    r = _centre(truths, dets)
    assert (r.tp, r.fp) == (2, 2)
    # precision is 1/2 at recall 0.5 and 2/4 at recall 1 (the envelope after the first false positive)
    assert r.ap == pytest.approx(0.5)
    assert _centre(truths, []).ap == 0.0
