"""scripts/diag_refiner_stages.py: the stages of a real (random) refiner, and the recall table."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from drone_agent.data.okutama import DataSet
from drone_agent.perception.boxes import BoxConfig
from drone_agent.perception.pipeline import Perception, build_detector, checkpoint_dict
from drone_agent.perception.poinet import POINetConfig
from drone_agent.perception.refine import BoxRefiner
from tests.scripts import load_script
from tests.training.test_evaluate_model import make_dataset

diag = load_script("diag_refiner_stages")


def _checkpoint(path, **refiner):
    config = {**POINetConfig(width=0.5, lateral_channels=4, head_channels=4).to_dict(), "box_refiner": True,
              "refiner_score": True, "input_wh": [128, 96], **refiner,
              "box": BoxConfig(decoder="moments", moment_threshold=0.5).to_dict()}
    torch.manual_seed(0)
    net = build_detector("poinet", {**config, "refiner_hypotheses": 1})  # the same draws for S either way
    net.box_refiner = BoxRefiner(net.config.feat_channels, score=True, hypotheses=config.get("refiner_hypotheses", 1))
    with torch.no_grad():  # a random net's S is flat: make it vary, so the box generator finds blobs
        net.seg_head[-1].bias.fill_(0.0)
        net.seg_head[-1].weight.normal_(0, 3e4)
    torch.save(checkpoint_dict("poinet", config, net.state_dict(), {}), path)
    return path


@pytest.mark.parametrize("hypotheses", [1, 2])
def test_stage_boxes_of_a_fresh_refiner(tmp_path, hypotheses):
    per = Perception.load(_checkpoint(tmp_path / "r.pt", refiner_split=1.2, refiner_hypotheses=hypotheses), threads=1)
    frame = np.random.default_rng(3).integers(0, 255, (96, 128, 3), np.uint8)
    decoded, split, refined, final = diag.stage_boxes(per, frame)
    assert len(decoded) >= 2 and len(split) > len(decoded)  # some blobs are elongated
    np.testing.assert_allclose(split[: len(decoded)], decoded, atol=1e-4)
    assert refined.shape == (hypotheses * len(split), 4)
    np.testing.assert_allclose(refined, np.repeat(split, hypotheses, axis=0), atol=1e-3)  # a fresh refiner: the identity
    assert 0 < len(final) <= len(refined)


def test_the_table_counts_people_per_stage(monkeypatch, tmp_path, capsys):
    root = make_dataset(tmp_path / "d", {"1.1.1": "test", "1.1.2": "test"}, 4)
    data = DataSet.open(root, split="test")
    truth = {p: np.asarray([lb.xyxy for lb in v.labels.get(f, ()) if not lb.lost], np.float32)
             for v in data.videos for f, p in enumerate(v.frame_paths)}
    nothing = np.zeros((0, 4), np.float32)
    monkeypatch.setattr(diag, "read_frame", lambda path: path)  # the "frame" is its path: stage_boxes looks it up
    monkeypatch.setattr(diag, "stage_boxes", lambda per, path: [nothing, truth[path], truth[path] + 100.0, truth[path]])
    monkeypatch.setattr(diag.Perception, "load", staticmethod(lambda w, threads=2: type("P", (), {"model": type("M", (), {"box_refiner": 1})})()))
    monkeypatch.setattr(sys, "argv", ["diag_refiner_stages.py", "--weights", "x.pt", "--data", str(root), "--frames", "4"])
    assert diag.main() == 0
    row = next(ln for ln in capsys.readouterr().out.splitlines() if ln.strip().startswith("all"))
    assert row.split()[2:] == ["0.000", "1.000", "0.000", "1.000"]
