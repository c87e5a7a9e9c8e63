"""scripts/swap_refiner.py: a joint checkpoint takes a detector's box refiner, nothing else."""

from __future__ import annotations

import sys

import pytest
import torch

from common.errors import WeightsError
from drone_agent.perception.activity import ActivityConfig, ActivityNet
from drone_agent.perception.pipeline import Perception, checkpoint_dict
from drone_agent.perception.poinet import POINet, POINetConfig
from tests.scripts import load_script

swap = load_script("swap_refiner")


def _pair(tmp_path):
    torch.manual_seed(0)
    cfg = POINetConfig(width=0.25, lateral_channels=4, head_channels=8, box_refiner=True, refiner_score=True)
    old, new = POINet(cfg), POINet(cfg)
    new.load_state_dict({k: v if k.startswith("box_refiner.") else old.state_dict()[k] for k, v in new.state_dict().items()})
    act = ActivityNet(ActivityConfig(feat_channels=cfg.feat_channels, hidden=8, enc_channels=4))
    base = {**cfg.to_dict(), "input_wh": [96, 64]}
    joint = checkpoint_dict("joint", {**base, "activity": act.config.to_dict(), "runtime": {"det_weight": 0.6}},
                            {**{f"poinet.{k}": v for k, v in old.state_dict().items()},
                             **{f"activity.{k}": v for k, v in act.state_dict().items()}}, {"stage": "activity"})
    det = checkpoint_dict("poinet", {**base, "refiner_split": 1.4, "refiner_nms_iou": 0.5}, new.state_dict(),
                          {"box_refiner": {"frames": 7}})
    torch.save(joint, tmp_path / "joint.pt")
    torch.save(det, tmp_path / "det.pt")
    return joint, det


def test_the_joint_file_gets_the_refiner_and_keeps_the_rest(tmp_path, monkeypatch):
    joint, det = _pair(tmp_path)
    monkeypatch.setattr(sys, "argv", ["swap_refiner.py", str(tmp_path / "joint.pt"), str(tmp_path / "det.pt"), str(tmp_path / "out.pt")])
    assert swap.main() == 0
    out = torch.load(tmp_path / "out.pt", weights_only=True)
    assert set(out["state_dict"]) == set(joint["state_dict"])
    for k, v in out["state_dict"].items():
        want = det["state_dict"][k[len("poinet."):]] if k.startswith("poinet.box_refiner.") else joint["state_dict"][k]
        assert torch.equal(v, want), k
    assert any(not torch.equal(v, joint["state_dict"][k]) for k, v in out["state_dict"].items())  # the refiner did change
    assert out["config"]["refiner_split"] == 1.4 and out["config"]["refiner_nms_iou"] == 0.5
    assert out["config"]["runtime"] == {"det_weight": 0.6} and out["meta"]["stage"] == "activity"
    assert out["meta"]["box_refiner"] == {"frames": 7}
    Perception.load(tmp_path / "out.pt", threads=1)  # loads as a joint model


def test_a_different_detector_network_is_refused(tmp_path):
    joint, det = _pair(tmp_path)
    key = next(k for k in det["state_dict"] if not k.startswith("box_refiner."))
    det["state_dict"][key] = det["state_dict"][key] + 1
    with pytest.raises(WeightsError, match="same detector network"):
        swap.swap_refiner(joint, det)
    with pytest.raises(WeightsError, match="joint and a detector"):
        swap.swap_refiner(det, joint)
