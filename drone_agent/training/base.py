"""What the training stages share: the data set's frames and boxes, the learning-rate schedule,
the loss-curve plot and the training device."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from common.errors import ConfigError, DataSetError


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
