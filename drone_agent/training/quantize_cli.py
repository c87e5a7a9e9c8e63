"""`drone-agent quantize`: a copy of a checkpoint whose detector network runs in int8.

    drone-agent quantize --data DIR --out W_int8.pt [--weights W.pt] [--frames 32] [--threads 2]

Calibrates the network (perception/quantize.py) on ``--frames`` frames spread evenly over the
data set's videos (use a training set, not the one you evaluate on), checks the int8 network
against the float one on one of them, and writes the checkpoint with its "int8" entry. Everything
else in the file (float weights, config, runtime, meta) is copied unchanged.

The output path, the data set and the checkpoint are checked before anything loads: an error is
one line on stderr, exit 2 (3 for weights missing or invalid).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import torch
from tqdm import tqdm

from common.cli import EXIT_RUNTIME, EXIT_USAGE, EXIT_WEIGHTS, ensure_writable_file, fail, positive_int, set_examples
from common.errors import ConfigError, DataSetError, LabelFormatError, WeightsError
from drone_agent.data.okutama import DataSet, read_frame
from drone_agent.perception.pipeline import Perception, build_detector, detector_part, file_sha256, load_state, read_checkpoint
from drone_agent.perception.quantize import int8_entry, quantise

log = logging.getLogger(__name__)


PROG = "drone-agent quantize"
EXAMPLES = (
    "drone-agent quantize --data data/synth --out weights_int8.pt",
    "drone-agent quantize --weights runs/joint.pt --data data/okutama_train --out runs/joint_int8.pt --frames 64",
)


def add_arguments(p) -> None:
    set_examples(p, EXAMPLES)
    p.add_argument("--weights", default=None, help="checkpoint to quantise; none given: the shipped weights")
    p.add_argument("--data", required=True, metavar="DIR",
                   help="data set whose frames calibrate the int8 network (a training set)")
    p.add_argument("--out", required=True, metavar="FILE.pt", help="checkpoint to write (the input file is not changed)")
    p.add_argument("--frames", type=positive_int, default=32, help="calibration frames, spread over the videos")
    p.add_argument("--threads", type=positive_int, default=2, help="torch threads")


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
    out = Path(args.out)
    try:
        ensure_writable_file(out, "checkpoint file")
        if args.weights is not None and out.resolve() == Path(args.weights).resolve():
            raise ConfigError(f"expected --out to differ from the input checkpoint {args.weights}")
        data = DataSet.open(args.data)
        frames = calibration_frames(data, args.frames)
    except (ConfigError, DataSetError, LabelFormatError) as exc:
        return fail(PROG, exc, EXIT_USAGE)
    try:
        ckpt, path = read_checkpoint(args.weights)
    except WeightsError as exc:
        return fail(PROG, exc, EXIT_WEIGHTS)
    if out.resolve() == path.resolve():  # the shipped default
        return fail(PROG, f"expected --out to differ from the input checkpoint {path}", EXIT_USAGE)
    try:
        return _quantize(args, out, ckpt, path, frames)
    except WeightsError as exc:
        return fail(PROG, exc, EXIT_WEIGHTS)
    except (ConfigError, DataSetError) as exc:
        return fail(PROG, exc, EXIT_USAGE)
    except OSError as exc:
        return fail(PROG, f"expected to write {out}, got {exc}", EXIT_RUNTIME)


def _quantize(args, out: Path, ckpt: dict, path: Path, frames: list[Path]) -> int:
    per = Perception.load(path, threads=args.threads, int8=False)
    per.trace = False  # the float reference below runs eagerly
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
