"""A 2 x 2 figure of what the default pipeline draws on one frame of each of four videos.

    .venv/bin/python scripts/detector_examples.py --data data/test --frame 30 --out docs/detector_examples.png

Each video runs from its first frame up to ``--frame`` so that tracks and actions are formed as
in the field; the annotated frames come from ``drone-agent detect``'s drawing code.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drone_agent.data.okutama import DataSet, read_frame  # noqa: E402
from drone_agent.detect import annotate, people_json  # noqa: E402
from drone_agent.perception.pipeline import Perception  # noqa: E402
from drone_agent.training.tiles import write_grid  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--weights", default=None)
    p.add_argument("--frame", type=int, default=30)
    p.add_argument("--videos", nargs="*", default=None, help="video names (default: the four with most people at --frame)")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    ds = DataSet.open(a.data, split="test")
    videos = [v for v in ds.videos if len(v.frame_paths) > a.frame]
    if a.videos:
        videos = [v for v in videos if v.name in a.videos]
    else:
        videos = sorted(videos, key=lambda v: -sum(not lb.lost for lb in v.labels.get(a.frame, ())))[:4]
    if not videos:
        raise SystemExit(f"detector_examples: no test video in {a.data} has a frame {a.frame}" + (f" among {a.videos}" if a.videos else ""))
    per = Perception.load(a.weights, threads=2)
    tiles = []
    for v in videos:
        per.reset()
        for f in range(a.frame + 1):
            frame = read_frame(v.frame_paths[f])
            det = per(frame)
        img = annotate(frame, people_json(det))
        cv2.putText(img, v.name, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
        tiles.append(cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA))
    write_grid(a.out, tiles, 2)
    print(f"wrote {a.out} ({', '.join(v.name for v in videos)}, frame {a.frame})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
