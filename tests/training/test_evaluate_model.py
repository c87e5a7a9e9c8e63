"""evaluate_model and `drone-agent evaluate` end to end, with the oracle test double."""

from __future__ import annotations

import json
import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.actions import PRIMARY, SECONDARY
from common.errors import ConfigError, WeightsError
from drone_agent import cli
from drone_agent.data.okutama import DataSet, image_id, make_label, write_label_file
from drone_agent.training.evaluate import evaluate_model
from tests.training.doubles_perception import OracleConfig, OraclePerception

SIZE_WH = (160, 96)
# track -> (height px, actions): one person per height band, and one more
PEOPLE = {
    1: (10, ("Walking", "Carrying")),
    2: (24, ("Sitting",)),
    3: (40, ("Standing", "Calling")),
    4: (30, ("Running",)),
}
CONTRACT_KEYS = {
    "det_ap50", "det_ap50_small", "det_ap50_medium", "det_ap50_large", "primary_map", "secondary_map",
    "primary_ap", "secondary_ap", "ms_mean", "ms_2sigma", "ms_median", "frames", "videos", "model",
    "id_switches_per_100", "data",
}


def make_dataset(root: Path, splits: dict[str, str], frames: int) -> Path:
    """A tiny synthetic-layout data set: labels in the Okutama format (written at 2x the frame
    size, so the reader's scaling is exercised), lossless unique frames, a lost person per frame."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "manifest.json").write_text(json.dumps({
        "generator": "test", "version": 1, "seed": 0, "parameters": {"size": list(SIZE_WH)},
        "videos": list(splits), "split": splits,
    }))
    w, h = SIZE_WH
    for v, name in enumerate(splits):
        labels = []
        (root / "Frames" / name).mkdir(parents=True)
        for f in range(frames):
            for t, (height, actions) in PEOPLE.items():
                x0 = 5 + 35 * (t - 1) + 0.5 * f
                labels.append(make_label(t, (x0, 50 - height / 2, x0 + height / 2.5, 50 + height / 2), f, actions))
            labels.append(make_label(9, (2, 2, 12, 22), f, ("Walking",), lost=True))
            img = np.full((h, w, 3), 60 + 10 * v, np.uint8)
            img[0, :3] = (v, f % 256, f // 256)
            cv2.imwrite(str(root / "Frames" / name / f"{f}.png"), img)
        write_label_file(root / "Labels" / "MultiActionLabels" / f"{2 * w}x{2 * h}" / f"{name}.txt", labels, (2.0, 2.0))
    return root


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("data"), {"1.1.1": "test", "1.1.2": "test", "2.1.1": "train"}, 20)


class StepClock:
    """perf_counter stand-in: each call advances by the next step (seconds)."""

    def __init__(self, steps_s):
        self._steps = list(steps_s)
        self._t = 0.0
        self._i = 0

    def __call__(self) -> float:
        self._t += self._steps[self._i % len(self._steps)]
        self._i += 1
        return self._t


def test_perfect_oracle_scores_one(data_root):
    ds = DataSet.open(data_root, split="test")
    oracle = OraclePerception.from_dataset(ds)
    # calls alternate: before (gap 1 s), after (10 ms or 20 ms)
    res = evaluate_model(data_root, oracle, split="test", progress=False, clock=StepClock([1.0, 0.010, 1.0, 0.020]))
    assert CONTRACT_KEYS <= res.keys()
    assert (res["frames"], res["videos"], res["timed_frames"]) == (40, 2, 37)
    assert oracle.resets == 2 and len(oracle.calls) == 40
    for k in ("det_ap50", "det_ap50_small", "det_ap50_medium", "det_ap50_large", "primary_map", "secondary_map"):
        assert res[k] == pytest.approx(1.0), k
    assert res["primary_ap"]["Lying"] is None and res["secondary_ap"]["Hugging"] is None
    assert set(res["primary_ap"]) == set(PRIMARY) and set(res["secondary_ap"]) == set(SECONDARY)
    assert res["n_gt"] == {"all": 160, "small": 40, "medium": 80, "large": 40}  # lost ones excluded
    assert res["id_switches_per_100"] == 0.0 and res["tracking"]["matches"] == 160
    timed_ms = [20.0 if i % 2 else 10.0 for i in range(3, 40)]  # frame i took 10 ms (even) or 20 ms (odd)
    assert res["ms_mean"] == pytest.approx(np.mean(timed_ms)) and res["ms_median"] == pytest.approx(20.0)
    assert res["ms_2sigma"] == pytest.approx(2 * np.std(timed_ms, ddof=1))
    assert res["model"] == "oracle" and res["data"]["split"] == "test"
    json.dumps(res, allow_nan=False)


ORACLE_CASES = [
    # name, config, check(results)
    ("misses lower detection AP", OracleConfig(miss_rate=0.3, seed=1),
     lambda r: 0.55 < r["det_ap50"] < 0.85 and r["tracking"]["misses"] > 0),
    ("false positives below the true boxes keep AP", OracleConfig(false_per_frame=3, seed=2),
     lambda r: r["det_ap50"] == pytest.approx(1.0) and r["n_pred"] == 160 + 120),
    ("wrong actions lower action AP only", OracleConfig(action_accuracy=0.3, seed=3),
     lambda r: r["det_ap50"] == pytest.approx(1.0) and r["primary_map"] < 0.8 and r["secondary_map"] < 0.8),
    ("no action head", OracleConfig(actions=False),
     lambda r: r["primary_map"] is None and r["secondary_map"] is None and r["primary_ap"]["Walking"] is None),
    ("no tracker", OracleConfig(tracks=False),
     lambda r: r["id_switches_per_100"] is None and r["tracking"] is None),
    # 4 people change id once per 20-frame video (at frame 10): 8 switches in 40 frames; the
    # reset between videos must not count the next video's ids as switches
    ("relabelled tracks are identity switches", OracleConfig(relabel_every=10),
     lambda r: r["tracking"]["id_switches"] == 8 and r["id_switches_per_100"] == pytest.approx(20.0)),
    ("heavy jitter breaks small boxes first", OracleConfig(jitter_px=2.0, seed=4),
     lambda r: r["det_ap50_small"] < r["det_ap50_large"]),
]


@pytest.mark.parametrize("name,config,check", ORACLE_CASES, ids=[c[0] for c in ORACLE_CASES])
def test_oracle_variants(data_root, name, config, check):
    ds = DataSet.open(data_root, split="test")
    res = evaluate_model(ds, OraclePerception.from_dataset(ds, config), split="test", progress=False)
    assert check(res), {k: res[k] for k in ("det_ap50", "det_ap50_small", "det_ap50_large", "primary_map", "secondary_map")}


@pytest.mark.parametrize("max_frames,ok", [(17, True), (16, False)])
def test_too_few_frames_is_a_clear_error(data_root, max_frames, ok):
    ds = DataSet.open(data_root, split="test")
    oracle = OraclePerception.from_dataset(ds)
    if ok:
        assert evaluate_model(ds, oracle, max_frames=max_frames, progress=False)["frames"] == 2 * max_frames
        return
    with pytest.raises(ConfigError, match="30 timed"):
        evaluate_model(ds, oracle, max_frames=max_frames, progress=False)
    assert oracle.calls == []  # refused before running the model


# --------------------------------------------------------------------------- the CLI


def fake_pipeline(monkeypatch, load):
    """Install a stand-in drone_agent.onboard.loader whose load is ``load``."""
    module = types.ModuleType("drone_agent.onboard.loader")
    module.load = load
    monkeypatch.setitem(sys.modules, "drone_agent.onboard.loader", module)


def test_cli_writes_json_plots_and_coco(data_root, tmp_path, monkeypatch, capsys):
    ds = DataSet.open(data_root, split="test")
    oracle = OraclePerception.from_dataset(ds, OracleConfig(miss_rate=0.1, seed=5), model_id="oracle-v1")
    loaded = []
    fake_pipeline(monkeypatch, lambda weights=None, threads=2, int8=True: loaded.append(weights) or oracle)
    out = tmp_path / "res" / "eval.json"
    preds = tmp_path / "preds.json"
    rc = cli.main(["evaluate", "--data", str(data_root), "--weights", "w.pt", "--json", str(out),
                   "--predictions-out", str(preds), "--no-progress", "--bootstrap", "20"])
    assert rc == 0 and loaded == [Path("w.pt")]
    res = json.loads(out.read_text())
    assert CONTRACT_KEYS <= res.keys() and res["model"] == "oracle-v1" and res["frames"] == 40
    boot = res["bootstrap"]
    assert boot["resamples"] == 20 and boot["det_ap50"][0] <= res["det_ap50"] + 0.05 and boot["det_ap50"][1] <= 1.0
    assert boot["primary_map"] is not None and boot["primary_map"][0] <= boot["primary_map"][1]
    text = capsys.readouterr().out
    assert "AP50" in text and "Hand Shaking" in text and "mAP" in text and f"{100 * res['det_ap50']:.1f}" in text
    pngs = sorted(p.name for p in out.parent.glob("*.png"))
    assert pngs == ["eval_pr_det.png", "eval_pr_primary.png", "eval_pr_secondary.png"]
    assert all(str(out.parent / p) in text for p in pngs)

    # COCO results: image ids of okutama.image_id over the whole data set, scored like our AP
    coco = json.loads(preds.read_text())
    all_names = [v.name for v in DataSet.open(data_root, split="all").videos]
    expected_ids = {image_id(all_names.index(v.name), f) for v in ds.videos for f in range(len(v.frame_paths))}
    assert {r["image_id"] for r in coco} <= expected_ids and {r["category_id"] for r in coco} == {1}
    assert len(coco) == res["n_pred"]
    assert _pycocotools_ap(ds, all_names, coco) == pytest.approx(res["det_ap50"], abs=1e-3)


def _pycocotools_ap(ds, all_names, coco_results) -> float:
    import contextlib
    import io

    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    images, anns = [], []
    for v in ds.videos:
        for f in range(len(v.frame_paths)):
            iid = image_id(all_names.index(v.name), f)
            images.append({"id": iid})
            for lb in v.labels.get(f, ()):
                if not lb.lost:
                    x0, y0, x1, y1 = lb.xyxy
                    anns.append({"id": len(anns) + 1, "image_id": iid, "category_id": 1, "bbox": [x0, y0, x1 - x0, y1 - y0],
                                 "area": (x1 - x0) * (y1 - y0), "iscrowd": 0})
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "person"}]}
        gt.createIndex()
        ev = COCOeval(gt, gt.loadRes(coco_results), "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return float(ev.stats[1])


NO_WEIGHTS_CASES = [
    ("default weights missing", "weights-error"),
    ("pipeline not importable", "import-error"),
]


@pytest.mark.parametrize("name,how", NO_WEIGHTS_CASES, ids=[c[0] for c in NO_WEIGHTS_CASES])
def test_cli_without_weights_exits_3(data_root, tmp_path, monkeypatch, capsys, name, how):
    if how == "weights-error":
        def load(weights=None, threads=2, int8=True):
            raise WeightsError(f"expected weights at drone_agent/weights/default.pt, got none (asked {weights})")
        fake_pipeline(monkeypatch, load)
    else:
        monkeypatch.setitem(sys.modules, "drone_agent.onboard.loader", None)  # import raises ImportError
    out = tmp_path / "eval.json"
    rc = cli.main(["evaluate", "--data", str(data_root), "--json", str(out)])
    err = capsys.readouterr().err
    assert rc == 3 and "no shipped weights yet: pass --weights" in err and "Traceback" not in err
    assert err.startswith("drone-agent evaluate: ") and err.count("\n") == 1
    assert not out.exists()


def test_cli_invalid_weights_exit_3_before_any_frame(data_root, tmp_path, monkeypatch, capsys):
    def load(weights=None, threads=2, int8=True):
        raise WeightsError(f"expected a checkpoint with a state dict, got {weights}")
    fake_pipeline(monkeypatch, load)
    rc = cli.main(["evaluate", "--data", str(data_root), "--weights", str(tmp_path / "bad.pt"), "--json", str(tmp_path / "o.json")])
    err = capsys.readouterr().err
    assert rc == 3 and err == f"drone-agent evaluate: cannot load weights {tmp_path / 'bad.pt'}: expected a checkpoint with a state dict, got {tmp_path / 'bad.pt'}\n"


def _refused(tmp_path, data_root):
    blocker = tmp_path / "FILE"
    blocker.write_text("a file, not a folder")
    ok = str(tmp_path / "ok.json")
    data = str(data_root)
    return [
        ("unwritable --json", ["--data", data, "--json", str(blocker / "x.json")], "expected a writable results file (--json)"),
        ("unwritable --predictions-out", ["--data", data, "--json", ok, "--predictions-out", str(blocker / "p.json")],
         "expected a writable COCO results file (--predictions-out)"),
        ("unwritable --plots", ["--data", data, "--json", ok, "--plots", str(blocker)], "expected a writable plots folder"),
        ("missing data folder", ["--data", str(tmp_path / "nowhere"), "--json", ok], "expected a data set directory"),
        ("label set missing", ["--data", data, "--json", ok, "--split", "train", "--label-set", "SingleActionTrackingLabels"],
         "expected label files"),
        ("too few frames", ["--data", data, "--json", ok, "--max-frames", "16"], "30 timed"),
        ("--threads 0", ["--data", data, "--json", ok, "--threads", "0"], "argument --threads: expected an integer >= 1, got 0"),
        ("--max-frames 0", ["--data", data, "--json", ok, "--max-frames", "0"], "argument --max-frames: expected an integer >= 1"),
        ("--bootstrap 1", ["--data", data, "--json", ok, "--bootstrap", "1"], "argument --bootstrap: expected 0 (no intervals) or"),
        ("--bootstrap x", ["--data", data, "--json", ok, "--bootstrap", "x"], "argument --bootstrap: expected 0 (no intervals) or"),
    ]


@pytest.mark.parametrize("case", range(10))
def test_cli_expected_faults_are_one_line_before_any_work(data_root, tmp_path, monkeypatch, capsys, case):
    name, argv, message = _refused(tmp_path, data_root)[case]
    loaded = []
    fake_pipeline(monkeypatch, lambda weights=None, threads=2, int8=True: loaded.append(weights) or OraclePerception({}))
    rc = cli.main(["evaluate", "--weights", "w.pt", *argv])
    err = capsys.readouterr().err
    assert rc == 2, (name, err)
    assert err.startswith("drone-agent evaluate: ") and err.count("\n") == 1 and message in err, (name, err)
    assert loaded == [], name  # refused before the model is even loaded
    assert not (tmp_path / "ok.json").exists()


def test_cli_split_without_videos_is_one_line(tmp_path, monkeypatch, capsys):
    root = make_dataset(tmp_path / "d", {"1.1.1": "train", "1.1.2": "train"}, 20)
    fake_pipeline(monkeypatch, lambda weights=None, threads=2, int8=True: OraclePerception({}))
    rc = cli.main(["evaluate", "--data", str(root), "--weights", "w.pt", "--json", str(tmp_path / "o.json")])
    assert rc == 2 and capsys.readouterr().err == (
        f"drone-agent evaluate: expected videos of split 'test' in {root}, got none (see --split)\n")


def test_cli_help_shows_defaults_and_an_example(capsys):
    assert cli.main(["evaluate", "--help"]) == 0
    out = capsys.readouterr().out
    assert "(default: test)" in out and "(default: 2)" in out and "examples:" in out and "drone-agent evaluate --data" in out


def test_cli_bad_data_exits_2(tmp_path, monkeypatch, capsys):
    fake_pipeline(monkeypatch, lambda weights=None, threads=2, int8=True: OraclePerception({}))
    rc = cli.main(["evaluate", "--data", str(tmp_path / "nowhere"), "--weights", "w.pt", "--json", str(tmp_path / "o.json")])
    assert rc == 2 and "expected a data set directory" in capsys.readouterr().err
