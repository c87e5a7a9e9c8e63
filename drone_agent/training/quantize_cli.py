"""`drone-agent quantize`: a copy of a checkpoint whose detector network runs in int8.

    drone-agent quantize --data DIR --out W_int8.pt [--weights W.pt] [--frames 32] [--threads 2]

Calibrates the network (perception/quantize.py) on ``--frames`` frames spread evenly over the
data set's videos (use a training set, not the one you evaluate on), checks the int8 network
against the float one on one of them, and writes the checkpoint with its "int8" entry. Everything
else in the file (float weights, config, runtime, meta) is copied unchanged.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import torch
from tqdm import tqdm

from common.errors import ConfigError
from drone_agent.data.okutama import DataSet, read_frame
from drone_agent.perception.joint_pipeline import detector_part
from drone_agent.perception.pipeline import Perception, build_detector, file_sha256, load_state, read_checkpoint
from drone_agent.perception.quantize import int8_entry, quantise

log = logging.getLogger(__name__)


def add_arguments(p) -> None:
    p.add_argument("--weights", default=None, help="checkpoint to quantise (default: the shipped weights)")
    p.add_argument("--data", required=True, help="data set whose frames calibrate the int8 network (a training set)")
    p.add_argument("--out", required=True, help="checkpoint to write (the input file is not changed)")
    p.add_argument("--frames", type=int, default=32, help="calibration frames, spread over the videos")
    p.add_argument("--threads", type=int, default=2)


def calibration_frames(data: DataSet, n: int) -> list[Path]:
    """``n`` frame paths spread evenly over all of the data set's frames (video order)."""
    paths = [p for video in data.videos for p in video.frame_paths]
    if not paths:
        raise ConfigError(f"expected frames in {data.root}, got none")
    step = max(1, len(paths) // n)
    return paths[::step][:n]


def output_error(a: tuple, b: dict, names: tuple[str, ...]) -> dict:
    """{output: {"max_abs", "mean_abs", "mean_abs_float"}} of the int8 outputs ``a`` against the float ``b``."""
    return {k: {"max_abs": round(float((x - b[k]).abs().max()), 4), "mean_abs": round(float((x - b[k]).abs().mean()), 4),
                "mean_abs_float": round(float(b[k].abs().mean()), 4)} for k, x in zip(names, a)}


def main(args) -> int:
    if args.frames < 1:
        raise ConfigError(f"expected --frames >= 1, got {args.frames}")
    out = Path(args.out)
    ckpt, path = read_checkpoint(args.weights)
    if out.resolve() == path.resolve():
        raise ConfigError(f"expected --out to differ from the input checkpoint {path}")
    per = Perception.load(path, threads=args.threads, int8=False)
    per.trace = False  # the float reference below runs eagerly
    data = DataSet.open(args.data)
    frames = calibration_frames(data, args.frames)
    kind, state = detector_part(ckpt, str(path))  # per's network is fused: quantise an unfused copy
    net = build_detector(kind, ckpt["config"])
    load_state(net, state, str(path))
    t0 = time.time()
    inputs = [per.prepare(read_frame(f))[0].contiguous() for f in frames]
    quantised = quantise(net.eval(), tqdm(inputs, desc="calibrating", unit="frame"))
    with torch.inference_mode():
        error = output_error(quantised(inputs[0]), per.network(inputs[0]), net.OUTPUTS)
    ckpt["int8"] = int8_entry(net, quantised, {
        "data": str(Path(args.data).resolve()), "frames": len(frames), "source": str(path),
        "source_sha256": file_sha256(path), "error_on_first_frame": error, "wall_s": round(time.time() - t0, 1)})
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ckpt, out)
    log.info("wrote %s (%.1f MB): int8 network calibrated on %d frames of %s; against float on the first: %s",
             out, out.stat().st_size / 1e6, len(frames), args.data, error)
    return 0
