"""Joint training of POINet + ActivityNet (DESIGN §4): ``drone-agent train --stage joint``.

Per batch of clips (T consecutive frames each) and per frame t:

1. POINet runs on the frame (with gradients): the detection losses on S and R.
2. The boxes the action head sees at t, each belonging to a sequence with its own BNLSTM state:
   - ground-truth tracks with jitter (one shift / scale per sequence plus a little per frame),
     so the action head learns even where the detector misses;
   - the detector's own boxes (the box generator on this frame's maps), associated over the
     clip by a ``Tracker`` as at inference;
   - negatives: random background boxes drifting over the clip and ground-truth boxes shifted
     sideways by most of their width (partial people).
3. Every box is matched to the ground-truth box of highest IoU: IoU >= ``match_iou`` gives
   confidence target 1 and that box's actions, else confidence target 0 and no action loss.
4. L = det_weight * mean_t L_det + CE(primary) + lambda_w * CE(secondary) + conf_weight * BCE(conf),
   the action terms averaged over the matched boxes of all frames, the confidence over all boxes.

Gradients of the action and confidence losses flow through the crops into POINet. Adam, lr 1e-4,
betas (0.9, 0.999), eps 1e-8 (the paper's).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from common.errors import ConfigError, WeightsError
from drone_agent.inference import input_size
from drone_agent.perception.activity import ActivityConfig, ActivityNet, GlobalShift
from drone_agent.perception.bnlstm import TrackStates
from drone_agent.perception.box_ops import iou_matrix
from drone_agent.perception.pipeline import (
    DEFAULT_INPUT_WH,
    build_detector,
    checkpoint_dict,
    detector_part,
    file_sha256,
    load_state,
    read_checkpoint,
    split_state_dict,
)
from drone_agent.perception.poinet import POINet
from drone_agent.perception.postprocess import PostConfig, RefinerPost, RuntimeConfig, network_config
from drone_agent.perception.refine import second_look
from drone_agent.perception.tracking import Tracker, TrackerConfig
from drone_agent.training.clips import FrameTruth

log = logging.getLogger(__name__)

# det_loss_fn(poinet_output, boxes per image (input pixels)) -> scalar loss
DetLossFn = Callable[[dict, list[np.ndarray]], Tensor]
# box_fn(seg_prob (h, w), reg (2, h, w)) -> (boxes in map cells (N, 4), scores (N,))
BoxFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True, slots=True)
class JointLossConfig:
    lambda_w: float = 0.5        # weight of the secondary-action CE
    det_weight: float = 1.0
    conf_weight: float = 1.0
    match_iou: float = 0.5
    jitter_track: float = 0.08   # sigma of the per-sequence shift / log-scale, relative to the box size
    jitter_frame: float = 0.02   # sigma of the per-frame noise on top
    negatives: int = 4           # random background sequences per clip
    shifted: int = 2             # shifted ground-truth sequences per clip
    max_pred: int = 32           # detector boxes per image fed to the action head


class JointModel(nn.Module):
    """POINet and ActivityNet; state_dict keys "poinet.*" and "activity.*"."""

    def __init__(self, poinet: nn.Module, activity: ActivityNet):
        super().__init__()
        if activity.config.feat_channels != poinet.config.feat_channels or activity.config.stride != poinet.config.stride:
            raise ConfigError(
                f"expected ActivityNet feat_channels/stride {poinet.config.feat_channels}/{poinet.config.stride}, "
                f"got {activity.config.feat_channels}/{activity.config.stride}"
            )
        self.poinet, self.activity = poinet, activity


def _jitter(xyxy: np.ndarray, track_noise: np.ndarray, frame_noise: np.ndarray) -> np.ndarray:
    """Boxes (n, 4) moved by (dx, dy, dlogw, dlogh) * (w, h, 1, 1) of track + frame noise (n, 4)."""
    n = track_noise + frame_noise
    w, h = xyxy[:, 2] - xyxy[:, 0], xyxy[:, 3] - xyxy[:, 1]
    cx, cy = (xyxy[:, 0] + xyxy[:, 2]) / 2 + n[:, 0] * w, (xyxy[:, 1] + xyxy[:, 3]) / 2 + n[:, 1] * h
    w, h = w * np.exp(n[:, 2]), h * np.exp(n[:, 3])
    return np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1)


SEQUENCE_TRACKER = TrackerConfig(min_hits=1)  # the detector's box sequences: a track from its first box on


class ClipSequences:
    """The box sequences of one batch of clips, frame by frame (see the module docstring)."""

    def __init__(self, truth: list[tuple[FrameTruth, ...]], window_wh: tuple[int, int], cfg: JointLossConfig, rng: np.random.Generator,
                 tracker: TrackerConfig = SEQUENCE_TRACKER):
        self.truth, self.cfg, self.rng = truth, cfg, rng
        self.window_wh = window_wh
        self.trackers = [Tracker(tracker) for _ in truth]
        self.track_noise: dict[tuple, np.ndarray] = {}
        self.negatives = [self._draw_negatives(clip) for clip in truth]

    def _noise(self, key: tuple, sigma: float, shift: bool = False) -> np.ndarray:
        if key not in self.track_noise:
            v = np.clip(self.rng.normal(0.0, sigma, 4), -2 * sigma, 2 * sigma)
            if shift:  # sideways by 60-100 % of the width: IoU with the person well under 0.5
                v[0] = self.rng.choice([-1.0, 1.0]) * self.rng.uniform(0.6, 1.0)
            self.track_noise[key] = v
        return self.track_noise[key]

    def _draw_negatives(self, clip: tuple[FrameTruth, ...]) -> tuple[np.ndarray, np.ndarray]:
        """(boxes at t=0 (K, 4), velocity (K, 2) px per frame), sizes drawn from the clip's people."""
        k = self.cfg.negatives
        sizes = np.concatenate([f.xyxy[:, 2:] - f.xyxy[:, :2] for f in clip]) if clip else np.zeros((0, 2))
        sizes = sizes[(sizes > 1).all(1)]
        wh = sizes[self.rng.integers(len(sizes), size=k)] if len(sizes) else np.tile([16.0, 32.0], (k, 1))
        wh = wh * self.rng.uniform(0.7, 1.3, (k, 1))
        W, H = self.window_wh
        x0 = self.rng.uniform(0, np.maximum(W - wh[:, 0], 1))
        y0 = self.rng.uniform(0, np.maximum(H - wh[:, 1], 1))
        return np.stack([x0, y0, x0 + wh[:, 0], y0 + wh[:, 1]], 1), self.rng.normal(0.0, 1.0, (k, 2))

    def boxes_at(self, t: int, predicted: list[tuple[np.ndarray, np.ndarray]],
                 shifts: list[np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, list, list]:
        """(boxes (N, 4) window px, batch index (N,), sequence keys, keys that ended) at frame t.

        predicted: per clip (boxes (n, 4) window px, scores (n,)) of the detector at t; shifts:
        per clip the global image shift (dx, dy) since t - 1, which the trackers take out as at
        inference (None: no shift)."""
        cfg = self.cfg
        boxes, bidx, keys, ended = [], [], [], []

        def add(b: int, xyxy: np.ndarray, ks: list) -> None:
            if len(xyxy):
                boxes.append(np.asarray(xyxy, np.float64).reshape(-1, 4))
                bidx.extend([b] * len(xyxy))
                keys.extend(ks)

        for b, clip in enumerate(self.truth):
            gt = clip[t]
            ks = [("gt", b, int(tr)) for tr in gt.track]
            noise = np.array([self._noise(k, cfg.jitter_track) for k in ks]).reshape(-1, 4)
            add(b, _jitter(gt.xyxy, noise, self.rng.normal(0.0, cfg.jitter_frame, (len(ks), 4))), ks)
            sel = np.arange(len(gt.track))[: cfg.shifted]
            ks = [("shift", b, int(gt.track[i])) for i in sel]
            noise = np.array([self._noise(k, cfg.jitter_track, shift=True) for k in ks]).reshape(-1, 4)
            add(b, _jitter(gt.xyxy[sel], noise, np.zeros((len(ks), 4))), ks)
            neg0, vel = self.negatives[b]
            add(b, neg0 + np.concatenate([vel, vel], 1) * t, [("neg", b, k) for k in range(len(neg0))])
            pred_xyxy, pred_score = predicted[b]
            top = np.argsort(-pred_score, kind="stable")[: cfg.max_pred]
            upd = self.trackers[b].update(pred_xyxy[top], None if shifts is None else shifts[b])
            kept = ~upd.dropped  # boxes the runtime's tracker would not report carry no sequence either
            add(b, pred_xyxy[top][kept], [("det", b, int(k)) for k in upd.key[kept]])
            ended.extend(("det", b, int(k)) for k in upd.died)
        if not boxes:
            return np.zeros((0, 4)), np.zeros(0, np.int64), [], ended
        return np.concatenate(boxes), np.asarray(bidx, np.int64), keys, ended


def training_tracker(runtime: RuntimeConfig) -> TrackerConfig:
    """The tracker of the detector's box sequences in training: a track from its first box on, with the
    runtime's rule for which boxes start none (``duplicate_ios``)."""
    return replace(SEQUENCE_TRACKER, duplicate_ios=runtime.tracker.duplicate_ios)


def match_targets(xyxy: np.ndarray, bidx: np.ndarray, truth_t: list[FrameTruth],
                  match_iou: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per box: (confidence target (N,) float32, primary (N,) int64, secondary (N,) int64) from
    the ground-truth box of highest IoU in its clip frame; -1 = no action target."""
    n = len(xyxy)
    conf, pri, sec = np.zeros(n, np.float32), np.full(n, -1, np.int64), np.full(n, -1, np.int64)
    for b, gt in enumerate(truth_t):
        rows = np.flatnonzero(bidx == b)
        if len(rows) == 0 or len(gt.xyxy) == 0:
            continue
        iou = iou_matrix(xyxy[rows], gt.xyxy)
        best = iou.argmax(1)
        ok = iou[np.arange(len(rows)), best] >= match_iou
        conf[rows[ok]] = 1.0
        pri[rows[ok]] = gt.primary[best[ok]]
        sec[rows[ok]] = gt.secondary[best[ok]]
    return conf, pri, sec


def joint_loss(
    model: JointModel, images: Tensor, truth: list[tuple[FrameTruth, ...]], cfg: JointLossConfig,
    det_loss_fn: DetLossFn, box_fn: BoxFn, rng: np.random.Generator, freeze_detector: bool = False,
    tracker: TrackerConfig = SEQUENCE_TRACKER, refiner_post: RefinerPost = RefinerPost(),
) -> tuple[Tensor, dict[str, float]]:
    """The joint loss of a batch: images (B, T, 3, H, W), truth per clip and frame.

    freeze_detector: POINet runs without gradients and the detection loss is left out (the
    warm-up of the action head; ~3x cheaper per frame on a CPU)."""
    b_size, t_len = images.shape[:2]
    window_wh = (images.shape[-1], images.shape[-2])
    stride = model.poinet.config.stride
    seqs = ClipSequences(truth, window_wh, cfg, rng, tracker)
    states = TrackStates(model.activity.config.hidden)
    prev_box: dict[tuple, np.ndarray] = {}
    ego = model.activity.config.motion and model.activity.config.ego_motion
    shifts = [GlobalShift() for _ in range(b_size)]
    det_total = images.new_zeros(())
    sums = {"primary": images.new_zeros(()), "secondary": images.new_zeros(()), "conf": images.new_zeros(())}
    counts = {"primary": 0, "secondary": 0, "conf": 0}
    refiner = getattr(model.poinet, "box_refiner", None)
    for t in range(t_len):
        truth_t = [clip[t] for clip in truth]
        shift = [shifts[b](images[b, t].mean(0).numpy()) for b in range(b_size)]  # global image shift since t - 1
        if ego:  # move every stored previous box with the camera
            prev_box = {k: box + np.tile(shift[k[1]], 2) for k, box in prev_box.items()}
        x = images[:, t].contiguous(memory_format=torch.channels_last)  # NHWC: ~1.3x faster on CPU
        if freeze_detector:
            with torch.no_grad():
                out = model.poinet(x)
        else:
            out = model.poinet(x)
            det_total = det_total + det_loss_fn(out, [f.xyxy for f in truth_t])
        seg = torch.sigmoid(out["seg_logits"].detach())[:, 0].numpy()
        reg = out["reg"].detach().numpy()
        predicted = []
        for b in range(b_size):
            boxes_map, scores = box_fn(seg[b], reg[b])
            if refiner is not None:  # the boxes inference would give: the refiner's second look
                with torch.no_grad():
                    boxes_map, scores = second_look(refiner, refiner_post, out["features"][b : b + 1].detach(),
                                                    seg[b], x[b : b + 1], boxes_map, scores, stride)
            predicted.append((np.asarray(boxes_map, np.float64).reshape(-1, 4) * stride, np.asarray(scores).reshape(-1)))
        xyxy, bidx, keys, ended = seqs.boxes_at(t, predicted, shift)
        states.drop(ended)
        if not keys:
            continue
        prev = np.stack([prev_box.get(k, box) for k, box in zip(keys, xyxy)])
        prev_box.update(zip(keys, xyxy))
        box_t = torch.from_numpy(xyxy.astype(np.float32))
        z = model.activity.encode(out["features"], box_t, torch.from_numpy(bidx), torch.from_numpy(prev.astype(np.float32)))
        h, c, step = states.gather(keys, z)
        h, c, heads = model.activity.step(z, h, c, step)
        states.scatter(keys, h, c, step)
        conf_t, pri_t, sec_t = match_targets(xyxy, bidx, truth_t, cfg.match_iou)
        sums["conf"] = sums["conf"] + F.binary_cross_entropy_with_logits(heads["conf"], torch.from_numpy(conf_t), reduction="sum")
        counts["conf"] += len(keys)
        for name, target in (("primary", pri_t), ("secondary", sec_t)):
            rows = np.flatnonzero(target >= 0)
            if len(rows):
                idx = torch.from_numpy(rows)
                sums[name] = sums[name] + F.cross_entropy(heads[name][idx], torch.from_numpy(target[rows]), reduction="sum")
                counts[name] += len(rows)
    mean = {k: sums[k] / max(counts[k], 1) for k in sums}
    det = det_total / t_len
    action = mean["primary"] + cfg.lambda_w * mean["secondary"]
    total = cfg.det_weight * det + action + cfg.conf_weight * mean["conf"]
    values = {"loss": total, "det": det, "action": action, **mean}
    parts = {k: float(v.detach()) for k, v in values.items()}
    parts["boxes"] = counts["conf"]
    return total, parts


# --------------------------------------------------------------------------- checkpoint


def make_optimizer(model: JointModel, lr: float, activity_lr: float | None = None) -> torch.optim.Adam:
    groups = [
        {"params": list(model.poinet.parameters()), "lr": lr},
        {"params": list(model.activity.parameters()), "lr": lr if activity_lr is None else activity_lr},
    ]
    return torch.optim.Adam(groups, betas=(0.9, 0.999), eps=1e-8)


def joint_checkpoint(model: JointModel, detector_config: dict, post: PostConfig, meta: dict) -> dict:
    """The "joint" checkpoint: the detector's network config, ActivityNet's config and the post-processing."""
    config = {**detector_config, "activity": model.activity.config.to_dict(), "post": post.to_dict()}
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    return checkpoint_dict("joint", config, state, meta)


def save_loss_curve(history: list[dict], path, title: str = "Joint training (POINet + ActivityNet)") -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    steps = [h["step"] for h in history]
    for key in ("loss", "det", "action", "conf"):
        vals = np.array([h.get(key, 0.0) for h in history], np.float64)
        if not vals.any():  # e.g. "det" of the activity stage (POINet frozen)
            continue
        if len(vals) >= 20:  # running mean over 20 steps
            vals = np.convolve(vals, np.ones(20) / 20, mode="valid")
            ax.plot(steps[19:], vals, label=key)
        else:
            ax.plot(steps, vals, label=key)
    val = [(h["step"], h["val_loss"]) for h in history if "val_loss" in h]
    if val:
        ax.plot(*zip(*val), "o-", color="black", ms=3, label="validation loss")
    thawed = [h["step"] for h in history if not h.get("frozen", 0)]
    if thawed and any(h.get("frozen", 0) for h in history):
        ax.axvline(thawed[0], color="grey", ls="--", lw=1, label="detector unfrozen")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (running mean of 20 steps)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(str(path), dpi=100)




# --------------------------------------------------------------------------- the command


def _add(parser: argparse.ArgumentParser, *flags: str, **kw) -> None:
    """Add an option unless train.py's parser already has it."""
    if not any(f in parser._option_string_actions for f in flags):
        parser.add_argument(*flags, **kw)


def add_joint_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``--stage joint`` (those train.py already defines are left alone)."""
    _add(parser, "--clip-len", type=int, default=6, help="frames per training clip (T)")
    _add(parser, "--clip-step", type=int, default=3, help="joint: frames between clip starts")
    _add(parser, "--window", default="384x288", help="joint: training window WxH cut from the resized frames (multiples of 32)")
    _add(parser, "--no-attention", action="store_true", help="ActivityNet without the attention channel (ablation)")
    _add(parser, "--no-motion", action="store_true", help="do not feed the box motion to the BNLSTM")
    _add(parser, "--no-ego-motion", action="store_true",
         help="do not take the camera motion (global image shift) out of the box motion")
    _add(parser, "--expand", type=float, default=1.5, help="alpha_e, expansion of the square crop box")
    _add(parser, "--crop-size", type=int, default=8, help="M, crop grid size")
    _add(parser, "--hidden", type=int, default=64, help="BNLSTM hidden size")
    _add(parser, "--enc-channels", type=int, default=32, help="channels of the crop encoder")
    _add(parser, "--lambda-w", type=float, default=0.5, help="weight of the secondary-action CE")
    _add(parser, "--lr", type=float, default=1e-4, help="Adam learning rate (the paper's 1e-4)")
    _add(parser, "--activity-lr", type=float, default=None, help="learning rate of ActivityNet (default: --lr)")
    _add(parser, "--train-bn", action="store_true", help="joint: update POINet's BN statistics (default: frozen, weights trained)")
    _add(parser, "--frozen-frac", type=float, default=0.0,
         help="joint: first fraction of the run (of the time budget, else of the steps) with POINet frozen (action-head warm-up)")
    _add(parser, "--chunk", type=int, default=24, help="activity: frames per video chunk of box sequences (a new tracker / jitter each)")
    _add(parser, "--max-frames", type=int, default=None, help="activity: use at most the first N frames of each video")
    _add(parser, "--input-size", type=input_size, default=None, metavar="WxH",
         help="activity: network input size of the detector runs that fill the crop cache, stored in --out as the "
              "model's input (multiples of 32; default: --init's, else 960x544)")
    _add(parser, "--cache", default=None,
         help="activity: file of the crop cache (built and saved if missing, reused if built for the same detector / data / settings)")
    _add(parser, "--cache-seed", type=int, default=None,
         help="activity: seed of the cached box jitter and validation windows (default: --seed); "
              "runs that differ only in --seed can then share one cache")
    _add(parser, "--val-every", type=int, default=500,
         help="activity: steps between validation losses (with --val-data; the best step ships)")
    _add(parser, "--dropout", type=float, default=0.0, help="ActivityNet: dropout on the encoded crop in training")
    _add(parser, "--embed-dims", type=int, default=0, help="ActivityNet: Linear + ReLU bottleneck of the encoded crop to N dims (0: none)")
    _add(parser, "--weight-decay", type=float, default=0.0, help="activity: Adam weight decay of ActivityNet")
    _add(parser, "--max-clips", type=int, default=None, help="joint: use at most N training clips (evenly spaced)")
    _add(parser, "--seed", type=int, default=0)
    _add(parser, "--threads", type=int, default=2, help="torch CPU threads")
    _add(parser, "--save-every-min", type=float, default=5.0, help="joint: checkpoint / resume state interval")


def parse_wh(value) -> tuple[int, int]:
    """"WxH", "W,H", an int (square) or a pair -> (w, h); ConfigError otherwise."""
    if isinstance(value, (tuple, list)) and len(value) == 2:
        w, h = value
    elif isinstance(value, int):
        w = h = value
    else:
        text = str(value).lower().replace(",", "x")
        try:
            w, h = (int(v) for v in text.split("x")) if "x" in text else (int(text),) * 2
        except ValueError as exc:
            raise ConfigError(f"expected a size WxH, got {value!r}") from exc
    if w <= 0 or h <= 0:
        raise ConfigError(f"expected a positive size, got {value!r}")
    return int(w), int(h)


def _opt(args, name: str, default):
    v = getattr(args, name, None)
    return default if v is None else v


def poinet_det_loss(stride: int, seg_loss: str = "bce") -> DetLossFn:
    """The detector's losses (training/losses.py) on targets by training/targets.py."""
    from drone_agent.training.losses import poinet_loss
    from drone_agent.training.targets import encode_targets_weighted

    def det_loss(out: dict, boxes_per_image: list[np.ndarray]) -> Tensor:
        h, w = out["seg_logits"].shape[-2:]
        maps = [encode_targets_weighted(b, (h, w), stride) for b in boxes_per_image]
        seg = torch.from_numpy(np.stack([m[0] for m in maps]))[:, None]
        reg = torch.from_numpy(np.stack([m[1] for m in maps]))
        weight = torch.from_numpy(np.stack([m[2] for m in maps]))[:, None]
        return poinet_loss(out, seg, reg, seg_loss=seg_loss, weight=weight)["loss"]

    return det_loss


def _freeze_bn_stats(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()


def _build_model(args, init: dict) -> tuple[JointModel, dict]:
    cfg = init["config"]
    kind, det_state = detector_part(init, "--init")
    detector_config = {**{k: v for k, v in network_config(cfg).items() if k != "activity"}, "detector": kind}
    poinet = build_detector(kind, detector_config)
    load_state(poinet, det_state, "--init (detector)")
    if init["model"] == "joint":
        activity = ActivityNet(ActivityConfig.from_dict(cfg["activity"]))
        load_state(activity, split_state_dict(init["state_dict"], ("poinet", "activity"), "--init")["activity"],
                   "--init (activity)")
    else:
        activity = ActivityNet(ActivityConfig(
            feat_channels=poinet.config.feat_channels, stride=poinet.config.stride, crop_size=args.crop_size,
            alpha_e=args.expand, attention=not args.no_attention, motion=not args.no_motion,
            ego_motion=not args.no_ego_motion, hidden=args.hidden,
            enc_channels=args.enc_channels, max_steps=args.clip_len, dropout=float(getattr(args, "dropout", 0.0) or 0.0),
            embed_dims=int(getattr(args, "embed_dims", 0) or 0),
        ))
    return JointModel(poinet, activity), detector_config


def curve_png_path(out: Path) -> Path:
    return out.with_name(out.stem + "_curve.png")


def train_joint(args) -> int:
    """``drone-agent train --stage joint``: POINet + ActivityNet from a detector checkpoint.

    The checkpoint at --out carries a "train" entry (optimizer, loss history, position) for
    --resume, like the detector stage's; ``train.strip_training_state`` makes the shipped copy.
    """
    from tqdm import tqdm

    from drone_agent.data.okutama import DataSet
    from drone_agent.perception.boxes import generate_boxes
    from drone_agent.training.clips import ClipConfig, ClipDataset, collate_clips

    defaults = argparse.ArgumentParser(add_help=False)
    add_joint_arguments(defaults)
    for name, value in vars(defaults.parse_args([])).items():  # options the caller's parser lacks
        if not hasattr(args, name):
            setattr(args, name, value)
    torch.set_num_threads(int(_opt(args, "threads", 2)))
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    train_state = None
    if getattr(args, "resume", False):
        init, _ = read_checkpoint(out)
        if init["model"] != "joint" or "train" not in init:
            raise WeightsError(f"expected a joint checkpoint with training state at {out} to resume, got {init['model']!r}")
        train_state = init["train"]
        log.info("resuming %s at step %d (epoch %d)", out, len(train_state["history"]), train_state["epoch"])
    else:
        if not getattr(args, "init", None):
            raise ConfigError("expected --init DETECTOR.pt for --stage joint (or --resume), got none")
        init, _ = read_checkpoint(args.init)
        if init["model"] not in ("poinet", "joint"):
            raise WeightsError(f"expected a 'poinet' or 'joint' checkpoint for --init, got {init['model']!r}")
    model, detector_config = _build_model(args, init)
    if model.poinet.KIND != POINet.KIND:  # its losses and box generator are POINet's (S and R)
        raise ConfigError(f"expected a POINet detector for --stage joint, got {model.poinet.KIND!r} "
                          "(train ActivityNet on it with --stage activity)")
    input_wh = tuple(detector_config.get("input_wh", DEFAULT_INPUT_WH))
    window = parse_wh(_opt(args, "window", None) or _opt(args, "size", 384))
    clip_cfg = ClipConfig(length=model.activity.config.max_steps if train_state else args.clip_len, step=args.clip_step,
                          window_wh=window, input_wh=input_wh)
    data = DataSet.open(args.data, split="train")
    clips = ClipDataset(data, clip_cfg, seed=args.seed)
    if args.max_clips and len(clips.refs) > args.max_clips:
        pick = np.linspace(0, len(clips.refs) - 1, args.max_clips).round().astype(int)
        clips.refs = [clips.refs[i] for i in pick]
    if len(clips) == 0:
        raise ConfigError(f"expected training clips of {clip_cfg.length} frames in {args.data}, got none")
    batch = int(_opt(args, "batch", 4))
    epochs = float(_opt(args, "epochs", 1))
    if batch < 1 or epochs <= 0:
        raise ConfigError(f"expected --batch >= 1 and --epochs > 0, got {batch} and {epochs}")
    max_steps = getattr(args, "max_steps", None)
    budget_s = None if getattr(args, "time_budget_min", None) is None else 60.0 * args.time_budget_min
    loss_cfg = JointLossConfig(lambda_w=args.lambda_w)
    post = PostConfig.from_checkpoint_config(init["config"])  # --init's post-processing, kept as tuned
    box_fn = lambda s, r: generate_boxes(s, r, post.box)  # noqa: E731
    det_loss_fn = poinet_det_loss(model.poinet.config.stride, _opt(args, "seg_loss", "bce"))
    opt = make_optimizer(model, args.lr, args.activity_lr)
    history: list[dict] = []
    epoch, first_batch, prev_wall = 0, 0, 0.0
    if train_state is not None:
        opt.load_state_dict(train_state["optimizer"])
        history, epoch, first_batch = list(train_state["history"]), train_state["epoch"], train_state["batch"]
        prev_wall = train_state["wall_s"]
    batches_per_epoch = math.ceil(len(clips) / batch)
    total_steps = math.ceil(epochs * batches_per_epoch)
    if max_steps is not None:
        total_steps = min(total_steps, max_steps)
    log.info("joint: %d clips of %d frames (window %dx%d), %d batches/epoch, %d steps planned, budget %s min",
             len(clips), clip_cfg.length, *window, batches_per_epoch, total_steps,
             None if budget_s is None else budget_s / 60)
    meta = {
        "stage": "joint", "command": " ".join(["drone-agent"] + sys.argv[1:]),
        "init": init.get("meta", {}).get("init") if train_state else str(args.init),
        "init_sha8": init.get("meta", {}).get("init_sha8") if train_state else file_sha256(Path(args.init))[:8],
        "data": str(Path(args.data).resolve()), "clips": len(clips), "clip_len": clip_cfg.length, "window_wh": list(window),
        "batch": batch, "lr": args.lr, "activity_lr": args.activity_lr, "lambda_w": args.lambda_w,
        "train_bn": bool(args.train_bn), "frozen_frac": float(getattr(args, "frozen_frac", 0.0) or 0.0), "seed": args.seed,
        "threads": torch.get_num_threads(), "torch": str(torch.__version__),
    }
    tracker = training_tracker(post.runtime)
    t_start = time.time()
    last_save = t_start
    skipped = 0
    position = {"epoch": epoch, "batch": first_batch}

    def wall() -> float:
        return prev_wall + time.time() - t_start

    def in_frozen_phase() -> bool:
        frac = float(getattr(args, "frozen_frac", 0.0) or 0.0)
        if budget_s is not None:
            return wall() < frac * (prev_wall + budget_s)
        return len(history) < frac * total_steps

    def save(final: bool) -> None:
        m = {**meta, "steps": len(history), "epochs": round(len(history) / batches_per_epoch, 3), "wall_s": round(wall(), 1),
             "skipped_batches": skipped, "final_loss": history[-1]["loss"] if history else None,
             "saved_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        ckpt = joint_checkpoint(model, detector_config, post, m)
        ckpt["train"] = {"optimizer": opt.state_dict(), "history": history, "wall_s": wall(), **position}
        tmp = out.with_name(out.name + ".tmp")
        torch.save(ckpt, tmp)
        tmp.replace(out)
        if history:
            save_loss_curve(history, curve_png_path(out))
        log.info("saved %s at step %d%s", out, len(history), " (final)" if final else "")

    model.poinet.to(memory_format=torch.channels_last)
    model.train()
    if not args.train_bn:
        _freeze_bn_stats(model.poinet)
    stop = len(history) >= total_steps
    bar = tqdm(total=total_steps, initial=len(history), desc="train joint", unit="step",
               disable=bool(getattr(args, "no_progress", False)), mininterval=5.0)
    while not stop:
        clips.set_epoch(epoch)
        order = np.random.default_rng([args.seed, epoch]).permutation(len(clips))
        loader = torch.utils.data.DataLoader(
            clips, batch_size=batch, sampler=order[first_batch * batch :].tolist(), collate_fn=collate_clips,
            num_workers=int(_opt(args, "workers", 0)), worker_init_fn=_worker_init if _opt(args, "workers", 0) else None,
        )
        for k, (images, truth) in enumerate(loader, start=first_batch):
            rng = np.random.default_rng([args.seed, epoch, k])
            frozen = in_frozen_phase()
            loss, parts = joint_loss(model, images, truth, loss_cfg, det_loss_fn, box_fn, rng, freeze_detector=frozen, tracker=tracker,
                                     refiner_post=post.refiner)
            parts["frozen"] = int(frozen)
            position["batch"] = k + 1
            if not math.isfinite(parts["loss"]):
                skipped += 1
                log.warning("non-finite loss at epoch %d batch %d: skipped (%d so far)", epoch, k, skipped)
                continue
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            history.append({"step": len(history) + 1, "epoch": epoch, "wall_s": round(wall(), 1), **parts})
            bar.update(1)
            bar.set_postfix(loss=f"{parts['loss']:.3f}", det=f"{parts['det']:.3f}", act=f"{parts['action']:.3f}",
                            conf=f"{parts['conf']:.3f}")
            if len(history) % 25 == 0 and (getattr(args, "no_progress", False) or not sys.stderr.isatty()):
                recent = history[-25:]
                log.info("step %d/%d %s", len(history), total_steps, " ".join(
                    f"{key} {np.mean([h[key] for h in recent]):.4f}" for key in ("loss", "det", "primary", "secondary", "conf")))
            if len(history) >= total_steps or (budget_s is not None and time.time() - t_start >= budget_s):
                stop = True
                break
            if time.time() - last_save >= 60.0 * args.save_every_min:
                save(final=False)
                last_save = time.time()
        else:
            epoch, first_batch = epoch + 1, 0
            position.update(epoch=epoch, batch=0)
    bar.close()
    save(final=True)
    print(f"wrote {out} ({len(history)} steps, {wall():.0f} s)")
    return 0


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)
