"""Time POINet's trunk per backbone: the exported network under onnxruntime and traced torch, and a training step.

    .venv/bin/python scripts/bench_backbones.py [--threads 2] [--rounds 5] [--runs 4] [--json OUT]

Variants (untrained weights: the time does not depend on them): MobileNetV2 width 0.5 (the shipped
detectors' backbone), EfficientNet-Lite0 to stride 32, EfficientNet-Lite0 to stride 16 (its
stride-32 blocks left out), each at --sizes (default 960x544 and 640x352). Each variant is written
as a checkpoint, exported by ``drone-agent export``'s code (conv + BN folded; fp32) and run by
onnxruntime's CPU provider with --threads intra-op threads; with ``--torch``, also as the float
network ``Perception`` runs (folded, channels-last, traced and frozen TorchScript) with --threads
torch threads. The variants are timed in turns:
--rounds rounds of --runs runs of each, so a drift in the machine's speed reaches all alike; the
medians are over every timed run. ``--train-batch`` x ``--train-crop`` training steps (forward,
POINet's loss, backward, Adam; channels-last, as ``drone-agent train`` runs them; torch with
--threads threads) are timed the same way at the first size's variants. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from drone_agent.perception.pipeline import Perception, checkpoint_dict
from drone_agent.perception.poinet import POINet, POINetConfig
from drone_agent.perception.postprocess import PostConfig
from drone_agent.training.losses import poinet_loss
from drone_agent.training.targets import encode_targets

VARIANTS = {
    "mobilenetv2-w0.5": POINetConfig(),
    "efficientnet-lite0-s32": POINetConfig(backbone="efficientnet-lite0", width=1.0),
    "efficientnet-lite0-s16": POINetConfig(backbone="efficientnet-lite0", width=1.0, max_stride=16),
}


def parse_wh(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.lower().split("x"))
    if w % 32 or h % 32 or w < 32 or h < 32:
        raise argparse.ArgumentTypeError(f"expected WxH in multiples of 32, got {text!r}")
    return w, h


def stats(ms: list[float]) -> dict:
    return {"median_ms": round(statistics.median(ms), 1), "mean_ms": round(statistics.fmean(ms), 1),
            "two_sigma_ms": round(2 * statistics.pstdev(ms), 1), "runs": len(ms)}


def write_checkpoint(cfg: POINetConfig, wh: tuple[int, int], tmp: Path) -> Path:
    """An untrained POINet of ``cfg`` with network input ``wh``, as a checkpoint file."""
    torch.manual_seed(0)
    net = POINet(cfg).eval()
    config = {**cfg.to_dict(), "input_wh": list(wh), "post": PostConfig().to_dict()}
    path = tmp / f"{cfg.backbone}-s{cfg.max_stride}-w{cfg.width}-{wh[0]}x{wh[1]}.pt"
    torch.save(checkpoint_dict(POINet.KIND, config, net.state_dict(), {}), path)
    return path


def onnx_run(ckpt: Path, wh: tuple[int, int], threads: int):
    """A function running the checkpoint's network exported at ``wh`` under onnxruntime."""
    import onnxruntime as ort

    from drone_agent.training.export import export_onnx

    out = ckpt.with_suffix(".onnx")
    export_onnx(ckpt, out, wh, check=False)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    sess = ort.InferenceSession(str(out), opts, providers=["CPUExecutionProvider"])
    feed = {"image": np.random.default_rng(0).random((1, 3, wh[1], wh[0]), dtype=np.float32)}
    return lambda: sess.run(None, feed)


def torch_run(ckpt: Path, wh: tuple[int, int], threads: int):
    """A function running the checkpoint's float network as Perception does (traced at its first call)."""
    p = Perception.load(ckpt, threads=threads, int8=False)
    x, _ = p.prepare(np.random.default_rng(0).integers(0, 256, (wh[1], wh[0], 3), dtype=np.uint8))
    return lambda: p.network(x)


def training_step(cfg: POINetConfig, batch: int, crop: int):
    """A function running one training step of ``cfg``'s POINet on a fixed batch of random crops."""
    torch.manual_seed(0)
    net = POINet(cfg).train().to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    rng = np.random.default_rng(0)
    x = torch.rand(batch, 3, crop, crop, generator=torch.Generator().manual_seed(0))
    segs, regs = [], []
    for _ in range(batch):  # a few person-sized boxes per crop
        xy = rng.uniform(0, crop - 40, (6, 2))
        boxes = np.concatenate([xy, xy + rng.uniform(8, 40, (6, 2))], 1).astype(np.float32)
        seg, reg = encode_targets(boxes, (crop // cfg.stride, crop // cfg.stride), cfg.stride)
        segs.append(torch.from_numpy(seg)[None])
        regs.append(torch.from_numpy(reg))
    seg, reg = torch.stack(segs), torch.stack(regs)
    x = x.contiguous(memory_format=torch.channels_last)

    def step():
        loss = poinet_loss(net(x), seg, reg)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def interleaved(fns: dict, rounds: int, runs: int, warmup: int) -> dict[str, dict]:
    """Each fn run ``warmup`` times, then ``rounds`` rounds of ``runs`` timed runs of each in turn."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    ms: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            for _ in range(runs):
                t0 = time.perf_counter()
                fn()
                ms[k].append((time.perf_counter() - t0) * 1000.0)
    return {k: stats(v) for k, v in ms.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--sizes", type=parse_wh, nargs="+", default=[(960, 544), (640, 352)], metavar="WxH")
    p.add_argument("--rounds", type=int, default=5, help="rounds of turns over the variants")
    p.add_argument("--runs", type=int, default=4, help="timed runs of a variant per round")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--train-batch", type=int, default=8)
    p.add_argument("--train-crop", type=int, default=256)
    p.add_argument("--train-runs", type=int, default=2, help="timed training steps of a variant per round (0: none)")
    p.add_argument("--torch", action="store_true", help="also time the traced torch network (as Perception runs it)")
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as `drone-agent train` runs
    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp:
        fns, torch_fns = {}, {}
        for wh in args.sizes:
            for name, cfg in VARIANTS.items():
                ckpt = write_checkpoint(cfg, wh, Path(tmp))
                fns[f"{name} {wh[0]}x{wh[1]}"] = onnx_run(ckpt, wh, args.threads)
                if args.torch:
                    torch_fns[f"{name} {wh[0]}x{wh[1]}"] = torch_run(ckpt, wh, args.threads)
        onnx = interleaved(fns, args.rounds, args.runs, args.warmup)
        traced = interleaved(torch_fns, args.rounds, args.runs, args.warmup) if args.torch else None
    res = {
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(), "threads": args.threads,
        "torch": torch.__version__, "onnxruntime": ort.__version__,
        "params": {name: sum(t.numel() for t in POINet(cfg).parameters()) for name, cfg in VARIANTS.items()},
        "onnxruntime_fp32": onnx,
    }
    if traced is not None:
        res["torch_traced_fp32"] = traced
    if args.train_runs:
        steps = {name: training_step(cfg, args.train_batch, args.train_crop) for name, cfg in VARIANTS.items()}
        res[f"train_step_batch{args.train_batch}_crop{args.train_crop}"] = interleaved(steps, args.rounds, args.train_runs, 1)
    print(json.dumps(res, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
