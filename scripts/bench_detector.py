"""Time the detector on 960x544 frames: torch inference_mode, batch 1, N threads.

    .venv/bin/python scripts/bench_detector.py [--weights W.pt] [--threads 2] [--runs 30]

Reports the network alone and the full Perception call (network + box generator + mapping):
mean, 2 sigma and median over --runs timed runs after --warmup runs; eager unfused vs BN-fused
channels-last; for a checkpoint written by ``drone-agent quantize``, also its int8 network and the
Perception call with the float network. Frames: a real data set frame if --frame is given, else uniform noise. With
``--onnx``, also the network exported by ``drone-agent export`` (at the same input size) under
onnxruntime's CPU provider with --threads intra-op threads.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from drone_agent.perception.pipeline import Perception, build_detector, load_state, read_checkpoint


def stats(ms: list[float]) -> dict:
    return {"mean_ms": round(statistics.fmean(ms), 2), "two_sigma_ms": round(2 * statistics.pstdev(ms), 2),
            "median_ms": round(statistics.median(ms), 2), "runs": len(ms)}


def timed(fn, runs: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1000.0)
    return out


def time_onnx(weights, x: torch.Tensor, threads: int, runs: int, warmup: int) -> dict:
    """The network exported at x's size, timed under onnxruntime (CPU provider)."""
    import onnxruntime as ort

    from drone_agent.training.export import export_onnx

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "poinet.onnx"
        export_onnx(weights, out, (x.shape[3], x.shape[2]), check=False)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
        sess = ort.InferenceSession(str(out), opts, providers=["CPUExecutionProvider"])
        feed = {"image": x.numpy()}
        return {**stats(timed(lambda: sess.run(None, feed), runs, warmup)), "onnxruntime": ort.__version__}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None, help="checkpoint (default: the shipped weights)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=30)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--frame", default=None, help="an image file to time on (resized to 960x544)")
    p.add_argument("--json", default=None, help="also write the results here")
    p.add_argument("--onnx", action="store_true", help="also time the exported network under onnxruntime")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args.frame:
        frame = cv2.resize(cv2.imread(args.frame, cv2.IMREAD_COLOR), (960, 544))
    else:
        frame = np.random.default_rng(0).integers(0, 256, (544, 960, 3), dtype=np.uint8)
    ckpt, path = read_checkpoint(args.weights)
    eager = build_detector(ckpt["model"], ckpt["config"])
    load_state(eager, ckpt["state_dict"], str(path))
    eager.eval()
    perception = Perception.load(args.weights, threads=args.threads)  # int8 where the file has it: as shipped
    float_perception = Perception.load(args.weights, threads=args.threads, int8=False)
    x, _ = float_perception.prepare(frame)  # channels-last, as the float network runs
    x_nchw = x.contiguous()

    def net_eager():
        with torch.inference_mode():
            eager(x_nchw)

    def net_fused():
        with torch.inference_mode():
            float_perception.model(x)

    res = {
        "model": perception.model_id, "threads": args.threads, "input": list(x.shape),
        "machine": f"{platform.machine()} {platform.processor() or ''} {torch.get_num_threads()} torch threads, "
                   f"torch {torch.__version__}".strip(),
        "network_eager_inference_mode": stats(timed(net_eager, args.runs, args.warmup)),
        "network_fused_channels_last": stats(timed(net_fused, args.runs, args.warmup)),
        "network_traced": stats(timed(lambda: float_perception.network(x), args.runs, args.warmup)),
    }
    if perception.int8 is not None:
        x8, _ = perception.prepare(frame)  # the int8 network's own input layout (NCHW)
        res["network_int8_traced"] = stats(timed(lambda: perception.network(x8), args.runs, args.warmup))
        res["perception_call_float"] = stats(timed(lambda: float_perception(frame), args.runs, args.warmup))
    res["perception_call"] = stats(timed(lambda: perception(frame), args.runs, args.warmup))
    if args.onnx:
        res["network_onnxruntime"] = time_onnx(args.weights, x_nchw, args.threads, args.runs, args.warmup)
    print(json.dumps(res, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
