"""scripts/compare_models.py end to end, with the oracle test doubles in place of both models: on
an Okutama-layout set (videos resampled) and on a COCO folder (images resampled)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from drone_agent.data.okutama import DataSet
from tests.scripts import load_script
from tests.training.doubles_perception import FolderOracle, OracleConfig, OraclePerception
from tests.training.test_evaluate_folder import make_folder
from tests.training.test_evaluate_model import make_dataset

compare_models = load_script("compare_models")


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("cmp"), {f"1.1.{i}": "test" for i in range(1, 5)}, 10)


def run(monkeypatch, data_root, tmp_path, configs: dict[str, OracleConfig]) -> dict:
    ds = DataSet.open(data_root, split="test")
    loaded = []

    def fake_load(weights, threads=2, int8=True, **options):
        loaded.append(Path(weights).name)
        return OraclePerception.from_dataset(ds, configs[Path(weights).name], model_id=Path(weights).name)

    monkeypatch.setattr(compare_models, "load", fake_load)
    out = tmp_path / "cmp.json"
    monkeypatch.setattr(sys, "argv", ["compare_models.py", "--data", str(data_root), "--a", "a.pt", "--b", "b.pt",
                                      "--resamples", "50", "--json", str(out)])
    assert compare_models.main() == 0
    assert loaded == ["a.pt", "b.pt"]
    return json.loads(out.read_text())


def test_a_better_model_is_ahead_in_every_resample(monkeypatch, data_root, tmp_path, capsys):
    good = OracleConfig(seed=1)
    poor = OracleConfig(miss_rate=0.4, action_accuracy=0.3, seed=2)
    res = run(monkeypatch, data_root, tmp_path, {"a.pt": good, "b.pt": poor})
    assert res["videos"] == 4 and res["resamples"] == 50
    assert res["a_figures"]["det_ap50"] == pytest.approx(1.0)
    assert res["b_figures"]["det_ap50"] < 0.8
    for k in ("det_ap50", "primary_map"):
        lo, hi = res[k]["a_minus_b"]
        assert 0 < lo <= hi and res[k]["a_ahead"] == 1.0
    assert "A ahead in 100 %" in capsys.readouterr().out


def test_a_model_against_itself_differs_by_nothing(monkeypatch, data_root, tmp_path):
    same = OracleConfig(jitter_px=1.0, miss_rate=0.2, seed=3)
    res = run(monkeypatch, data_root, tmp_path, {"a.pt": same, "b.pt": same})
    assert res["a_figures"] == res["b_figures"]
    for k in ("det_ap50", "primary_map", "secondary_map"):
        assert res[k]["a_minus_b"] == [0.0, 0.0] and res[k]["a_ahead"] == 0.0


def test_on_a_coco_folder_the_images_are_resampled_and_the_centre_hit_ap_compared(monkeypatch, tmp_path, capsys):
    boxes = make_folder(tmp_path)
    options = []

    def fake_load(weights, threads=2, int8=True, **kw):
        options.append(kw)
        return FolderOracle.from_files(boxes, miss_first=Path(weights).name == "b.pt")

    monkeypatch.setattr(compare_models, "load", fake_load)
    out = tmp_path / "cmp.json"
    monkeypatch.setattr(sys, "argv", ["compare_models.py", "--data", str(tmp_path), "--a", "a.pt", "--b", "b.pt",
                                      "--resamples", "40", "--tiles", "2x2", "--json", str(out)])
    assert compare_models.main() == 0
    res = json.loads(out.read_text())
    assert res["images"] == 3 and "primary_map" not in res
    assert [o["tiling"].cols for o in options] == [2, 2]
    for k in ("det_ap30", "det_ap50", "det_ap_centre"):
        assert res["a_figures"][k] == pytest.approx(1.0) and res["b_figures"][k] < 1.0
        lo, hi = res[k]["a_minus_b"]
        assert 0 < lo <= hi and res[k]["a_ahead"] == 1.0
    assert "det_ap_centre" in capsys.readouterr().out


def test_on_a_coco_folder_models_at_different_input_sizes_are_paired_in_frame_pixels(monkeypatch, tmp_path):
    boxes = make_folder(tmp_path)  # the same boxes, one model seeing the frames at 0.5, the other at 0.8
    monkeypatch.setattr(compare_models, "load", lambda weights, threads=2, int8=True, **kw: FolderOracle.from_files(
        boxes, false_positive=True, scale=0.5 if Path(weights).name == "a.pt" else 0.8))
    out = tmp_path / "cmp.json"
    monkeypatch.setattr(sys, "argv", ["compare_models.py", "--data", str(tmp_path), "--a", "a.pt", "--b", "b.pt",
                                      "--resamples", "40", "--json", str(out)])
    assert compare_models.main() == 0
    res = json.loads(out.read_text())
    for k in ("det_ap30", "det_ap50", "det_ap_centre"):
        assert res["a_figures"][k] == res["b_figures"][k] < 1.0
        assert res[k]["a_minus_b"] == [0.0, 0.0] and res[k]["a_ahead"] == 0.0


def test_a_missing_model_is_one_line_exit_2(monkeypatch, data_root, tmp_path, capsys):
    monkeypatch.setattr(sys, "argv", ["compare_models.py", "--data", str(data_root), "--a", str(tmp_path / "none.pt"),
                                      "--b", str(tmp_path / "none.pt")])
    assert compare_models.main() == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("compare_models: ") and "\n" not in err and "none.pt" in err
