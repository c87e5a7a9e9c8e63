"""ActivityNet pre-training on a frozen POINet: ``drone-agent train --stage activity``.

The joint stage runs POINet, with gradients, on every frame of every clip: on this project's
2-core CPU that is about 2 s per step of 3 clips, so in an hour the action head sees a few
thousand short clips and its loss stays near the class prior. This stage runs the frozen
detector once per training frame instead, at the inference input size, and keeps what
ActivityNet's encoder would receive for each box (``ActivityNet.crop``: the M x M crop of F_t
plus the attention channel) with the box, its previous box moved by the camera's image shift,
and its targets. The box sequences are the joint stage's (``joint.ClipSequences``): jittered
ground-truth tracks, shifted ground-truth boxes, drifting background boxes and the detector's
own boxes tracked as at inference (with the duplicate rule of --init's runtime, if it
has one), cut into chunks of ``--chunk`` frames per video. Training then draws windows of
``--clip-len`` consecutive observations of a sequence, ``--batch`` at a time, and runs encoder +
BNLSTM + heads with the joint loss's action and confidence terms.

The output is a joint checkpoint (POINet unchanged); ``--stage joint --init`` it to fine-tune
everything together, gradients through the detector as the paper does.
"""

from __future__ import annotations

import copy
import logging
import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from common.errors import ConfigError
from drone_agent.perception.activity import ActivityNet, GlobalShift
from drone_agent.perception.pipeline import DEFAULT_INPUT_WH, Perception, file_sha256, network_size, read_checkpoint
from drone_agent.perception.postprocess import PostConfig
from drone_agent.perception.tiling import check_input_wh
from drone_agent.perception.tracking import TrackerConfig
from drone_agent.training.clips import FrameTruth
from drone_agent.training.joint import (
    SEQUENCE_TRACKER,
    ClipSequences,
    JointLossConfig,
    JointModel,
    _build_model,
    _opt,
    joint_checkpoint,
    match_targets,
    save_loss_curve,
    training_tracker,
)

log = logging.getLogger(__name__)

VAL_WINDOWS = 4096  # fixed validation windows (one draw per run)


@dataclass(frozen=True)
class ActivityCache:
    """Flat observations of box sequences, ordered by sequence then time."""

    crops: Tensor      # (N, C + 1, M, M) float16: ActivityNet.crop with the attention channel (last)
    xyxy: Tensor       # (N, 4) float32, input pixels
    prev: Tensor       # (N, 4) float32: the sequence's previous box moved by the image shift (= xyxy at its start)
    conf: Tensor       # (N,) float32 confidence target
    primary: Tensor    # (N,) int64, -1 = no target
    secondary: Tensor  # (N,) int64, -1 = no target
    seq_start: np.ndarray  # (S,) first observation of each sequence
    seq_len: np.ndarray    # (S,)

    def __len__(self) -> int:
        return len(self.xyxy)


def _frame_truth(labels, scale_xy: tuple[float, float]) -> FrameTruth:
    vis = [lb for lb in labels if not lb.lost]
    if not vis:
        return FrameTruth.empty()
    sx, sy = scale_xy
    xyxy = np.asarray([lb.xyxy for lb in vis], np.float32).reshape(-1, 4) * np.array([sx, sy, sx, sy], np.float32)
    return FrameTruth(
        xyxy, np.asarray([lb.track_id for lb in vis], np.int64),
        np.asarray([-1 if lb.primary is None else lb.primary for lb in vis], np.int64),
        np.asarray([lb.secondary for lb in vis], np.int64),
    )


def build_cache(model: JointModel, post: PostConfig, input_wh, dataset, chunk: int, loss_cfg: JointLossConfig,
                seed: int = 0, threads: int = 2, max_frames: int | None = None, progress: bool = True,
                tracker: TrackerConfig = SEQUENCE_TRACKER) -> ActivityCache:
    """Run the frozen detector over every frame of ``dataset`` (in order, per video) and keep the
    encoder inputs of the joint stage's box sequences (chunks of ``chunk`` frames; the detector's
    boxes tracked by ``tracker``)."""
    from tqdm import tqdm

    from drone_agent.data.okutama import read_frame

    if chunk < 2:
        raise ConfigError(f"expected --chunk >= 2 frames, got {chunk}")
    det = Perception(copy.deepcopy(model.poinet), model.poinet.KIND, "cache", post, input_wh, threads)
    cropper = ActivityNet(replace(model.activity.config, attention=True))  # only its crop(): weights unused
    stride = det.stride
    ego = model.activity.config.motion and model.activity.config.ego_motion
    obs: dict[tuple, list] = {}  # sequence key -> [(crop, xyxy, prev, conf, pri, sec), ...]
    videos = list(dataset.videos)
    counts = [len(v.frame_paths) if max_frames is None else min(max_frames, len(v.frame_paths)) for v in videos]
    with tqdm(total=sum(counts), desc="activity cache", unit="frame", disable=not progress, mininterval=5.0) as bar:
        for v, (video, n) in enumerate(zip(videos, counts)):
            shift = GlobalShift()
            for c0 in range(0, n, chunk):
                frames = list(range(c0, min(n, c0 + chunk)))
                images = [read_frame(video.frame_paths[f]) for f in frames]
                (rw, rh), _ = network_size((images[0].shape[1], images[0].shape[0]), det.input_wh)
                scales = [(rw / img.shape[1], rh / img.shape[0]) for img in images]
                truth = [_frame_truth(video.labels.get(f, ()), sc) for f, sc in zip(frames, scales)]
                seqs = ClipSequences([tuple(truth)], (rw, rh), loss_cfg, np.random.default_rng([seed, v, c0]), tracker)
                prev_box: dict[tuple, np.ndarray] = {}
                for t, img in enumerate(images):
                    move = np.tile(shift(img) * np.asarray(scales[t]), 2)
                    if ego:
                        prev_box = {k: b + move for k, b in prev_box.items()}
                    raw = det.detect_raw(img)
                    pred = (np.asarray(raw.boxes_map, np.float64).reshape(-1, 4) * stride, np.asarray(raw.scores).reshape(-1))
                    xyxy, bidx, keys, _ = seqs.boxes_at(t, [pred], [move[:2]])
                    bar.update(1)
                    if not keys:
                        continue
                    prev = np.stack([prev_box.get(k, b) for k, b in zip(keys, xyxy)])
                    prev_box.update(zip(keys, xyxy))
                    box_t = torch.from_numpy(xyxy.astype(np.float32))
                    with torch.inference_mode():
                        crops = cropper.crop(raw.features, box_t, torch.from_numpy(bidx)).half()
                    conf, pri, sec = match_targets(xyxy, bidx, [truth[t]], loss_cfg.match_iou)
                    for i, k in enumerate(keys):
                        obs.setdefault((v, c0, k), []).append((crops[i], xyxy[i], prev[i], conf[i], pri[i], sec[i]))
    if not obs:
        raise ConfigError("expected boxes to train ActivityNet on, got none (no people and no detections)")
    seqs_list = list(obs.values())
    rows = [o for s in seqs_list for o in s]
    lens = np.array([len(s) for s in seqs_list], np.int64)
    return ActivityCache(
        crops=torch.stack([r[0] for r in rows]),
        xyxy=torch.from_numpy(np.array([r[1] for r in rows], np.float32)),
        prev=torch.from_numpy(np.array([r[2] for r in rows], np.float32)),
        conf=torch.from_numpy(np.array([r[3] for r in rows], np.float32)),
        primary=torch.from_numpy(np.array([r[4] for r in rows], np.int64)),
        secondary=torch.from_numpy(np.array([r[5] for r in rows], np.int64)),
        seq_start=np.concatenate([[0], np.cumsum(lens)[:-1]]), seq_len=lens,
    )


def cached(path: Path | None, key: dict, build) -> ActivityCache:
    """The cache at ``path`` if it was built for ``key``, else ``build()`` (saved there when a path
    is given). A file built for another key is an error, not silently replaced."""
    if path is not None and path.is_file():
        d = torch.load(path, weights_only=False)
        if d.get("key") != key:
            raise ConfigError(f"expected the activity cache {path} to be built for {key}, got {d.get('key')}: remove it or name another")
        log.info("activity cache: loaded %s", path)
        return ActivityCache(**d["cache"])
    cache = build()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        torch.save({"key": key, "cache": asdict(cache)}, tmp)
        tmp.replace(path)
    return cache


def sample_windows(cache: ActivityCache, batch: int, length: int, rng: np.random.Generator) -> np.ndarray:
    """(B, T) observation indices of ``batch`` windows of up to ``length`` consecutive steps of one
    sequence each (-1 = past the end of a shorter sequence), longest first. Every window start
    is equally likely."""
    n_win = np.maximum(cache.seq_len - length + 1, 1)
    s = rng.choice(len(n_win), size=batch, p=n_win / n_win.sum())
    start = cache.seq_start[s] + (rng.random(batch) * n_win[s]).astype(np.int64)
    win_len = np.minimum(cache.seq_len[s], length)
    order = np.argsort(-win_len, kind="stable")
    start, win_len = start[order], win_len[order]
    t = np.arange(length)
    return np.where(t[None] < win_len[:, None], start[:, None] + t[None], -1)


def window_loss(net: ActivityNet, cache: ActivityCache, idx: np.ndarray, cfg: JointLossConfig) -> tuple[Tensor, dict[str, float]]:
    """The joint loss's action and confidence terms over windows ``idx`` (sample_windows)."""
    b, t_len = idx.shape
    h = torch.zeros(b, net.config.hidden)
    c = torch.zeros(b, net.config.hidden)
    sums = {"primary": h.new_zeros(()), "secondary": h.new_zeros(()), "conf": h.new_zeros(())}
    counts = {"primary": 0, "secondary": 0, "conf": 0}
    for t in range(t_len):
        n = int((idx[:, t] >= 0).sum())  # windows are longest first: rows 0..n-1 are live
        if n == 0:
            break
        ii = torch.from_numpy(idx[:n, t])
        box = cache.xyxy[ii]
        prev = box if t == 0 else cache.prev[ii]  # a window starts like a new track: no motion yet
        x = cache.crops[ii].float()
        z = net.encode_crops(x if net.config.attention else x[:, :-1], box, prev)
        hn, cn, out = net.step(z, h[:n], c[:n], torch.full((n,), t, dtype=torch.long))
        h, c = torch.cat([hn, h[n:]]), torch.cat([cn, c[n:]])
        sums["conf"] = sums["conf"] + F.binary_cross_entropy_with_logits(out["conf"], cache.conf[ii], reduction="sum")
        counts["conf"] += n
        for name, target in (("primary", cache.primary[ii]), ("secondary", cache.secondary[ii])):
            rows = torch.nonzero(target >= 0)[:, 0]
            if len(rows):
                sums[name] = sums[name] + F.cross_entropy(out[name][rows], target[rows], reduction="sum")
                counts[name] += len(rows)
    mean = {k: sums[k] / max(counts[k], 1) for k in sums}
    action = mean["primary"] + cfg.lambda_w * mean["secondary"]
    total = action + cfg.conf_weight * mean["conf"]
    parts = {k: float(v.detach()) for k, v in {"loss": total, "action": action, **mean}.items()}
    parts["det"] = 0.0
    return total, parts


def train_activity(args) -> int:
    """``drone-agent train --stage activity --init DETECTOR_OR_JOINT.pt``: see the module docstring."""
    from drone_agent.data.okutama import DataSet
    if getattr(args, "resume", False):
        raise ConfigError("--stage activity does not resume (it is short); run it again, or --stage joint --resume")
    if not getattr(args, "init", None):
        raise ConfigError("expected --init DETECTOR.pt for --stage activity, got none")
    budget_s = None if getattr(args, "time_budget_min", None) is None else 60.0 * args.time_budget_min
    max_steps = getattr(args, "max_steps", None)
    if budget_s is None and max_steps is None:
        raise ConfigError("expected --time-budget-min or --max-steps for --stage activity, got neither")
    threads = int(_opt(args, "threads", 2))
    torch.set_num_threads(threads)
    torch.manual_seed(args.seed)
    init, init_path = read_checkpoint(args.init)
    post = PostConfig.from_checkpoint_config(init["config"])  # a joint --init keeps its tuned settings
    tracker = training_tracker(post.runtime)
    model, detector_config = _build_model(args, init)
    model.eval()
    net = model.activity
    size_given = getattr(args, "input_size", None) is not None
    if size_given:  # the model's input from now on, its cache built at it
        detector_config["input_wh"] = list(check_input_wh(args.input_size))
    input_wh = tuple(detector_config.get("input_wh", DEFAULT_INPUT_WH))
    loss_cfg = JointLossConfig(lambda_w=args.lambda_w)
    length = int(args.clip_len)
    batch = int(_opt(args, "batch", 64))
    if length < 1 or batch < 2:
        raise ConfigError(f"expected --clip-len >= 1 and --batch >= 2, got {length} and {batch}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    dataset = DataSet.open(args.data, split="train")
    if not dataset.videos:
        raise ConfigError(f"expected videos of the train split in {args.data}, got none (a test or validation set?)")
    max_frames = getattr(args, "max_frames", None)
    progress = not getattr(args, "no_progress", False)
    a = model.activity.config
    cache_seed = args.seed if getattr(args, "cache_seed", None) is None else int(args.cache_seed)
    key = {"format": 4, "init_sha256": file_sha256(init_path), "chunk": int(args.chunk), "seed": cache_seed, "max_frames": max_frames,
           "crop_size": a.crop_size, "alpha_e": a.alpha_e, "sigma_scale": list(a.sigma_scale), "stride": a.stride,
           "duplicate_ios": tracker.duplicate_ios, **({"input_wh": list(input_wh)} if size_given else {})}
    cache_path = Path(args.cache) if getattr(args, "cache", None) else None
    cache = cached(cache_path, {**key, "data": str(Path(args.data).resolve())}, lambda: build_cache(
        model, post, input_wh, dataset, int(args.chunk), loss_cfg, cache_seed, threads, max_frames, progress, tracker))
    val = None
    if getattr(args, "val_data", None):
        val_path = None if cache_path is None else cache_path.with_name(cache_path.stem + ".val" + cache_path.suffix)
        val_set = DataSet.open(args.val_data, split="test")
        val = cached(val_path, {**key, "data": str(Path(args.val_data).resolve())}, lambda: build_cache(
            model, post, input_wh, val_set, int(args.chunk), loss_cfg, cache_seed, threads, max_frames, progress, tracker))
        val_idx = sample_windows(val, VAL_WINDOWS, length, np.random.default_rng([cache_seed, 1]))
    cache_s = time.time() - t0
    log.info("activity cache: %d observations in %d sequences (%.0f MB) in %.0f s",
             len(cache), len(cache.seq_len), cache.crops.numel() * 2 / 1e6, cache_s)

    lr = args.activity_lr if args.activity_lr is not None else args.lr
    weight_decay = float(getattr(args, "weight_decay", 0.0) or 0.0)
    opt = torch.optim.Adam(net.parameters(), lr=lr, betas=(0.9, 0.999), eps=1e-8, weight_decay=weight_decay)
    rng = np.random.default_rng(args.seed)
    history: list[dict] = []
    net.train()
    t_train = time.time()
    meta = {
        "stage": "activity", "command": " ".join(["drone-agent"] + sys.argv[1:]),
        "init": str(args.init), "init_sha8": file_sha256(init_path)[:8], "data": str(Path(args.data).resolve()),
        "frames": int(sum(len(v.frame_paths) if max_frames is None else min(max_frames, len(v.frame_paths)) for v in dataset.videos)),
        "chunk": int(args.chunk),
        "observations": len(cache), "sequences": len(cache.seq_len), "clip_len": length, "batch": batch,
        "lr": lr, "lambda_w": args.lambda_w, "seed": args.seed, "cache_seed": cache_seed, "threads": threads,
        "torch": str(torch.__version__),
        "cache_s": round(cache_s, 1), "dropout": net.config.dropout, "weight_decay": weight_decay,
        "val_data": None if val is None else str(Path(args.val_data).resolve()),
    }
    best = {"loss": math.inf, "step": 0, "state": None}
    val_every = int(getattr(args, "val_every", 500) or 500)

    def validate() -> None:
        net.eval()
        with torch.no_grad():
            _, vp = window_loss(net, val, val_idx, loss_cfg)
        net.train()
        history[-1].update(val_loss=vp["loss"], val_primary=vp["primary"], val_secondary=vp["secondary"], val_conf=vp["conf"])
        log.info("step %d validation loss %.4f primary %.4f secondary %.4f conf %.4f",
                 len(history), vp["loss"], vp["primary"], vp["secondary"], vp["conf"])
        if vp["loss"] < best["loss"]:
            best.update(loss=vp["loss"], step=len(history), state=copy.deepcopy(net.state_dict()))

    while True:
        frac = (time.time() - t_train) / budget_s if budget_s else len(history) / max_steps
        step_lr = lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))  # cosine to 5 %
        for g in opt.param_groups:
            g["lr"] = step_lr
        loss, parts = window_loss(net, cache, sample_windows(cache, batch, length, rng), loss_cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        history.append({"step": len(history) + 1, "wall_s": round(time.time() - t0, 1), "lr": step_lr, **parts})
        if len(history) % 200 == 0:
            recent = history[-200:]
            log.info("step %d %s", len(history), " ".join(
                f"{k} {np.mean([h[k] for h in recent]):.4f}" for k in ("loss", "primary", "secondary", "conf")))
        done = (max_steps is not None and len(history) >= max_steps) or (budget_s is not None and time.time() - t_train >= budget_s)
        if val is not None and (done or len(history) % val_every == 0):
            validate()
        if done:
            break
    net.eval()
    if best["state"] is not None:  # the step of lowest validation loss ships
        net.load_state_dict(best["state"])
        log.info("kept step %d of %d (lowest validation loss %.4f)", best["step"], len(history), best["loss"])
    meta.update(steps=len(history), wall_s=round(time.time() - t0, 1), final_loss=history[-1]["loss"],
                best_step=best["step"] or len(history), best_val_loss=None if val is None else best["loss"],
                val_curve=[{k: h[k] for k in ("step", "val_loss", "val_primary", "val_secondary", "val_conf")}
                           for h in history if "val_loss" in h],
                saved_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    torch.save(joint_checkpoint(model, detector_config, post, meta), out)
    save_loss_curve(history, out.with_name(out.stem + "_curve.png"), "ActivityNet pre-training (POINet frozen)")
    print(f"wrote {out} ({len(history)} steps, {time.time() - t0:.0f} s, of which the cache {cache_s:.0f} s)")
    return 0
