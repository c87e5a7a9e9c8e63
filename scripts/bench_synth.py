"""Speed of the synthetic data set generator on one core, JPEG writing included.

    .venv/bin/python scripts/bench_synth.py [--videos 4] [--frames 50] [--size 960x544] [--seed 0]

Prints frames/s of `drone-agent synth` work (scene set-up, rendering, JPEG encoding and writing,
labels, poses) with OpenCV limited to one thread, and the machine's load average for context.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402

from drone_agent.data.synth_cli import generate, parse_size  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", type=int, default=4)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--size", default="960x544")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    size = parse_size(args.size)
    with tempfile.TemporaryDirectory() as out:
        cpu0, t0 = time.process_time(), time.perf_counter()
        generate(out, args.videos, args.frames, args.seed, size, show_progress=False)
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - t0
    n = args.videos * args.frames
    print(f"{n} frames at {size[0]}x{size[1]}: {n / wall:.1f} frames/s wall, {n / cpu:.1f} frames/s per CPU-second "
          f"(load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
