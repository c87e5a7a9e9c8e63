"""Recompute the BatchNorm statistics of a detector checkpoint on training crops.

`drone-agent train --ema` does this itself before every save. This script is for checkpoints
written before it did (POINet v4, session 5): their averaged weights came with averaged BN
statistics, which do not fit them. It uses the checkpoint's own crop size, scale range, batch
and seed (its meta), so the result is what the trainer now writes.

    .venv/bin/python scripts/recalibrate_bn.py --weights runs/s5/poinet_v4.pt --data data/train4 --out runs/s5/poinet_v4_bn.pt
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drone_agent.perception.pipeline import build_detector, load_state, read_checkpoint  # noqa: E402
from drone_agent.training.augment import AugmentConfig  # noqa: E402
from drone_agent.training.train import (  # noqa: E402
    BN_CALIBRATION_BATCHES, CropDataset, Task, calibration_batches, poinet_encode, recalibrate_bn, training_samples,
)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", required=True)
    p.add_argument("--data", required=True, help="the training data set (its train split)")
    p.add_argument("--out", required=True)
    p.add_argument("--batches", type=int, default=BN_CALIBRATION_BATCHES)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    ckpt, path = read_checkpoint(a.weights)
    meta = ckpt.get("meta", {})
    task = Task(ckpt["model"], ckpt["config"], poinet_encode, None)  # only the crops are used, not the targets
    model = build_detector(task.kind, task.config)
    load_state(model, ckpt["state_dict"], str(path))
    model.to(memory_format=torch.channels_last)
    paths, boxes, _ = training_samples(a.data)
    crop = int(meta.get("crop", 192))
    aug = AugmentConfig(crop_wh=(crop, crop), scale_range=tuple(meta.get("scale_range", AugmentConfig.scale_range)))
    dataset = CropDataset(paths, boxes, task, aug, int(task.config["stride"]), int(meta.get("seed", 0)))
    dataset.epoch = int(meta.get("epochs", 0))
    recalibrate_bn(model, calibration_batches(dataset, a.batches, int(meta.get("batch", 8)), int(meta.get("seed", 0))))
    ckpt["state_dict"] = {k: v.contiguous() for k, v in model.state_dict().items()}
    ckpt["meta"] = {**meta, "bn_recalibrated": {"data": str(Path(a.data).resolve()), "batches": a.batches}}
    torch.save(ckpt, a.out)
    print(f"wrote {a.out}: BN statistics of {path} recomputed over {a.batches} batches of {a.data}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
