"""`drone-agent detect`: perception over a video, image folder, image or camera; annotated JPEGs
and ``DIR/detections.jsonl``.

One JSON line per frame: ``{"frame": int, "image": annotated file name in DIR or null,
"source": source image file name or null, "frame_wh": [W, H], "people": [{"xyxy": [x0, y0, x1, y1],
"conf": float, "track"?, "primary"?, "secondary"?, "primary_p"?, "secondary_p"?}]}`` in the
source's pixels (track and actions only where the model gives them). Exit 2 with a clear
message on a missing / unreadable source or bad weights.
"""

from __future__ import annotations

from common.naming import natural_key
import json
import logging
import sys
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from common.actions import PRIMARY, SECONDARY_WITH_NONE
from common.errors import SourceError, WeightsError
from drone_agent.perception.types import Detections

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
BOX_BGR = (0, 255, 255)


def add_arguments(p) -> None:
    p.add_argument("--source", required=True, help="video file, image folder, image file or camera index")
    p.add_argument("--weights", default=None, help="checkpoint (default: the shipped weights)")
    p.add_argument("--out", required=True, help="output folder: annotated frames + detections.jsonl")
    p.add_argument("--max-frames", type=int, default=None, help="stop after N frames (needed for an endless camera)")
    p.add_argument("--min-conf", type=float, default=0.3, help="people below this confidence are left out")
    p.add_argument("--no-images", action="store_true", help="write detections.jsonl only")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--float", action="store_true", help="run the float network of weights that also hold an int8 one")


def iter_frames(source: str) -> Iterator[tuple[np.ndarray, str | None]]:
    """(BGR frame, source file name or None) of an image, a folder (sorted by name; unreadable
    files are logged and skipped), a video or a camera index; SourceError if it cannot be read."""
    path = Path(source)
    if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise SourceError(f"expected a readable image, got {source!r} that cannot be decoded")
        yield img, path.name
        return
    if path.is_dir():
        files = sorted((p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES), key=natural_key)
        if not files:
            raise SourceError(f"expected image files ({', '.join(IMAGE_SUFFIXES)}) in {source!r}, got none")
        skipped = 0
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                skipped += 1
                log.warning("skipping unreadable image %s (%d skipped so far)", f, skipped)
                continue
            yield img, f.name
        if skipped == len(files):
            raise SourceError(f"expected readable images in {source!r}, got {skipped} unreadable files")
        return
    from drone_agent.sources import make_reader  # video file or camera (cv2 capture lives there)

    reader = make_reader(source)
    reader.open()
    try:
        while (frame := reader.read()) is not None:
            yield frame.image, None
    finally:
        reader.close()


def people_json(det: Detections) -> list[dict]:
    out = []
    for i in range(len(det)):
        p: dict = {"xyxy": [round(float(v), 1) for v in det.xyxy[i]], "conf": round(float(det.conf[i]), 4)}
        if det.track is not None and det.track[i] >= 0:
            p["track"] = int(det.track[i])
        if det.primary_p is not None:
            p["primary"] = int(np.argmax(det.primary_p[i]))
            p["primary_p"] = [round(float(v), 4) for v in det.primary_p[i]]
        if det.secondary_p is not None:
            p["secondary"] = int(np.argmax(det.secondary_p[i]))
            p["secondary_p"] = [round(float(v), 4) for v in det.secondary_p[i]]
        out.append(p)
    return out


def annotate(frame: np.ndarray, people: list[dict]) -> np.ndarray:
    img = frame.copy()
    for p in people:
        x0, y0, x1, y1 = (int(round(v)) for v in p["xyxy"])
        cv2.rectangle(img, (x0, y0), (x1, y1), BOX_BGR, 1)
        text = f"{p['conf']:.2f}"
        if "track" in p:
            text = f"#{p['track']} " + text
        if "primary" in p:
            text += f" {PRIMARY[p['primary']]}"
        if "secondary" in p and SECONDARY_WITH_NONE[p["secondary"]] != "none":
            text += f"+{SECONDARY_WITH_NONE[p['secondary']]}"
        cv2.putText(img, text, (x0, max(y0 - 3, 8)), cv2.FONT_HERSHEY_SIMPLEX, 0.35, BOX_BGR, 1, cv2.LINE_AA)
    return img


def main(args) -> int:
    from drone_agent.perception.pipeline import Perception

    if args.max_frames is not None and args.max_frames < 1:
        print(f"drone-agent detect: expected --max-frames >= 1, got {args.max_frames}", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        perception = Perception.load(args.weights, threads=args.threads, int8=not args.float)
        frames = iter_frames(args.source)
        first = next(frames, None)  # fail on an unreadable source before writing anything
        if first is None:
            raise SourceError(f"expected at least one frame from {args.source!r}, got none")
    except (SourceError, WeightsError) as exc:
        print(f"drone-agent detect: {exc}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    n = 0
    people_total = 0
    with open(out / "detections.jsonl", "w", encoding="utf-8") as jf:
        try:
            for frame, name in _chain(first, frames):
                det = perception(frame)
                det = det.select(det.conf >= args.min_conf)
                people = people_json(det)
                image = None
                if not args.no_images:
                    image = f"{n:06d}.jpg"
                    cv2.imwrite(str(out / image), annotate(frame, people), [cv2.IMWRITE_JPEG_QUALITY, 90])
                h, w = frame.shape[:2]
                jf.write(json.dumps({"frame": n, "image": image, "source": name, "frame_wh": [w, h], "people": people}) + "\n")
                n += 1
                people_total += len(people)
                if args.max_frames is not None and n >= args.max_frames:
                    break
        except SourceError as exc:
            print(f"drone-agent detect: {exc} (after {n} frames)", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            log.info("interrupted after %d frames", n)
    print(f"wrote {n} frames, {people_total} people to {out / 'detections.jsonl'} (model {perception.model_id})")
    return 0


def _chain(first, rest):
    yield first
    yield from rest
