"""scripts/actions_on_truth_boxes.py end to end with the shipped model file: on the true boxes every
person is there (det AP50 near 1, where the detector finds no one on these flat frames), and a
model without ActivityNet is refused in one line."""

from __future__ import annotations

import json

from tests.scripts import load_script
from tests.training.test_evaluate_model import make_dataset

truth = load_script("actions_on_truth_boxes")


def test_the_true_boxes_row_has_every_person(tmp_path, capsys):
    root = make_dataset(tmp_path / "set", {"1.1.1": "test", "1.1.2": "test"}, 18)
    out = tmp_path / "t.json"
    assert truth.main(["--data", str(root), "--resamples", "20", "--threads", "1", "--no-progress", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    found, given = res["rows"]["detector boxes"], res["rows"]["true boxes"]
    assert res["frames"] == 36 and given["det_ap50"] >= 0.95 > found["det_ap50"]
    assert given["primary_map"] is not None and set(given["ci95"]) == {"det_ap50", "primary_map", "secondary_map"}
    assert "true boxes" in capsys.readouterr().out


def test_a_model_without_activitynet_is_refused(tmp_path, monkeypatch, capsys):
    root = make_dataset(tmp_path / "set", {"1.1.1": "test"}, 12)
    monkeypatch.setattr(truth, "load", lambda *a, **k: object())  # a detector-only model's stand-in
    assert truth.main(["--data", str(root), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "expected a joint on-board model file" in err[0]
