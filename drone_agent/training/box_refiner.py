"""`drone-agent train --stage box-refiner --init W.pt`: POINet's box refiner on a frozen detector.

1. The frozen detector of --init (a poinet, joint or dense-baseline checkpoint) runs on ``--max-frames`` training
   frames spread over the set, at the inference size, and decodes its boxes with the
   checkpoint's box settings (``--decoder`` replaces its decoder here, e.g. "both" for more and
   worse proposals; the written checkpoint keeps its own). Each box becomes an example,
   paired with the person it overlaps most, and so does one jittered copy of every person's true
   box (people the decoder missed or merged still teach the refiner). The refiner's inputs
   (crops of F_t, S and the image) are kept.
2. The refiner (``perception/refine.py``) trains on them: smooth L1 on the box corrections of the
   boxes that overlap their person (IoU >= 0.2); with ``--refiner-score`` also binary cross-entropy
   of the score head against the IoU the refined box (its own prediction, held fixed) has with
   that person, 0 for boxes on no one. Adam at ``--lr``, batches of ``--batch``, cosine decay over
   ``--time-budget-min`` (or ``--epochs`` passes). Everything else in the checkpoint stays as it
   was, a joint model's ActivityNet included. With ``--refiner-continue`` the refiner of --init
   (its settings and weights) trains on instead of a new one, e.g. on scenes it has not seen: the
   examples of one run must fit in memory, so this is how a refiner sees more scenes than that.
"""

from __future__ import annotations

import copy
import logging
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from tqdm import tqdm

from common.errors import ConfigError, WeightsError
from drone_agent.perception.box_ops import iou_matrix
from drone_agent.perception.pipeline import (
    DEFAULT_INPUT_WH,
    Perception,
    build_detector,
    decode_detector,
    detector_part,
    file_sha256,
    read_checkpoint,
)
from drone_agent.perception.postprocess import PostConfig, RefinerPost, with_post
from drone_agent.perception.refine import apply_deltas, split_proposals, target_deltas
from drone_agent.training.base import lr_at, training_samples

log = logging.getLogger(__name__)

MATCH_IOU = 0.2
JITTER_SHIFT = 0.15  # of the box size
JITTER_LOG_SCALE = 0.3
SCORE_LOSS_WEIGHT = 0.2  # of the score head's cross-entropy against the corrections' smooth L1
NOBODY = np.array([[-1e4, -1e4, -1e4 + 1.0, -1e4 + 1.0]])  # the "person" of a frame without any


def box_iou_pairs(a: Tensor, b: Tensor) -> Tensor:
    """IoU (N,) of box a[i] with box b[i], xyxy, differentiable (the training losses' counterpart of
    perception/box_ops.iou_matrix, which is numpy)."""
    wh = (torch.minimum(a[:, 2:], b[:, 2:]) - torch.maximum(a[:, :2], b[:, :2])).clamp(min=0)
    inter = wh[:, 0] * wh[:, 1]
    area = lambda t: (t[:, 2] - t[:, 0]).clamp(min=0) * (t[:, 3] - t[:, 1]).clamp(min=0)  # noqa: E731
    return inter / (area(a) + area(b) - inter).clamp(min=1e-6)


def _jitter(boxes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    wh = boxes[:, 2:] - boxes[:, :2]
    c = (boxes[:, :2] + boxes[:, 2:]) / 2 + rng.uniform(-JITTER_SHIFT, JITTER_SHIFT, wh.shape) * wh
    wh = wh * np.exp(rng.uniform(-JITTER_LOG_SCALE, JITTER_LOG_SCALE, wh.shape))
    return np.concatenate([c - wh / 2, c + wh / 2], axis=1)


def collect_examples(per: Perception, paths: list[str], boxes: list[np.ndarray], frames: int, seed: int,
                     progress: bool = False) -> dict:
    """Examples over ``frames`` frames spread over the set: "maps", "imgs" (crops, float16), "sizes"
    (log box sizes), "boxes", "squares", "truth" (the paired person: the one the box overlaps
    most), "targets" (the corrections to it) and "matched" (the box overlaps that person at IoU >=
    MATCH_IOU); for a refiner with two hypotheses also "truth2", "targets2" and "matched2" of the
    person it overlaps second most."""
    refiner = per.model.box_refiner
    rng = np.random.default_rng(seed)
    keys = ("maps", "imgs", "sizes", "boxes", "squares", "truth", "targets", "matched")
    parts: dict[str, list] = {k: [] for k in keys + (("truth2", "targets2", "matched2") if refiner.hypotheses > 1 else ())}
    picks = np.linspace(0, len(paths) - 1, min(frames, len(paths))).astype(int)
    for i in tqdm(picks, desc="box refiner examples", unit="frame", disable=not progress, mininterval=5.0):
        frame = cv2.imread(paths[i], cv2.IMREAD_COLOR)
        if frame is None:
            continue
        x, scale_xy = per.prepare(frame)
        out = per.network(x)
        found, found_scores, seg = decode_detector(per.model, out, per.post.box)
        found, _ = split_proposals(found, found_scores, per.post.refiner.split)
        seg = torch.from_numpy(seg)[None, None]
        truth = (boxes[i] * np.array([scale_xy[0], scale_xy[1]] * 2, np.float32)).astype(np.float64)
        props = np.concatenate([found.astype(np.float64) * per.stride, _jitter(truth, rng)])
        if len(props) == 0:
            continue
        people = truth if len(truth) else NOBODY
        iou = iou_matrix(props, people)
        order = np.argsort(-iou, axis=1, kind="stable")
        rows = np.arange(len(props))
        best = order[:, 0]
        matched = iou[rows, best] >= MATCH_IOU
        matched[len(found):] = len(truth) > 0  # the jittered copies
        b = torch.as_tensor(props, dtype=torch.float32)
        t = torch.as_tensor(people[best], dtype=torch.float32)
        with torch.no_grad():
            m, im, lw, sq = refiner.inputs(out["features"], seg, x, b, torch.zeros(len(b), dtype=torch.int64), per.stride)
        new = [("maps", m.half()), ("imgs", im.half()), ("sizes", lw), ("boxes", b), ("squares", sq), ("truth", t),
               ("targets", target_deltas(b, sq, t)), ("matched", torch.as_tensor(matched))]
        if refiner.hypotheses > 1:
            second = order[:, 1] if len(people) > 1 else best
            t2 = torch.as_tensor(people[second], dtype=torch.float32)
            matched2 = (iou[rows, second] >= MATCH_IOU) & (len(people) > 1)
            new += [("truth2", t2), ("targets2", target_deltas(b, sq, t2)), ("matched2", torch.as_tensor(matched2))]
        for k, v in new:
            parts[k].append(v)
    if not parts["maps"]:
        raise ConfigError("expected training frames with boxes or people for --stage box-refiner, got none")
    ex = {k: torch.cat(v) for k, v in parts.items()}
    if not bool(ex["matched"].any()):
        raise ConfigError("expected training frames with people for --stage box-refiner, got none")
    return ex


def refiner_loss(refiner, batch: dict) -> Tensor:
    """Smooth L1 on the corrections of the matched boxes of ``batch`` (a batch of examples, as
    ``collect_examples`` makes them), plus the score head's cross-entropy (with two hypotheses: ``pair_loss``)."""
    deltas, logits = refiner(batch["maps"].float(), batch["imgs"].float(), batch["sizes"])
    if refiner.hypotheses > 1:
        return pair_loss(deltas, logits, batch)
    deltas, logits = deltas[:, 0], (None if logits is None else logits[:, 0])
    matched = batch["matched"]
    if bool(matched.any()):
        loss = F.smooth_l1_loss(deltas[matched], batch["targets"][matched], beta=0.05)
    else:
        loss = deltas.sum() * 0
    if logits is not None:
        with torch.no_grad():
            refined = apply_deltas(batch["boxes"], batch["squares"], deltas)
            iou = box_iou_pairs(refined, batch["truth"])
        loss = loss + SCORE_LOSS_WEIGHT * F.binary_cross_entropy_with_logits(logits, iou)
    return loss


def pair_loss(deltas: Tensor, logits: Tensor | None, batch: dict) -> Tensor:
    """Two hypotheses per box (N, 2, 4) against the box's two nearest people: each box takes the
    pairing (hypothesis 0 -> person 1, 1 -> 2, or the swap) of lower cost, then the same smooth L1
    over matched pairs and cross-entropy of the predicted IoU as with one hypothesis. A hypothesis
    paired with no second person (``matched2`` false) trains its score towards 0 only."""
    boxes, squares = batch["boxes"], batch["squares"]
    targets = torch.stack([batch["targets"], batch["targets2"]], dim=1)  # (N, person, 4)
    truth = torch.stack([batch["truth"], batch["truth2"]], dim=1)
    matched = torch.stack([batch["matched"], batch["matched2"]], dim=1).float()  # (N, person)
    swaps = (torch.tensor([0, 1]), torch.tensor([1, 0]))  # hypothesis for person 1, 2
    l1 = torch.stack([(F.smooth_l1_loss(deltas[:, h], targets, beta=0.05, reduction="none").mean(2) * matched)
                      for h in swaps], dim=1)  # (N, pairing, person)
    if logits is not None:
        with torch.no_grad():
            refined = [apply_deltas(boxes, squares, deltas[:, k]) for k in range(2)]
            iou = torch.stack([torch.stack([box_iou_pairs(refined[h], truth[:, p]) for p, h in enumerate(hs)], dim=1)
                               for hs in swaps], dim=1)  # (N, pairing, person)
            iou[:, :, 1] *= matched[:, None, 1]  # no second person: towards 0
        bce = torch.stack([F.binary_cross_entropy_with_logits(logits[:, h], iou[:, i], reduction="none")
                           for i, h in enumerate(swaps)], dim=1)
    else:
        bce = torch.zeros_like(l1)
    cost = l1.sum(2) + SCORE_LOSS_WEIGHT * bce.sum(2)  # (N, pairing)
    pick = cost.detach().argmin(dim=1)
    rows = torch.arange(len(pick), device=pick.device)
    loss = l1[rows, pick].sum() / matched.sum().clamp(min=1.0)
    if logits is not None:
        loss = loss + SCORE_LOSS_WEIGHT * bce[rows, pick].mean()
    return loss


def train_box_refiner(args) -> int:
    if not args.init:
        raise ConfigError("expected --init W.pt (a poinet or joint checkpoint) for --stage box-refiner, got none")
    device = args.device  # a torch.device: train.main resolved --device
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    ckpt, path = read_checkpoint(args.init)
    kind, det_state = detector_part(ckpt, str(path))
    post = PostConfig.from_checkpoint_config(ckpt["config"])
    if args.refiner_continue:  # the refiner of --init, settings and weights, trains on
        if not ckpt["config"].get("box_refiner"):
            raise ConfigError(f"expected a checkpoint with a box refiner for --refiner-continue, got none in {path}")
        config = dict(ckpt["config"])
    else:
        config = {**ckpt["config"], "box_refiner": True, "refiner_score": bool(args.refiner_score),
                  "refiner_hidden": args.refiner_hidden, "refiner_image_crop": args.refiner_image_crop,
                  "refiner_hypotheses": args.refiner_hypotheses}
        post = replace(post, refiner=RefinerPost(split=args.refiner_split, score_weight=args.refiner_score_weight,
                                                 nms_iou=args.refiner_nms_iou, set_nms=bool(args.refiner_set_nms)))
        det_state = {k: v for k, v in det_state.items() if not k.startswith("box_refiner.")}  # a new refiner
    net = build_detector(kind, config)
    missing, unexpected = net.load_state_dict(det_state, strict=False)
    if unexpected or any(args.refiner_continue or not k.startswith("box_refiner.") for k in missing):
        raise WeightsError(f"expected the weights of a {kind} in {path}, got missing {missing[:4]}, unexpected {unexpected[:4]}")
    refiner = net.box_refiner
    # the training proposals may come from another decoder; the checkpoint keeps its own
    proposals = replace(post, box=replace(post.box, decoder=args.decoder)) if args.decoder else post
    # a fused, channels-last copy collects the examples (fusing in place would change the saved weights)
    per = Perception(copy.deepcopy(net), kind, "box-refiner-training", proposals,
                     tuple(config.get("input_wh", DEFAULT_INPUT_WH)), threads=args.threads)

    t0 = time.time()
    paths, boxes, data_meta = training_samples(args.data)
    frames = args.max_frames if args.max_frames is not None else 1500
    ex = collect_examples(per, paths, boxes, frames, args.seed, progress=not args.no_progress)
    collect_s = time.time() - t0
    n = len(ex["targets"])
    log.info("box refiner: %d examples from %d frames in %.0f s", n, min(frames, len(paths)), collect_s)

    refiner.to(device).train()  # the examples stay in CPU memory; each batch goes to the device
    optimizer = torch.optim.Adam(refiner.parameters(), lr=args.lr, betas=(0.9, 0.999), eps=1e-8, weight_decay=1e-5)
    batch = min(args.batch, n)  # a full batch every step, even from few examples
    steps_per_epoch = max(1, n // batch)
    total = args.max_steps if args.max_steps is not None else int(math.ceil(args.epochs * steps_per_epoch))
    budget_s = None if args.time_budget_min is None else 60.0 * args.time_budget_min
    gen = torch.Generator().manual_seed(args.seed)
    t1, step, smoothed, curve = time.time(), 0, None, []
    while step < total and (budget_s is None or time.time() - t1 < budget_s):
        for idx in torch.randperm(n, generator=gen).split(batch):
            if len(idx) < batch or step >= total or (budget_s is not None and time.time() - t1 >= budget_s):
                break
            progress = step / total if budget_s is None else max(step / total, (time.time() - t1) / budget_s)
            for g in optimizer.param_groups:
                g["lr"] = lr_at(progress, step, args.lr, args.warmup_steps, args.min_lr_frac)
            loss = refiner_loss(refiner, {k: v[idx].to(device, non_blocking=True) for k, v in ex.items()})
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step += 1
            v = float(loss.detach())
            smoothed = v if smoothed is None else 0.98 * smoothed + 0.02 * v
            if step % args.log_every == 0:
                curve.append({"step": step, "wall_s": round(time.time() - t1, 1), "loss": round(smoothed, 5)})
                log.info("step %d/%d loss %.4f", step, total, smoothed)
    train_s = time.time() - t1
    state = {k: v.cpu().contiguous() for k, v in net.state_dict().items()}
    if ckpt["model"] == "joint":  # the ActivityNet part is kept as it was
        activity = {k: v for k, v in ckpt["state_dict"].items() if k.startswith("activity.")}
        state = {**{f"poinet.{k}": v for k, v in state.items()}, **activity}
    meta = {
        **ckpt.get("meta", {}),
        "box_refiner": {
            "command": " ".join(["drone-agent"] + sys.argv[1:]), "data": data_meta, "frames": min(frames, len(paths)),
            "examples": n, "matched": int(ex["matched"].sum()), "steps": step, "score": bool(config["refiner_score"]),
            "split": post.refiner.split, "hypotheses": config.get("refiner_hypotheses", 1),
            "decoder": proposals.box.decoder, "collect_s": round(collect_s, 1), "train_s": round(train_s, 1),
            "batch": batch, "lr": args.lr, "device": str(device), "init": {"path": str(path), "sha256": file_sha256(path)}, "curve": curve,
            "saved_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            **({"continued": ckpt["meta"]["box_refiner"]} if args.refiner_continue and "box_refiner" in ckpt.get("meta", {}) else {}),
        },
    }
    out = {**{k: v for k, v in ckpt.items() if k != "train"}, "config": with_post(config, post), "state_dict": state,
           "meta": meta}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, args.out)
    print(f"wrote {args.out} (box refiner: {n} examples, {step} steps, {collect_s + train_s:.0f} s; the rest of {path} unchanged)")
    return 0
