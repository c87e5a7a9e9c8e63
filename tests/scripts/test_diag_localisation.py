"""scripts/diag_localisation.py end to end, with the oracle test double as the detector."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from drone_agent.data.okutama import DataSet
from tests.training.doubles_perception import OracleConfig, OraclePerception
from tests.training.test_evaluate_model import make_dataset
from tests.scripts import load_script

diag = load_script("diag_localisation")


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("loc"), {f"1.1.{i}": "test" for i in range(1, 4)}, 6)


def run(monkeypatch, data_root, tmp_path, config: OracleConfig, capsys) -> tuple[int, str]:
    oracle = OraclePerception.from_dataset(DataSet.open(data_root, split="test"), config)

    class OracleDetector:  # the script reads the detector stage: detect_raw(frame).to_frame()
        @staticmethod
        def load(weights, threads=2):
            return SimpleNamespace(detect_raw=lambda frame: SimpleNamespace(to_frame=lambda: oracle(frame).xyxy))

    monkeypatch.setattr(diag, "Perception", OracleDetector)
    monkeypatch.setattr(sys, "argv", ["diag_localisation.py", "--weights", "o.pt", "--data", str(data_root),
                                      "--frames", "6", "--png", str(tmp_path / "grid.png")])
    rc = diag.main()
    return rc, capsys.readouterr().out


def test_exact_boxes_are_found_at_every_iou_and_give_no_near_misses(monkeypatch, data_root, tmp_path, capsys):
    rc, out = run(monkeypatch, data_root, tmp_path, OracleConfig(), capsys)
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("all"))
    assert rc == 0 and line.split()[2:] == ["1.000"] * 4
    assert "near misses" not in out and not (tmp_path / "grid.png").exists()


def test_jittered_boxes_are_near_misses_drawn_in_the_grid(monkeypatch, data_root, tmp_path, capsys):
    rc, out = run(monkeypatch, data_root, tmp_path, OracleConfig(jitter_px=6.0, seed=1), capsys)
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("all"))
    recall = [float(v) for v in line.split()[2:]]
    assert rc == 0 and recall == sorted(recall, reverse=True) and recall[3] < 1.0
    assert "near misses" in out and cv2.imread(str(tmp_path / "grid.png")) is not None


def test_covered_by_others_is_the_largest_share_one_other_box_covers():
    boxes = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [100, 100, 104, 104], [101, 101, 103, 103]], float)
    share = diag.covered_by_others(boxes)
    assert share == pytest.approx([0.5, 0.5, 0.25, 1.0])
    assert diag.covered_by_others(boxes[:1]).tolist() == [0.0]
