"""`drone-agent train`: the detector stage (POINet or the dense baseline); `--stage joint` is
handed to ``drone_agent.training.joint.train_joint(args)``.

Adam (betas 0.9/0.999, eps 1e-8) at ``--lr`` (the paper's 1e-4 by default) with a linear
warm-up and a cosine decay over the planned steps or the time budget, whichever ends first.
Random crops (``--size``) of the frames with scale/flip/colour jitter; the network is fully
convolutional, so it runs on full frames afterwards. Checkpoints (CONTRACTS.md format, plus a
"train" entry with the optimizer, step, curve for ``--resume``) are written atomically every
``--save-every-min`` minutes and at the end, with a loss-curve PNG next to them
(``<out stem>_curve.png``).
"""

from __future__ import annotations

import argparse
import copy
import logging
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import Tensor, nn

from common.errors import ConfigError, DataSetError, WeightsError
from drone_agent.perception.backbone import load_imagenet_state_dict
from drone_agent.perception.boxes import BoxConfig
from drone_agent.perception.pipeline import (
    DEFAULT_INPUT_WH, Perception, build_detector, checkpoint_dict, file_sha256, load_state, read_checkpoint,
)
from drone_agent.perception.poinet import NECKS, POINetConfig
from drone_agent.training.augment import AugmentConfig, random_crop_boxes
from drone_agent.training.losses import poinet_loss
from drone_agent.training.targets import encode_targets

log = logging.getLogger(__name__)

MODELS = ("poinet", "dense-baseline")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="data set directory (Okutama-Action layout); its train split is used")
    p.add_argument("--out", required=True, help="checkpoint to write (W.pt)")
    p.add_argument("--stage", choices=("detector", "activity", "joint", "box-refiner"), default="detector",
                   help="detector: POINet alone; activity: ActivityNet on a frozen --init detector (fast warm-up); joint: both "
                        "together; box-refiner: POINet's box refiner on a frozen --init (poinet or joint) checkpoint")
    p.add_argument("--model", choices=MODELS, default="poinet", help="detector stage: POINet or the dense-proposal baseline")
    p.add_argument("--epochs", type=float, default=10.0, help="passes over the training frames (one random crop each)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--size", type=int, default=384, help="side of the square training crops (multiple of 32)")
    p.add_argument("--scale-range", type=float, nargs=2, default=(0.75, 1.35), metavar=("LO", "HI"),
                   help="detector stage: frames are rescaled by a factor drawn log-uniformly from [LO, HI] before cropping")
    p.add_argument("--width", type=float, default=0.5, help="MobileNetV2 width multiplier")
    p.add_argument("--stride", type=int, default=4, help="output stride of S and R")
    p.add_argument("--lr", type=float, default=1e-4, help="peak Adam learning rate (paper: 1e-4)")
    p.add_argument("--warmup-steps", type=int, default=100)
    p.add_argument("--min-lr-frac", type=float, default=0.05, help="final lr as a fraction of --lr (cosine decay)")
    p.add_argument("--time-budget-min", type=float, default=None, help="stop after this many minutes of this run")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many optimizer steps in total")
    p.add_argument("--resume", action="store_true", help="continue from --out (steps, optimizer, curve)")
    p.add_argument("--init", default=None, help="start from the weights of this checkpoint (same config)")
    p.add_argument("--backbone-weights", default=None, help="torchvision mobilenet_v2 ImageNet state dict (local file)")
    p.add_argument("--threads", type=int, default=2, help="torch threads of the training process")
    p.add_argument("--workers", type=int, default=1, help="data loader worker processes (0 = in process)")
    p.add_argument("--device", default="cpu",
                   help="detector and box-refiner stages: torch device the network trains on (cpu, cuda, cuda:1, ...; "
                        "needs a CUDA build of torch); the box-refiner stage cuts its examples on the CPU either way")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ema", type=float, default=0.0,
                   help="detector stage: decay of an exponential moving average of the weights, which is what the "
                        "checkpoint holds and validation scores (0 = off; e.g. 0.999)")
    p.add_argument("--refiner-score", action="store_true",
                   help="box-refiner stage: also train the refiner's score head (predicted IoU), which then ranks the boxes")
    p.add_argument("--refiner-hidden", type=int, default=128, help="box-refiner stage: width of the refiner's MLPs")
    p.add_argument("--refiner-image-crop", type=int, default=16, choices=(8, 16, 32, 64),
                   help="box-refiner stage: side of the refiner's image crops")
    p.add_argument("--refiner-split", type=float, default=0.0,
                   help="box-refiner stage: also propose the two halves of every box at least this elongated "
                        "(long / short side), in training and at inference; 0 = off")
    p.add_argument("--refiner-hypotheses", type=int, default=1, choices=(1, 2),
                   help="box-refiner stage: boxes the refiner predicts from each box; 2 lets a box around two touching "
                        "people return both (trained with the pairing of lower cost, as CrowdDet's EMD loss)")
    p.add_argument("--refiner-set-nms", action="store_true",
                   help="box-refiner stage: the boxes the refiner predicts from one box do not suppress each other "
                        "in its NMS (set NMS; with --refiner-hypotheses 2)")
    p.add_argument("--refiner-nms-iou", type=float, default=0.5,
                   help="box-refiner stage, with --refiner-score: IoU of the NMS after the refiner, written to the "
                        "checkpoint (refiner_nms_iou; 1 = none; 0.5 in every shipped file)")
    p.add_argument("--refiner-score-weight", type=float, default=1.0,
                   help="box-refiner stage, with --refiner-score: a in score = box score^(1 - a) x predicted IoU^a "
                        "(refiner_score_weight)")
    p.add_argument("--refiner-continue", action="store_true",
                   help="box-refiner stage: go on training --init's refiner (with its settings: the other --refiner-* "
                        "options are ignored) instead of a new one, e.g. on scenes it has not seen")
    p.add_argument("--decoder", choices=("corners", "moments", "both"), default=None,
                   help="box-refiner stage: the box generator's decoder for the training proposals (default: --init's; "
                        "the written checkpoint keeps --init's box settings)")
    p.add_argument("--reg-weight", type=float, default=2.0, help="weight of the R loss")
    p.add_argument("--giou-weight", type=float, default=0.0,
                   help="dense baseline: weight of a GIoU loss on its boxes, beside the L1 on log ltrb (0 = off)")
    p.add_argument("--seg-loss", choices=("focal", "bce"), default="bce", help="loss of S (plus dice); also the joint stage's")
    p.add_argument("--neck", choices=NECKS, default="concat", help="POINet neck: plain concatenation (shipped) or a top-down pass first (fpn)")
    p.add_argument("--val-data", default=None, help="data set for a quick det AP50 at each save (its test split)")
    p.add_argument("--val-frames", type=int, default=20, help="frames per validation video")
    p.add_argument("--save-every-min", type=float, default=5.0)
    p.add_argument("--log-every", type=int, default=25, help="steps between curve points / log lines")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    try:  # the joint stage's own options (its module adds only those not defined above)
        from drone_agent.training.joint import add_joint_arguments
    except ModuleNotFoundError as exc:
        if exc.name != "drone_agent.training.joint":
            raise
    else:
        add_joint_arguments(p)


# --------------------------------------------------------------------------- the two models


@dataclass(frozen=True)
class Task:
    """What differs between the detector models: config, target encoding, loss."""

    kind: str
    config: dict
    encode: Callable[[np.ndarray, tuple[int, int], int], dict[str, np.ndarray]]
    loss: Callable[[dict[str, Tensor], dict[str, Tensor]], dict[str, Tensor]]


def poinet_encode(boxes_px: np.ndarray, map_hw: tuple[int, int], stride: int) -> dict[str, np.ndarray]:
    seg, reg = encode_targets(boxes_px, map_hw, stride)
    return {"seg": seg[None], "reg": reg}


def make_task(args) -> Task:
    if args.model == "poinet":
        cfg = POINetConfig(width=args.width, stride=args.stride, neck=args.neck)
        config = {**cfg.to_dict(), "input_wh": list(DEFAULT_INPUT_WH), "box": BoxConfig().to_dict()}
        rw, sl = args.reg_weight, args.seg_loss
        return Task("poinet", config, poinet_encode, lambda out, t: poinet_loss(out, t["seg"], t["reg"], rw, sl))
    from drone_agent.perception.dense import DenseBaselineConfig
    from drone_agent.training.baseline import dense_encode, dense_loss

    cfg = DenseBaselineConfig(width=args.width, stride=args.stride, neck=args.neck)
    config = {**cfg.to_dict(), "input_wh": list(DEFAULT_INPUT_WH), "box": BoxConfig().to_dict()}
    gw = args.giou_weight
    return Task("dense-baseline", config, dense_encode, lambda out, t: dense_loss(out, t, gw))


# --------------------------------------------------------------------------- data


def parse_scale_range(values) -> tuple[float, float]:
    lo, hi = (float(v) for v in values)
    if not 0.0 < lo <= hi:
        raise ConfigError(f"expected a scale range 0 < LO <= HI, got {lo}, {hi}")
    return lo, hi


def training_samples(root: str | Path, split: str = "train") -> tuple[list[str], list[np.ndarray], dict]:
    """(frame paths, visible boxes per frame (N, 4) in frame pixels, data meta) of a data set."""
    from drone_agent.data.okutama import DataSet

    ds = DataSet.open(root, split=split)
    paths, boxes = [], []
    for video in ds.videos:
        for f, path in enumerate(video.frame_paths):
            b = [lb.xyxy for lb in video.labels.get(f, ()) if not lb.lost]
            paths.append(str(path))
            boxes.append(np.asarray(b, np.float32).reshape(-1, 4))
    if not paths:
        raise DataSetError(f"expected frames in the {split} split of {root}, got none")
    man = ds.manifest or {}
    meta = {
        "path": str(Path(root).resolve()), "split": split, "videos": len(ds.videos), "frames": len(paths),
        "people": int(sum(len(b) for b in boxes)),
        **{k: man[k] for k in ("generator", "version", "seed", "parameters") if k in man},
    }
    return paths, boxes, meta


class CropDataset(torch.utils.data.Dataset):
    """One augmented crop of frame i and its encoded targets; seeded per (seed, epoch, i)."""

    def __init__(self, paths, boxes, task: Task, aug: AugmentConfig, stride: int, seed: int):
        self.paths, self.boxes, self.task, self.aug, self.stride, self.seed = paths, boxes, task, aug, stride, seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i: int):
        import cv2

        rng = np.random.default_rng((self.seed, self.epoch, i))
        img = cv2.imread(self.paths[i], cv2.IMREAD_COLOR)
        if img is None:
            raise DataSetError(f"expected a readable image at {self.paths[i]}, got none")
        crop, boxes = random_crop_boxes(img, self.boxes[i], rng, self.aug)
        cw, ch = self.aug.crop_wh
        targets = self.task.encode(boxes, (ch // self.stride, cw // self.stride), self.stride)
        x = torch.from_numpy(np.ascontiguousarray(crop[:, :, ::-1])).permute(2, 0, 1).float().div_(255.0)
        return x, {k: torch.from_numpy(v) for k, v in targets.items()}


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)


# --------------------------------------------------------------------------- schedule, curve, checkpoint


class WeightAverage:
    """An exponential moving average of a model's weights: what a short run ships, as it is less
    noisy than the last step's weights. The decay ramps up as (1 + step) / (10 + step) so the
    early average does not hold the random init for long. BN statistics are averaged too, but
    they must be recomputed for the averaged weights before use (``recalibrate_bn``)."""

    def __init__(self, model: nn.Module, decay: float):
        self.decay = decay
        self.model = copy.deepcopy(model).requires_grad_(False)
        # (average, current) tensor pairs, bound once: loading and BN resets work in place
        self._pairs = list(zip(self.model.state_dict().values(), model.state_dict().values()))

    @torch.no_grad()
    def update(self, step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))
        for avg, cur in self._pairs:
            if avg.dtype.is_floating_point:
                avg.mul_(d).add_(cur, alpha=1 - d)
            else:
                avg.copy_(cur)


BN_CALIBRATION_BATCHES = 100  # batches of training crops that set an averaged model's BN statistics


def calibration_batches(dataset: "CropDataset", n_batches: int, batch: int, seed: int):
    """``n_batches`` input batches of random training crops (the same ones for the same seed and epoch)."""
    rng = np.random.default_rng((seed, 7919))
    for _ in range(n_batches):
        yield torch.stack([dataset[int(i)][0] for i in rng.integers(0, len(dataset), batch)])


@torch.no_grad()
def recalibrate_bn(model: nn.Module, batches) -> None:
    """Recompute every BatchNorm's running statistics as the plain average over ``batches`` in
    training mode. An average of weights does not fit the average of the BN statistics (early in
    a run the two differ enough to halve S), so an averaged model needs its own."""
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    momenta = [m.momentum for m in bns]
    was_training = model.training
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    model.train()
    device = next(model.parameters()).device
    for x in batches:
        model(x.to(device).contiguous(memory_format=torch.channels_last))
    for m, momentum in zip(bns, momenta):
        m.momentum = momentum
    model.train(was_training)


def lr_at(progress: float, step: int, base_lr: float, warmup_steps: int, min_frac: float) -> float:
    """Linear warm-up from 0.1 x base over warmup_steps, then cosine to min_frac x base at progress 1."""
    if step < warmup_steps:
        return base_lr * (0.1 + 0.9 * step / max(warmup_steps, 1))
    p = min(max(progress, 0.0), 1.0)
    return base_lr * (min_frac + (1 - min_frac) * 0.5 * (1 + math.cos(math.pi * p)))


def curve_png_path(out: Path) -> Path:
    return out.with_name(out.stem + "_curve.png")


def plot_curve(curve: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not curve:
        return
    steps = [c["step"] for c in curve]
    keys = [k for k in ("loss", "seg", "dice", "reg", "ctr", "ltrb") if k in curve[0]]
    fig, ax = plt.subplots(1, 2 if any("val_ap50" in c for c in curve) else 1, figsize=(10, 4), squeeze=False)
    for k in keys:
        ax[0][0].plot(steps, [c[k] for c in curve], label=k)
    ax[0][0].set_yscale("log")
    ax[0][0].set_xlabel("step")
    ax[0][0].set_title(title)
    ax[0][0].legend()
    if ax.shape[1] > 1:
        pts = [(c["step"], c["val_ap50"]) for c in curve if "val_ap50" in c]
        ax[0][1].plot([p[0] for p in pts], [p[1] for p in pts], "o-")
        ax[0][1].set_xlabel("step")
        ax[0][1].set_title("validation det AP50")
        ax[0][1].set_ylim(0, 1)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def save_checkpoint(path: Path, task: Task, model: nn.Module, meta: dict, train_state: dict | None) -> None:
    ckpt = checkpoint_dict(task.kind, task.config, {k: v.cpu() for k, v in model.state_dict().items()}, meta)
    if train_state is not None:
        ckpt["train"] = train_state
    tmp = path.with_name(path.name + ".tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, path)


def strip_training_state(src: str | Path, dst: str | Path) -> None:
    """Copy a checkpoint without its optimizer / resume state (what ships)."""
    ckpt, _ = read_checkpoint(src)
    ckpt.pop("train", None)
    torch.save(ckpt, dst)


def quick_validation(model: nn.Module, task: Task, val_data: str, frames: int) -> dict:
    """det AP50 (overall and by height band) on the first ``frames`` frames of each test video."""
    from drone_agent.data.okutama import DataSet
    from drone_agent.training.evaluate import MIN_TIMED_FRAMES, WARMUP_FRAMES, evaluate_model

    ds = DataSet.open(val_data, split="test")
    frames = max(frames, -(-(WARMUP_FRAMES + MIN_TIMED_FRAMES) // max(len(ds.videos), 1)))
    net = copy.deepcopy(model).cpu().eval()  # Perception runs on the CPU, as on the drone
    threads = torch.get_num_threads()
    perception = Perception(net, task.kind, f"{task.kind}-training", BoxConfig.from_dict(task.config.get("box")),
                            tuple(task.config["input_wh"]), threads=threads)
    res = evaluate_model(ds, perception, split="test", max_frames=frames, progress=False)
    torch.set_num_threads(threads)
    return {k: res.get(k) for k in ("det_ap50", "det_ap50_small", "det_ap50_medium", "det_ap50_large", "ms_mean")}


def training_device(name: str, stage: str) -> torch.device:
    """The torch device of --device for ``stage``; ConfigError if it is not one this machine has."""
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError) as exc:
        raise ConfigError(f"expected --device cpu, cuda or cuda:N, got {name!r}") from exc
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"expected --device cpu, cuda or cuda:N, got {name!r}")
    if device.type == "cuda":
        if stage not in ("detector", "box-refiner"):
            raise ConfigError(f"expected --device cpu for --stage {stage} (only the detector and box-refiner stages "
                              f"train on a GPU), got {name!r}")
        if not torch.cuda.is_available():
            raise ConfigError(f"expected a CUDA device for --device {name}, got none: this torch build "
                              f"({torch.__version__}) or machine has no CUDA (see the README for a CUDA build)")
        if (device.index or 0) >= torch.cuda.device_count():
            raise ConfigError(f"expected --device {name} among the {torch.cuda.device_count()} CUDA devices, got none")
    return device


# --------------------------------------------------------------------------- main


def main(args) -> int:
    # Subnormal floats (below 1.2e-38) make CPU arithmetic many times slower, and training drifts into them:
    # in session 12 the box refiner's steps slowed 2-4x after about 1,500 steps. Flushed to zero, the same run
    # kept its speed and its losses came out the same to 4 decimals (model card, "Session 12").
    torch.set_flush_denormal(True)
    args.device = training_device(args.device, args.stage)  # resolved (or refused) once, before any data is read
    if args.stage == "joint":
        from drone_agent.training.joint import train_joint

        return int(train_joint(args) or 0)
    if args.stage == "box-refiner":
        from drone_agent.training.box_refiner import train_box_refiner

        return train_box_refiner(args)
    if args.stage == "activity":
        from drone_agent.training.activity_stage import train_activity

        return int(train_activity(args) or 0)
    return train_detector(args)


def train_detector(args) -> int:
    if args.size % 32 or args.size < 64:
        raise ConfigError(f"expected --size a multiple of 32 and >= 64, got {args.size}")
    if args.batch < 1 or args.epochs <= 0:
        raise ConfigError(f"expected --batch >= 1 and --epochs > 0, got {args.batch} and {args.epochs}")
    if not 0.0 <= args.ema < 1.0:
        raise ConfigError(f"expected --ema in [0, 1), got {args.ema}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    device = args.device  # a torch.device: main resolved --device
    task = make_task(args)
    model = build_detector(task.kind, task.config)
    train_state: dict = {"step": 0, "epoch": 0, "curve": [], "wall_s": 0.0, "progress": 0.0}
    optimizer_state = None  # resumed Adam moments, loaded once the model is on its device
    init_meta = None  # the checkpoint this run started from (--init): its training time adds to this run's
    if args.resume:
        if not out.is_file():
            raise WeightsError(f"expected a checkpoint to resume at {out}, got none")
        ckpt, _ = read_checkpoint(out)
        if ckpt["model"] != task.kind or "train" not in ckpt:
            raise WeightsError(f"expected a {task.kind} checkpoint with training state at {out}, got {ckpt['model']}")
        task = Task(task.kind, ckpt["config"], task.encode, task.loss)
        model = build_detector(task.kind, task.config)
        load_state(model, ckpt["train"].get("raw_state_dict", ckpt["state_dict"]), str(out))
        init_meta = ckpt.get("meta", {}).get("init")
        optimizer_state = ckpt["train"]["optimizer"]
        train_state = {k: ckpt["train"][k] for k in ("step", "epoch", "curve", "wall_s", "progress")}
        log.info("resuming %s at step %d (epoch %d)", out, train_state["step"], train_state["epoch"])
    elif args.init:
        ckpt, path = read_checkpoint(args.init)
        # a shipped poinet.pt carries its box refiner too: this stage trains the network only, so the
        # refiner's weights are left out (train one again on the new network with --stage box-refiner)
        state = {k: v for k, v in ckpt["state_dict"].items() if not k.startswith("box_refiner.")}
        if len(state) < len(ckpt["state_dict"]):
            log.info("--init %s: its box refiner is not trained by this stage and is left out", path)
        load_state(model, state, str(path))
        init_meta = {"path": str(path), "sha256": file_sha256(path), **{k: ckpt.get("meta", {}).get(k) for k in ("steps", "wall_s")}}
    if args.backbone_weights and not args.resume:
        load_imagenet_state_dict(model.backbone, args.backbone_weights)
        log.info("backbone initialised from %s", args.backbone_weights)

    model.to(device, memory_format=torch.channels_last)  # NHWC: about 1.3x faster steps on CPU
    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr, betas=(0.9, 0.999), eps=1e-8)
    if optimizer_state is not None:
        optimizer.load_state_dict(optimizer_state)  # its moments go to the parameters' device
    averaged = WeightAverage(model, args.ema) if args.ema > 0 else None
    if averaged is not None and args.resume:
        load_state(averaged.model, ckpt["state_dict"], str(out))
    net_out = averaged.model if averaged is not None else model  # what is validated and saved

    paths, boxes, data_meta = training_samples(args.data)
    aug = AugmentConfig(crop_wh=(args.size, args.size), scale_range=parse_scale_range(args.scale_range))
    stride = int(task.config["stride"])
    dataset = CropDataset(paths, boxes, task, aug, stride, args.seed)
    steps_per_epoch = max(1, len(dataset) // args.batch)
    total_steps = int(math.ceil(args.epochs * steps_per_epoch))
    if args.max_steps is not None:
        total_steps = min(total_steps, args.max_steps)
    log.info("%s: %d frames (%d videos, %d people), %d steps/epoch, %d steps planned",
             task.kind, len(paths), data_meta["videos"], data_meta["people"], steps_per_epoch, total_steps)

    budget_s = None if args.time_budget_min is None else 60.0 * args.time_budget_min
    prev_wall = float(train_state["wall_s"])
    t_start = time.time()
    last_save = t_start
    step = int(train_state["step"])
    curve: list = list(train_state["curve"])
    smoothed: dict[str, float] = {}  # running means of the losses, for the log and the curve

    def progress_now() -> float:
        p = step / max(total_steps, 1)
        if budget_s is not None:
            p = max(p, (prev_wall + time.time() - t_start) / (prev_wall + budget_s))
        return p

    def meta_now() -> dict:
        wall = prev_wall + time.time() - t_start
        return {
            "stage": "detector", "data": data_meta, "command": " ".join(["drone-agent"] + sys.argv[1:]),
            "steps": step, "epochs": round(step / steps_per_epoch, 3), "batch": args.batch, "crop": args.size,
            "lr": args.lr, "warmup_steps": args.warmup_steps, "seg_loss": args.seg_loss, "wall_s": round(wall, 3),
            "ema": args.ema, "bn_calibration_batches": BN_CALIBRATION_BATCHES if args.ema > 0 else 0,
            "scale_range": list(aug.scale_range), "init": init_meta,
            "threads": args.threads, "device": str(device), "torch": str(torch.__version__), "seed": args.seed,
            "saved_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }

    def save(final: bool) -> None:
        nonlocal last_save
        point = curve[-1] if curve else None
        if averaged is not None:
            recalibrate_bn(averaged.model, calibration_batches(dataset, BN_CALIBRATION_BATCHES, args.batch, args.seed))
        if args.val_data and point is not None:
            val = quick_validation(net_out, task, args.val_data, args.val_frames)
            point["val_ap50"] = val["det_ap50"]
            log.info("step %d validation %s", step, val)
            model.train()
        state = {"optimizer": optimizer.state_dict(), "step": step, "epoch": epoch, "curve": curve,
                 "wall_s": prev_wall + time.time() - t_start, "progress": progress_now()}
        if averaged is not None:
            state["raw_state_dict"] = {k: v.cpu() for k, v in model.state_dict().items()}
        save_checkpoint(out, task, net_out, meta_now(), state)
        plot_curve(curve, curve_png_path(out), f"{task.kind} w{task.config.get('width')} ({'final' if final else 'running'})")
        last_save = time.time()
        log.info("saved %s at step %d", out, step)

    from tqdm import tqdm

    model.train()
    epoch = int(train_state["epoch"])
    bar = tqdm(total=total_steps, initial=step, desc=f"train {task.kind}", unit="step",
               disable=args.no_progress, mininterval=5.0)
    stop = step >= total_steps
    while not stop:
        dataset.epoch = epoch
        gen = torch.Generator().manual_seed(args.seed * 1000 + epoch)
        loader = torch.utils.data.DataLoader(
            dataset, batch_size=args.batch, shuffle=True, generator=gen, drop_last=True,
            num_workers=args.workers, worker_init_fn=_worker_init if args.workers else None,
            prefetch_factor=4 if args.workers else None, pin_memory=device.type == "cuda",
        )
        for x, targets in loader:
            x, targets = x.to(device, non_blocking=True), {k: v.to(device, non_blocking=True) for k, v in targets.items()}
            lr = lr_at(progress_now(), step, args.lr, args.warmup_steps, args.min_lr_frac)
            for g in optimizer.param_groups:
                g["lr"] = lr
            losses = task.loss(model(x.contiguous(memory_format=torch.channels_last)), targets)
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            optimizer.step()
            step += 1
            if averaged is not None:
                averaged.update(step)
            for k, v in losses.items():
                v = float(v.detach())
                smoothed[k] = v if k not in smoothed else 0.9 * smoothed[k] + 0.1 * v
            bar.update(1)
            if step % args.log_every == 0:
                curve.append({"step": step, "epoch": round(step / steps_per_epoch, 3), "lr": lr,
                              "wall_s": round(prev_wall + time.time() - t_start, 1), **{k: round(v, 5) for k, v in smoothed.items()}})
                bar.set_postfix({k: f"{v:.3f}" for k, v in smoothed.items()})
                if args.no_progress or not sys.stderr.isatty():
                    log.info("step %d/%d lr %.2e %s", step, total_steps, lr, " ".join(f"{k} {v:.4f}" for k, v in smoothed.items()))
            out_of_time = budget_s is not None and time.time() - t_start >= budget_s
            if step >= total_steps or out_of_time:
                stop = True
                break
            if time.time() - last_save >= 60.0 * args.save_every_min:
                save(final=False)
        else:
            epoch += 1
    bar.close()
    if not curve or curve[-1]["step"] != step:
        curve.append({"step": step, "epoch": round(step / steps_per_epoch, 3),
                      "wall_s": round(prev_wall + time.time() - t_start, 1), **{k: round(v, 5) for k, v in smoothed.items()}})
    save(final=True)
    print(f"wrote {out} ({step} steps, {step / steps_per_epoch:.2f} epochs, {prev_wall + time.time() - t_start:.0f} s)")
    return 0
