"""scripts/distill_stem.py on a tiny joint checkpoint: only the fast stem learns (its loss falls),
everything else is the teacher's, the result runs as a pipeline, resume goes on, bad input is one line."""

from __future__ import annotations

import sys

import cv2
import numpy as np
import pytest
import torch

from drone_agent.perception.activity import ActivityConfig, ActivityNet
from drone_agent.perception.pipeline import Perception, checkpoint_dict, read_checkpoint
from drone_agent.perception.poinet import POINet, POINetConfig
from tests.scripts import load_script

distill_stem = load_script("distill_stem")


@pytest.fixture()
def teacher(tmp_path):
    torch.manual_seed(0)
    pcfg = POINetConfig(backbone="efficientnet-lite0", width=1.0, max_stride=16, lateral_channels=4, head_channels=8)
    poinet = POINet(pcfg)
    act = ActivityNet(ActivityConfig(feat_channels=pcfg.feat_channels, hidden=8, enc_channels=4))
    state = {**{f"poinet.{k}": v for k, v in poinet.state_dict().items()}, **{f"activity.{k}": v for k, v in act.state_dict().items()}}
    config = {**pcfg.to_dict(), "input_wh": [96, 64], "activity": act.config.to_dict()}
    path = tmp_path / "teacher.pt"
    torch.save(checkpoint_dict("joint", config, state, {"stage": "activity"}), path)
    frames = tmp_path / "frames" / "video"
    frames.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(4):  # smooth random images: texture the stem can learn
        img = cv2.resize(rng.integers(0, 255, (12, 16, 3), dtype=np.uint8), (128, 96), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(frames / f"{i}.jpg"), img)
    return path, tmp_path / "frames"


def run(monkeypatch, *args) -> int:
    monkeypatch.setattr(sys, "argv", ["distill_stem.py", *map(str, args)])
    return distill_stem.main()


def test_only_the_fast_stem_learns_and_the_student_runs(monkeypatch, teacher, tmp_path, capsys):
    path, frames = teacher
    out = tmp_path / "student.pt"
    assert run(monkeypatch, "--teacher", path, "--data", frames, "--out", out, "--steps", 60, "--batch", 4, "--crop", 64,
               "--lr", 1e-2, "--threads", 1) == 0
    ckpt, _ = read_checkpoint(out)
    t, _ = read_checkpoint(path)
    assert ckpt["model"] == "joint" and ckpt["config"]["fast_stem"] is True and ckpt["meta"]["stage"] == "distill-stem"
    assert ckpt["meta"]["teacher_meta"] == {"stage": "activity"}
    kept = [k for k in t["state_dict"] if not k.startswith(("poinet.backbone._conv_stem.", "poinet.backbone._bn0.",
                                                            "poinet.backbone._blocks.0.", "poinet.backbone._blocks.1."))]
    assert all(torch.equal(ckpt["state_dict"][k], t["state_dict"][k]) for k in kept)  # later blocks, heads, ActivityNet
    assert any(k.startswith("poinet.backbone._fast_stem.") for k in ckpt["state_dict"])
    st = torch.load(str(out) + ".state", weights_only=False)
    assert np.mean(st["curve"][-10:]) < 0.5 * np.mean(st["curve"][:10])  # it learns the teacher's output
    det = Perception.load(out, threads=1)(np.full((64, 96, 3), 120, np.uint8))
    assert det.xyxy.shape[1] == 4
    assert "wrote" in capsys.readouterr().out


def test_outputs_trains_the_whole_detector_from_the_first_runs_student(monkeypatch, teacher, tmp_path):
    path, frames = teacher
    common = ["--teacher", path, "--data", frames, "--batch", 2, "--crop", 64, "--threads", 1]
    assert run(monkeypatch, *common, "--out", tmp_path / "stem.pt", "--steps", 5) == 0
    assert run(monkeypatch, *common, "--out", tmp_path / "joint.pt", "--steps", 5, "--outputs", "--student", tmp_path / "stem.pt") == 0
    first, _ = read_checkpoint(tmp_path / "stem.pt")
    t, _ = read_checkpoint(path)
    ckpt, _ = read_checkpoint(tmp_path / "joint.pt")
    assert ckpt["meta"]["outputs"] is True and ckpt["meta"]["student"].endswith("stem.pt")
    sd = ckpt["state_dict"]
    assert not torch.equal(sd["poinet.seg_head.2.weight"], t["state_dict"]["poinet.seg_head.2.weight"])  # later layers learn
    assert not torch.equal(sd["poinet.backbone._fast_stem.conv.weight"], first["state_dict"]["poinet.backbone._fast_stem.conv.weight"])
    for k in ("poinet.backbone._blocks.5._bn1.running_mean", "poinet.backbone._fast_stem.bn.running_var"):  # statistics kept
        assert torch.equal(sd[k], (t if "_blocks" in k else first)["state_dict"][k])
    assert all(torch.equal(v, t["state_dict"][k]) for k, v in sd.items() if k.startswith("activity."))
    assert run(monkeypatch, *common, "--out", tmp_path / "x.pt", "--outputs", "--student", path) == 2  # no fast stem


def test_resume_goes_on_from_the_saved_state(monkeypatch, teacher, tmp_path):
    path, frames = teacher
    out = tmp_path / "student.pt"
    common = ["--teacher", path, "--data", frames, "--out", out, "--batch", 2, "--crop", 64, "--threads", 1, "--save-every", 5]
    assert run(monkeypatch, *common, "--steps", 10) == 0
    assert run(monkeypatch, *common, "--steps", 15, "--resume") == 0
    st = torch.load(str(out) + ".state", weights_only=False)
    assert st["step"] == 15 and len(st["curve"]) == 15
    assert read_checkpoint(out)[0]["meta"]["steps"] == 15


def test_bad_teacher_or_data_is_one_line_exit_2(monkeypatch, teacher, tmp_path, capsys):
    path, frames = teacher
    assert run(monkeypatch, "--teacher", tmp_path / "none.pt", "--data", frames, "--out", tmp_path / "o.pt") == 2
    assert run(monkeypatch, "--teacher", path, "--data", tmp_path / "empty", "--out", tmp_path / "o.pt") == 2
    assert run(monkeypatch, "--teacher", path, "--data", frames, "--out", tmp_path / "o.pt", "--resume") == 2
    errs = capsys.readouterr().err.strip().splitlines()
    assert len(errs) == 3 and all(e.startswith("distill_stem: ") for e in errs)
    assert "none.pt" in errs[0] and "frames" in errs[1] and ".state" in errs[2]
