"""A tiled preview of synthetic frames with their labels drawn (docs/synth_sample.jpg).

    .venv/bin/python -m drone_agent.data.preview --out docs/synth_sample.jpg [--seed 0] [--t 4.0]

Picks two near-nadir and two oblique scenes among the streams seeded from --seed, renders each at
t seconds and draws the visible boxes (red; yellow when occluded) with track id and actions.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from drone_agent.data.synth import SceneStream, SynthFrame
from drone_agent.data.synth_cli import video_seed

_SHORT = {"Hand Shaking": "HandShk", "Pushing/Pulling": "Push"}


def annotate(frame: SynthFrame) -> np.ndarray:
    img = frame.image.copy()
    for lb in frame.labels:
        if lb.lost:
            continue
        x0, y0, x1, y1 = (int(round(v)) for v in lb.xyxy)
        colour = (0, 220, 255) if lb.occluded else (0, 0, 255)
        cv2.rectangle(img, (x0, y0), (x1, y1), colour, 1)
        text = f"{lb.track_id} " + "/".join(_SHORT.get(a, a) for a in lb.actions)
        cv2.putText(img, text, (x0, max(y0 - 3, 8)), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (255, 255, 255), 1, cv2.LINE_AA)
    p = frame.pose
    cv2.putText(img, f"alt {p.alt_m:.0f} m  pitch {p.pitch_deg:.0f} deg  hfov {p.hfov_deg:.0f} deg", (8, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def pick_streams(seed: int, size: tuple[int, int], want: int = 2, max_tries: int = 60) -> list[SceneStream]:
    nadir, oblique = [], []
    for i in range(max_tries):
        stream = SceneStream(video_seed(seed, i), size)
        pitch = stream.camera_pose(0.0).pitch_deg
        if pitch >= 78 and len(nadir) < want:
            nadir.append(stream)
        elif pitch <= 62 and len(oblique) < want:
            oblique.append(stream)
        if len(nadir) == want and len(oblique) == want:
            break
    return nadir + oblique


def render_preview(seed: int = 0, t_s: float = 4.0, size: tuple[int, int] = (960, 544), scale: float = 0.75) -> np.ndarray:
    tiles = []
    for stream in pick_streams(seed, size):
        frame = None
        for k in range(int(t_s * 10) + 1):
            frame = stream.advance_to(k / 10)
        tiles.append(cv2.resize(annotate(frame), None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA))
    while len(tiles) % 2:
        tiles.append(np.zeros_like(tiles[0]))
    return np.vstack([np.hstack(tiles[i:i + 2]) for i in range(0, len(tiles), 2)])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="tiled preview of synthetic frames with labels")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--t", type=float, default=4.0, help="time into each stream (s)")
    ap.add_argument("--quality", type=int, default=80)
    args = ap.parse_args(argv)
    img = render_preview(args.seed, args.t)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(args.out, img, [cv2.IMWRITE_JPEG_QUALITY, args.quality])
    print(f"wrote {args.out} ({Path(args.out).stat().st_size // 1024} KB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
