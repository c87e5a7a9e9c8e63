"""Learn EfficientNet-Lite0's fast stem from a trained detector: the same checkpoint with a light
stride-4 stem (perception/efficientnet.py, ``fast_stem``) in place of the stem and the first two
blocks, which take about a third of the network's time on the largest maps.

The teacher is the checkpoint itself (a poinet or joint one with the EfficientNet-Lite0 backbone).
Only the new stem learns: on random crops of the frames under ``--data`` (any folders of .jpg /
.png, read recursively; no labels are needed), its output is matched to the teacher's output of
``_blocks.1`` (mean squared error per channel, in units of the teacher's spread of that channel).
Everything after it (later blocks, neck, heads, ActivityNet) is the teacher's, unchanged, so the
student's F_t, S and R stand in for the teacher's as far as the stem's output does. The stem's
output alone does not carry the detector over (it leaves a fifth of the teacher's spread, and
what follows amplifies it): ``--outputs`` then trains the whole student detector (its batch-norm
statistics kept) to the teacher's F_t (the features ActivityNet reads) and S (soft targets,
people's cells weighted up), from ``--student``, the first run's checkpoint. The student is
written as a checkpoint of the teacher's kind (its torch int8 copy left out: ``drone-agent
quantize`` makes one); ``drone-agent export`` makes its on-board model file. ``--resume`` goes on
from the ``OUT.state`` file that each ``--save-every`` writes.

    .venv/bin/python scripts/distill_stem.py --teacher drone_agent/weights/default.pt \\
        --data data/photo-train ../shared/data/backgrounds --out runs/stem/stem.pt --steps 4000
    .venv/bin/python scripts/distill_stem.py --teacher drone_agent/weights/default.pt --student runs/stem/stem.pt \
        --outputs --data data/photo-train ../shared/data/backgrounds --out runs/stem/joint.pt --steps 1000
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.errors import FleetError, WeightsError  # noqa: E402
from drone_agent.perception import efficientnet  # noqa: E402
from drone_agent.perception.pipeline import build_detector, checkpoint_dict, detector_part, read_checkpoint  # noqa: E402

SCALES = (0.35, 1.0)  # frame shrink before the crop: what 768 x 448 makes of 960 x 544 to 4K frames
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def image_files(roots: list[Path]) -> list[Path]:
    files = sorted(p for r in roots for p in Path(r).rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise FleetError(f"expected .jpg or .png frames under {', '.join(map(str, roots))}, got none")
    return files


def random_crops(files: list[Path], n: int, crop: int, rng: np.random.Generator) -> torch.Tensor:
    """(n, 3, crop, crop) RGB in [0, 1]: each from a random file, shrunk by a random scale in SCALES
    (area averaging, as the runtime shrinks frames), cut at a random place, flipped half the time."""
    out = np.zeros((n, crop, crop, 3), np.float32)
    for i in range(n):
        img = None
        while img is None:  # an unreadable file is skipped
            img = cv2.imread(str(files[rng.integers(len(files))]), cv2.IMREAD_COLOR)
        s = rng.uniform(*SCALES)
        h, w = img.shape[:2]
        s = max(s, crop / min(h, w))
        if s < 1.0:
            img = cv2.resize(img, (max(crop, round(w * s)), max(crop, round(h * s))), interpolation=cv2.INTER_AREA)
        h, w = img.shape[:2]
        y, x = rng.integers(h - crop + 1), rng.integers(w - crop + 1)
        patch = img[y:y + crop, x:x + crop, ::-1]
        out[i] = patch[:, ::-1] if rng.uniform() < 0.5 else patch
    return torch.from_numpy(out).permute(0, 3, 1, 2).div_(255.0)


def teacher_stage(backbone: efficientnet.EfficientNetLite0Backbone, x: torch.Tensor) -> torch.Tensor:
    """The teacher's output of the last block the fast stem stands in for."""
    x = backbone.stem(x)
    for block in backbone._blocks[: efficientnet.FAST_STEM_REPLACES]:
        x = block(x)
    return x


def main() -> int:
    try:
        return distill()
    except FleetError as exc:  # a missing checkpoint or data folder: one line
        print(f"distill_stem: {exc}", file=sys.stderr)
        return 2


def distill() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--teacher", required=True, type=Path, help="poinet or joint checkpoint with the efficientnet-lite0 backbone")
    p.add_argument("--data", required=True, type=Path, nargs="+", help="folders of frames (read recursively)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--crop", type=int, default=192)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--save-every", type=int, default=500)
    p.add_argument("--resume", action="store_true", help="go on from OUT.state")
    p.add_argument("--outputs", action="store_true", help="train the whole student detector to the teacher's F_t and S")
    p.add_argument("--student", type=Path, default=None, help="checkpoint with a fast stem to start the student from")
    p.add_argument("--seg-weight", type=float, default=1.0, help="weight of the S term (--outputs)")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    ckpt, path = read_checkpoint(a.teacher)
    kind, det_state = detector_part(ckpt, str(path))
    cfg = dict(ckpt["config"])
    if cfg.get("backbone") != efficientnet.NAME or cfg.get("fast_stem"):
        raise WeightsError(f"expected a teacher with the {efficientnet.NAME} backbone and its own stem, got "
                           f"backbone {cfg.get('backbone')!r}, fast_stem {cfg.get('fast_stem', False)}")
    teacher = build_detector(kind, cfg)
    teacher.load_state_dict(det_state)
    teacher.eval().requires_grad_(False)
    cfg["fast_stem"] = True
    student = build_detector(kind, cfg)
    dropped = tuple("backbone." + k for k in efficientnet.FAST_STEM_DROPPED)
    missing, unexpected = student.load_state_dict({k: v for k, v in det_state.items() if not k.startswith(dropped)}, strict=False)
    if unexpected or any(not k.startswith("backbone._fast_stem.") for k in missing):
        raise WeightsError(f"expected the teacher's weights to fit all but the fast stem, got missing {missing[:3]}, "
                           f"unexpected {unexpected[:3]}")
    if a.student is not None:
        sck, spath = read_checkpoint(a.student)
        skind, sstate = detector_part(sck, str(spath))
        if skind != kind or not sck["config"].get("fast_stem"):
            raise WeightsError(f"expected a {kind} student with a fast stem in {spath}, got {skind}, "
                               f"fast_stem {sck['config'].get('fast_stem')}")
        student.load_state_dict(sstate)
    stem = student.backbone._fast_stem
    files = image_files(a.data)
    learning = student if a.outputs else stem
    opt = torch.optim.AdamW(learning.parameters(), lr=a.lr, weight_decay=0.0)
    state_path = Path(str(a.out) + ".state")
    step, curve, wall = 0, [], 0.0
    rng = np.random.default_rng(a.seed)
    if a.resume:
        if not state_path.is_file():
            raise FleetError(f"expected {state_path} to resume from, got none")
        st = torch.load(state_path, map_location="cpu", weights_only=False)
        learning.load_state_dict(st["learning"])
        opt.load_state_dict(st["opt"])
        step, curve, wall, rng = st["step"], st["curve"], st["wall_s"], st["rng"]
    mean, std = teacher.mean, teacher.std
    with torch.no_grad():  # the teacher's spread of each channel, on a first batch (fixed for the run)
        x0 = random_crops(files, 32, a.crop, np.random.default_rng(a.seed + 1))
        spread = teacher_stage(teacher.backbone, (x0 - mean) / std).std(dim=(0, 2, 3), keepdim=True).clamp_min(1e-3)
        f_spread = teacher(x0)["features"].std(dim=(0, 2, 3), keepdim=True).clamp_min(1e-3)
    print(f"distilling the fast stem of {path} on {len(files)} frames: {a.steps} steps of {a.batch} crops of {a.crop} px", flush=True)
    student.eval()  # batch-norm statistics: the teacher's (frozen), the stem's learnt in the first run
    if not a.outputs or a.student is None:
        stem.train()
    t_start = time.perf_counter() - wall
    while step < a.steps:
        lr = a.lr * 0.5 * (1 + math.cos(math.pi * step / a.steps))
        for g in opt.param_groups:
            g["lr"] = lr
        x01 = random_crops(files, a.batch, a.crop, rng)
        x = (x01 - mean) / std
        with torch.no_grad():
            target = teacher_stage(teacher.backbone, x)
            want = teacher(x01) if a.outputs else None
        loss = (((stem(x) - target) / spread) ** 2).mean()
        if a.outputs:
            got = student(x01)
            p = torch.sigmoid(want["seg_logits"])
            seg = (F.binary_cross_entropy_with_logits(got["seg_logits"], p, reduction="none") * (1 + 20 * p)).mean()
            loss = loss + (((got["features"] - want["features"]) / f_spread) ** 2).mean() + a.seg_weight * seg
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        curve.append(loss.item())
        if step % 100 == 0:
            print(f"step {step}/{a.steps}  loss {np.mean(curve[-100:]):.4f}  {time.perf_counter() - t_start:.0f} s", flush=True)
        if step % a.save_every == 0 or step == a.steps:
            a.out.parent.mkdir(parents=True, exist_ok=True)
            torch.save({"learning": learning.state_dict(), "opt": opt.state_dict(), "step": step, "curve": curve,
                        "wall_s": time.perf_counter() - t_start, "rng": rng}, state_path)
    stem.eval()
    state = {f"poinet.{k}": v for k, v in student.state_dict().items()} if ckpt["model"] == "joint" else student.state_dict()
    if ckpt["model"] == "joint":
        state.update({k: v for k, v in ckpt["state_dict"].items() if k.startswith("activity.")})
    meta = {"stage": "distill-stem", "command": " ".join(["scripts/distill_stem.py", *sys.argv[1:]]), "teacher": str(path),
            "teacher_meta": ckpt.get("meta", {}), "frames": len(files), "steps": step, "batch": a.batch, "crop": a.crop,
            "lr": a.lr, "seed": a.seed, "outputs": a.outputs,
            "student": None if a.student is None else str(a.student), "final_loss": float(np.mean(curve[-100:])),
            "wall_s": round(time.perf_counter() - t_start, 1),
            "torch": str(torch.__version__)}
    torch.save(checkpoint_dict(ckpt["model"], cfg, state, meta), a.out)
    print(f"wrote {a.out} (loss {meta['final_loss']:.4f}, relative to the teacher's spread; {meta['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
