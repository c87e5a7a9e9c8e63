from dataclasses import dataclass

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from common.errors import ConfigError, WeightsError
from drone_agent.perception.activity import ActivityConfig, ActivityNet
from drone_agent.perception.boxes import BoxConfig, generate_boxes
from drone_agent.perception.postprocess import RuntimeConfig
from drone_agent.perception.tracking import TrackerConfig
from drone_agent.training.clips import FrameTruth
from drone_agent.training.joint import (
    ClipSequences,
    JointLossConfig,
    JointModel,
    joint_loss,
    make_optimizer,
    match_targets,
    training_tracker,
)
from drone_agent.training.targets import encode_targets

torch.set_num_threads(1)


@dataclass(frozen=True)
class TinyDetectorConfig:
    stride: int = 4
    feat_channels: int = 8


class TinyDetector(nn.Module):
    """A test double with POINet's interface: features, seg_logits, reg at stride 4."""

    def __init__(self):
        super().__init__()
        self.config = TinyDetectorConfig()
        self.body = nn.Sequential(nn.Conv2d(3, 8, 4, 4), nn.BatchNorm2d(8), nn.ReLU())
        self.seg = nn.Conv2d(8, 1, 1)
        self.reg = nn.Conv2d(8, 2, 1)

    def forward(self, x):
        f = self.body(x)
        return {"features": f, "seg_logits": self.seg(f), "reg": torch.sigmoid(self.reg(f))}


def det_loss_double(out, boxes_per_image):
    seg = out["seg_logits"]
    h, w = seg.shape[-2:]
    target = torch.from_numpy(np.stack([encode_targets(b, (h, w), 4)[0] for b in boxes_per_image]))[:, None]
    return F.binary_cross_entropy_with_logits(seg, target)


def truth(boxes, tracks, primary, secondary):
    return FrameTruth(np.array(boxes, np.float32).reshape(-1, 4), np.array(tracks, np.int64),
                      np.array(primary, np.int64), np.array(secondary, np.int64))


def fake_batch(t_len=3):
    """Two 64x64 clips: bright people on a dark ground, moving right 2 px per frame."""
    images = torch.full((2, t_len, 3, 64, 64), 0.1)
    clips = []
    people = [[(8, 8, 16, 24, 0, 1, 7), (36, 30, 44, 46, 1, 3, 0)], [(20, 20, 28, 36, 5, 4, 2)]]
    for b, persons in enumerate(people):
        frames = []
        for t in range(t_len):
            rows = [(x0 + 2 * t, y0, x1 + 2 * t, y1) for x0, y0, x1, y1, *_ in persons]
            for (x0, y0, x1, y1), (*_, p, _) in zip(rows, persons):
                images[b, t, :, y0:y1, x0:x1] = 0.2 + 0.15 * p
            frames.append(truth(rows, [p[4] for p in persons], [p[5] for p in persons], [p[6] for p in persons]))
        frames[-1] = truth(frames[-1].xyxy[:1], frames[-1].track[:1], frames[-1].primary[:1], frames[-1].secondary[:1]) if b == 0 else frames[-1]
        clips.append(tuple(frames))
    return images, clips


def make_model(attention=True):
    torch.manual_seed(0)
    det = TinyDetector()
    act = ActivityNet(ActivityConfig(feat_channels=8, stride=4, hidden=16, enc_channels=8, max_steps=3, attention=attention))
    return JointModel(det, act)


@pytest.mark.parametrize("attention", [True, False])
def test_joint_training_step_reduces_the_loss(attention):
    model = make_model(attention).train()
    images, clips = fake_batch()
    opt = make_optimizer(model, lr=1e-2)
    cfg = JointLossConfig(negatives=2, shifted=1)
    box_fn = lambda s, r: generate_boxes(s, r, BoxConfig())  # noqa: E731
    losses = []
    for _ in range(12):
        loss, parts = joint_loss(model, images, clips, cfg, det_loss_double, box_fn, np.random.default_rng(0))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(parts["loss"])
        assert parts["boxes"] > 0 and np.isfinite(parts["loss"])
    assert losses[-1] < 0.8 * losses[0]


def test_action_gradient_reaches_the_detector():
    model = make_model().train()
    images, clips = fake_batch()
    cfg = JointLossConfig(det_weight=0.0, conf_weight=0.0)
    loss, _ = joint_loss(model, images, clips, cfg, det_loss_double, lambda s, r: (np.zeros((0, 4)), np.zeros(0)),
                         np.random.default_rng(1))
    loss.backward()
    assert model.poinet.body[0].weight.grad.abs().sum() > 0
    assert model.poinet.seg.weight.grad is None or model.poinet.seg.weight.grad.abs().sum() == 0
    model.zero_grad(set_to_none=True)
    loss, parts = joint_loss(model, images, clips, JointLossConfig(), det_loss_double, lambda s, r: (np.zeros((0, 4)), np.zeros(0)),
                             np.random.default_rng(1), freeze_detector=True)
    loss.backward()
    assert parts["det"] == 0.0 and all(p.grad is None for p in model.poinet.parameters())
    assert model.activity.conf_head.weight.grad.abs().sum() > 0


def test_match_targets_table():
    gt = [truth([(0, 0, 10, 20), (50, 50, 60, 70)], [1, 2], [1, -1], [7, 3]), FrameTruth.empty()]
    boxes = np.array([(1, 0, 11, 20), (52, 50, 62, 70), (20, 20, 30, 40), (0, 0, 10, 20), (0, 0, 5, 20)], np.float64)
    conf, pri, sec = match_targets(boxes, np.array([0, 0, 0, 1, 0]), gt, 0.5)
    assert conf.tolist() == [1, 1, 0, 0, 1]
    assert pri.tolist() == [1, -1, -1, -1, 1] and sec.tolist() == [7, 3, -1, -1, 7]
    empty = match_targets(np.zeros((0, 4)), np.zeros(0, np.int64), gt, 0.5)
    assert all(len(a) == 0 for a in empty)


def test_sequences_keep_keys_and_jitter_per_track():
    _, clips = fake_batch()
    seqs = ClipSequences(clips, (64, 64), JointLossConfig(negatives=3, shifted=1, jitter_frame=0.0), np.random.default_rng(0))
    none = [(np.zeros((0, 4)), np.zeros(0))] * 2
    boxes0, bidx0, keys0, _ = seqs.boxes_at(0, none)
    boxes1, _, keys1, _ = seqs.boxes_at(1, none)
    assert ("gt", 0, 0) in keys0 and ("shift", 0, 0) in keys0 and ("neg", 1, 2) in keys0
    assert keys0 == keys1 and len(boxes0) == (2 + 1 + 3) + (1 + 1 + 3)
    i = keys0.index(("gt", 0, 0))
    np.testing.assert_allclose(boxes1[i] - boxes0[i], [2, 0, 2, 0], atol=1e-6)  # same per-track jitter, person moved 2 px
    pred = [(np.array([[8.0, 8.0, 16.0, 24.0]]), np.array([0.9])), (np.zeros((0, 4)), np.zeros(0))]
    _, _, keys2, _ = seqs.boxes_at(2, pred)
    _, _, keys3, ended = seqs.boxes_at(2, none)
    assert ("det", 0, 0) in keys2 and ("det", 0, 0) not in keys3 and ended == []  # missed once, still alive


def test_detector_tracks_take_out_the_camera_shift():
    """A static person under a camera that pans 12 px a frame: with the shift, one track; without, the
    10 px box overlaps its last place too little (IoU < 0.1) and is taken for someone new."""
    clips = [(FrameTruth.empty(),) * 3]
    cfg = JointLossConfig(negatives=0, shifted=0)
    keys = {}
    for with_shift in (True, False):
        seqs = ClipSequences(clips, (128, 64), cfg, np.random.default_rng(0))
        seen = []
        for t in range(3):
            box = np.array([[20.0 + 12 * t, 10.0, 30.0 + 12 * t, 30.0]])
            shifts = [np.array([12.0, 0.0])] if with_shift else None
            _, _, k, _ = seqs.boxes_at(t, [(box, np.array([0.9]))], shifts)
            seen.append(k[0])
        keys[with_shift] = seen
    assert len(set(keys[True])) == 1
    assert len(set(keys[False])) == 3


def test_detector_sequences_follow_the_runtime_tracker_rules():
    """The training sequences take the runtime's duplicate rule (a second box on a tracked person starts no
    sequence, as it is not reported at inference) and start a sequence at every other box's first frame."""
    rt = RuntimeConfig.from_dict({"tracker": {"duplicate_ios": 0.5, "min_hits": 3}})
    tracker = training_tracker(rt)
    assert tracker.min_hits == 1 and tracker.duplicate_ios == 0.5
    clips = [(FrameTruth.empty(),) * 2]
    cfg = JointLossConfig(negatives=0, shifted=0)
    person, apart = np.array([[10.0, 10.0, 20.0, 30.0]]), np.array([[60.0, 10.0, 70.0, 30.0]])
    frame0 = (np.concatenate([person, apart]), np.array([0.9, 0.8]))
    frame1 = (np.concatenate([person + 1.0, person + [[1.0, 12.0, 1.0, 1.0]]]), np.array([0.9, 0.3]))  # + a box inside
    for trk, n1 in ((tracker, 1), (TrackerConfig(min_hits=1), 2)):
        seqs = ClipSequences(clips, (128, 64), cfg, np.random.default_rng(0), trk)
        _, _, keys0, _ = seqs.boxes_at(0, [frame0])
        _, _, keys1, _ = seqs.boxes_at(1, [frame1])
        assert len(keys0) == 2 and len(keys1) == n1 and keys1[0] == keys0[0]


def test_joint_loss_feeds_the_refiner_boxes_when_the_detector_has_a_refiner(monkeypatch):
    import drone_agent.training.joint as joint

    model = make_model().train()
    model.poinet.box_refiner = nn.Linear(1, 1)  # a stand-in: second_look is replaced below
    model.poinet.config = type("Cfg", (), {"stride": 4, "feat_channels": 8})()
    calls = []

    def fake_second_look(refiner, post, features, seg_prob, image, boxes_map, scores, stride):
        assert refiner is model.poinet.box_refiner and not features.requires_grad
        assert features.shape[0] == 1 and image.shape[0] == 1 and seg_prob.ndim == 2 and stride == 4
        calls.append(len(boxes_map))
        return np.array([[2.0, 2.0, 4.0, 6.0]]), np.array([0.7])  # one box, whatever came in

    monkeypatch.setattr(joint, "second_look", fake_second_look)
    images, clips = fake_batch()
    seen = []
    real_boxes_at = ClipSequences.boxes_at

    def spy(self, t, predicted, shifts=None):
        seen.append([p[0].tolist() for p in predicted])
        return real_boxes_at(self, t, predicted, shifts)

    monkeypatch.setattr(ClipSequences, "boxes_at", spy)
    joint_loss(model, images, clips, JointLossConfig(), det_loss_double,
               lambda s, r: (np.zeros((0, 4)), np.zeros(0)), np.random.default_rng(0))
    assert len(calls) == 2 * 3  # each clip, each frame
    assert all(frame == [[[8.0, 8.0, 16.0, 24.0]]] * 2 for frame in seen)  # refined boxes, in window px


def test_model_checks_channels():
    with pytest.raises(ConfigError):
        JointModel(TinyDetector(), ActivityNet(ActivityConfig(feat_channels=5)))


# --------------------------------------------------------------------------- clips and the command


def _tiny_dataset(root, n_frames=8, wh=(96, 64), name="1.1.1"):
    """One video (1.1.1: train split by the official rule), two people moving right 2 px per frame."""
    import cv2

    from drone_agent.data.okutama import make_label, write_label_file

    frames_dir = root / "Frames" / name
    frames_dir.mkdir(parents=True)
    labels = []
    for f in range(n_frames):
        img = np.full((wh[1], wh[0], 3), 40, np.uint8)
        for track, (x0, y0, acts) in enumerate([(10, 10, ("Walking", "Carrying")), (50, 30, ("Standing",))]):
            box = (x0 + 2 * f, y0, x0 + 2 * f + 8, y0 + 16)
            img[box[1]:box[3], box[0]:box[2]] = 200
            labels.append(make_label(track, box, f, acts))
        labels.append(make_label(9, (0, 0, 5, 5), f, ("Standing",), lost=True))
        cv2.imwrite(str(frames_dir / f"{f}.jpg"), img)
    label_dir = root / "Labels" / "MultiActionLabels" / f"{wh[0]}x{wh[1]}"
    label_dir.mkdir(parents=True)
    write_label_file(label_dir / f"{name}.txt", labels)
    return root


def test_clip_dataset_windows_and_flip(tmp_path):
    from drone_agent.data.okutama import DataSet
    from drone_agent.training.clips import ClipConfig, ClipDataset, collate_clips, index_clips

    data = DataSet.open(_tiny_dataset(tmp_path / "d"), split="train")
    cfg = ClipConfig(length=3, step=3, window_wh=(64, 64), input_wh=(96, 64), augment=False)
    refs = index_clips(data, cfg)
    assert [r.frames for r in refs] == [(0, 1, 2), (3, 4, 5)]
    clip = ClipDataset(data, cfg)[0]
    assert clip.images.shape == (3, 3, 64, 64)
    f0 = clip.truth[0]
    assert f0.track.tolist() == [0] or f0.track.tolist() == [0, 1]  # lost person never appears
    assert 9 not in f0.track.tolist() and f0.primary[0] == 1 and f0.secondary[0] == 0
    x0, y0, x1, y1 = f0.xyxy[0].round().astype(int)
    assert clip.images[0, 0, y0:y1, x0:x1].mean() > 0.6  # the bright person is inside its box
    aug = ClipDataset(data, replace_cfg(cfg, augment=True), seed=3)
    for i in range(4):
        c = aug[i % 2]
        for t, ft in enumerate(c.truth):
            for bx0, by0, bx1, by1 in ft.xyxy.round().astype(int):
                assert c.images[t, :, by0:by1, bx0:bx1].mean() > c.images[t].mean()
    images, truth = collate_clips([clip, clip])
    assert images.shape == (2, 3, 3, 64, 64) and len(truth) == 2
    assert index_clips(data, replace_cfg(cfg, length=20)) == []


def replace_cfg(cfg, **kw):
    from dataclasses import replace

    return replace(cfg, **kw)


def _tiny_detector_checkpoint(path, kind="poinet"):
    from drone_agent.perception.pipeline import build_detector, checkpoint_dict
    from drone_agent.perception.poinet import POINetConfig

    torch.manual_seed(0)
    cfg = {**POINetConfig(width=0.25, lateral_channels=4, head_channels=8).to_dict(), "input_wh": [96, 64]}
    torch.save(checkpoint_dict(kind, cfg, build_detector(kind, cfg).state_dict(), {}), path)


def _args(tmp_path, **kw):
    import argparse

    from drone_agent.training.joint import add_joint_arguments

    parser = argparse.ArgumentParser()
    parser.add_argument("--data")
    parser.add_argument("--out")
    parser.add_argument("--init")
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--time-budget-min", type=float, default=None)
    parser.add_argument("--lr", type=float, default=1e-4)  # train.py's own option: not added twice
    add_joint_arguments(parser)
    argv = ["--data", str(tmp_path / "d"), "--out", str(tmp_path / "joint.pt"), "--init", str(tmp_path / "det.pt"),
            "--clip-len", "3", "--window", "64x64", "--hidden", "8", "--enc-channels", "4", "--threads", "1"]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}"] + ([] if v is True else [str(v)])
    return parser.parse_args(argv)


def test_train_joint_command_writes_a_loadable_checkpoint_and_resumes(tmp_path):
    from drone_agent.perception.pipeline import JointPerception, Perception
    from drone_agent.training.joint import train_joint

    _tiny_dataset(tmp_path / "d")
    _tiny_detector_checkpoint(tmp_path / "det.pt")
    assert train_joint(_args(tmp_path, no_attention=True)) == 0
    out = tmp_path / "joint.pt"
    assert out.is_file() and (tmp_path / "joint_curve.png").is_file()
    history = torch.load(out, weights_only=True)["train"]["history"]
    assert len(history) == 1 and history[0]["boxes"] > 0
    perception = Perception.load(out, threads=1)
    assert isinstance(perception, JointPerception) and perception.activity.config.attention is False
    dets = perception(np.zeros((64, 96, 3), np.uint8))
    assert dets.primary_p is not None and dets.primary_p.shape[1] == 5
    ckpt = torch.load(out, weights_only=True)
    assert ckpt["model"] == "joint" and ckpt["meta"]["steps"] == 1 and ckpt["classes"]["secondary"][-1] == "none"
    assert train_joint(_args(tmp_path, no_attention=True, epochs=3, resume=True, frozen_frac=0.5)) == 0
    history = torch.load(out, weights_only=True)["train"]["history"]
    assert [h["frozen"] for h in history] == [0, 1, 0]  # frozen while step < 0.5 x 3 planned; step 1 ran before, unfrozen


def test_train_joint_needs_init(tmp_path):
    from drone_agent.training.joint import parse_wh, train_joint

    _tiny_dataset(tmp_path / "d")
    args = _args(tmp_path)
    args.init = None
    with pytest.raises(ConfigError):
        train_joint(args)
    args.init = str(tmp_path / "missing.pt")
    with pytest.raises(WeightsError):
        train_joint(args)
    assert parse_wh("384x288") == (384, 288) and parse_wh(64) == (64, 64) and parse_wh("32,64") == (32, 64)
    for bad in ("", "axb", "0x10"):
        with pytest.raises(ConfigError):
            parse_wh(bad)
