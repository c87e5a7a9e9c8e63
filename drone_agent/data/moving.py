"""People in a fixed camera's video, labelled by background subtraction: real frames for the
detector stage.

A camera that does not move sees its empty scene in the per-pixel median of its frames (anyone who
walks through is somewhere else most of the time). What differs from that plate, in colour or in
brightness, is what moves: on a footpath, people. Each frame's difference mask is cleaned
(opening, closing), its connected regions become boxes, and a region much wider than a standing
person (people walking side by side) is cut at the emptiest columns into person-wide parts. The
boxes are tight on the body, the synthetic sets' convention, shadows left out where they are
faint. What this cannot label: someone who stands still for most of the video (in the plate),
people one behind the other (one tall box), anything that moves and is not a person. It is
training data with some label noise, to be looked at (`sheet`) before it is trained on.

Written in the synthetic sets' layout (``Frames/<video>/<n>.jpg``, ``Labels/MultiActionLabels/
<W>x<H>/<video>.txt`` with no actions, ``manifest.json`` declaring it a train video), so the detector
stage reads it as any other set (``drone-agent train --extra-data DIR``).
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from common.errors import DataSetError
from drone_agent.data.okutama import MANIFEST_NAME, make_label, write_label_file

log = logging.getLogger(__name__)

GENERATOR = "drone-agent label-video"
VERSION = "1.0"


@dataclass(frozen=True)
class MovingSettings:
    threshold: float = 28.0  # Lab distance from the plate (0.6 x lightness + both colour axes)
    min_area: int = 150  # pixels of a region kept as a person
    min_height: int = 25  # pixels
    person_aspect: float = 0.42  # width / height of one standing person, for cutting groups


def read_video(path: str | Path, every: int = 1, max_frames: int | None = None) -> list[np.ndarray]:
    """Every ``every``-th frame of a video file (BGR); DataSetError if it yields none."""
    cap = cv2.VideoCapture(str(path))
    frames: list[np.ndarray] = []
    i = 0
    try:
        while max_frames is None or len(frames) < max_frames:
            ok, frame = cap.read()
            if not ok:
                break
            if i % every == 0:
                frames.append(frame)
            i += 1
    finally:
        cap.release()
    if not frames:
        raise DataSetError(f"expected a readable video at {path}, got no frames")
    return frames


def background_plate(frames: list[np.ndarray], samples: int = 265) -> np.ndarray:
    """The per-pixel median of up to ``samples`` frames spread over the video."""
    pick = np.linspace(0, len(frames) - 1, min(samples, len(frames))).round().astype(int)
    return np.median(np.stack([frames[i] for i in pick]), axis=0).astype(np.uint8)


def _lab(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2LAB).astype(np.int16)


def _split_columns(region: np.ndarray, parts: int) -> list[int]:
    """Cut positions (0 and width included) of a region mask into ``parts``, each cut at the
    emptiest column near its even position."""
    w = region.shape[1]
    profile = region.sum(axis=0)
    cuts = [0]
    reach = max(2, w // (3 * parts))
    for q in range(1, parts):
        even = w * q // parts
        lo, hi = max(cuts[-1] + 3, even - reach), min(w - 3, even + reach)
        cuts.append(lo + int(np.argmin(profile[lo:hi])) if hi > lo else even)
    cuts.append(w)
    return cuts


def moving_boxes(frame: np.ndarray, plate_lab: np.ndarray, settings: MovingSettings = MovingSettings()) -> np.ndarray:
    """(N, 4) float32 xyxy boxes of what moves in ``frame`` against the plate (``_lab`` of it)."""
    d = np.abs(_lab(frame) - plate_lab)
    mask = (0.6 * d[..., 0] + d[..., 1] + d[..., 2] > settings.threshold).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3)))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7)))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask)
    boxes = []
    for j in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[j])
        if area < settings.min_area or h < settings.min_height:
            continue
        region = labels[y:y + h, x:x + w] == j
        parts = int(round(w / (settings.person_aspect * h)))
        cuts = _split_columns(region, parts) if parts >= 2 else [0, w]
        for a, b in zip(cuts[:-1], cuts[1:]):
            part = region[:, a:b]
            rows, cols = np.flatnonzero(part.any(axis=1)), np.flatnonzero(part.any(axis=0))
            if len(rows) < settings.min_height or part.sum() < settings.min_area * 0.8:
                continue
            boxes.append((x + a + cols[0], y + rows[0], x + a + cols[-1] + 1, y + rows[-1] + 1))
    return np.asarray(boxes, np.float32).reshape(-1, 4)


def contact_sheet(frames: list[np.ndarray], labels, n: int = 6, cols: int = 3) -> np.ndarray:
    """``n`` frames spread over the video with their boxes drawn, half size, ``cols`` a row."""
    pick = np.linspace(0, len(frames) - 1, n).round().astype(int)
    tiles = []
    for i in pick:
        img = frames[i].copy()
        for lb in labels:
            if lb.frame == i:
                x0, y0, x1, y1 = (int(round(v)) for v in lb.xyxy)
                cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 255), 2)
        tiles.append(cv2.resize(img, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA))
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % cols)
    return np.vstack([np.hstack(tiles[r:r + cols]) for r in range(0, len(tiles), cols)])


def label_video(video: str | Path, out: str | Path, every: int = 2, settings: MovingSettings = MovingSettings(),
                test_fraction: float = 0.0, jpeg_quality: int = 92, max_frames: int | None = None) -> dict:
    """Write the set of one video under ``out``; returns its manifest. The last ``test_fraction``
    of the frames form a test video of their own (``<stem>-test``), the rest the train video."""
    video, out = Path(video), Path(out)
    if not 0.0 <= test_fraction < 1.0:
        raise DataSetError(f"expected a test fraction in [0, 1), got {test_fraction}")
    frames = read_video(video, every=every, max_frames=max_frames)
    plate = background_plate(frames)
    plate_lab = _lab(plate)
    h, w = frames[0].shape[:2]
    n_test = int(round(len(frames) * test_fraction))
    parts = [(f"{video.stem}-train" if n_test else video.stem, "train", frames[:len(frames) - n_test])]
    if n_test:
        parts.append((f"{video.stem}-test", "test", frames[len(frames) - n_test:]))
    entries = []
    for name, _, part in parts:
        frame_dir = out / "Frames" / name
        frame_dir.mkdir(parents=True, exist_ok=True)
        labels = []
        for i, frame in enumerate(part):
            cv2.imwrite(str(frame_dir / f"{i}.jpg"), frame, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            labels += [make_label(k, tuple(b), i, ()) for k, b in enumerate(moving_boxes(frame, plate_lab, settings))]
        write_label_file(out / "Labels" / "MultiActionLabels" / f"{w}x{h}" / f"{name}.txt", labels)
        cv2.imwrite(str(out / f"{name}_sheet.jpg"), contact_sheet(part, labels))
        entries.append({"name": name, "frames": len(part), "boxes": len(labels)})
    cv2.imwrite(str(out / f"{video.stem}_plate.jpg"), plate)
    manifest = {
        "generator": GENERATOR, "version": VERSION,
        "parameters": {"size": [w, h], "every": every, "test_fraction": test_fraction, **asdict(settings)},
        "source": str(video), "split": {name: split for name, split, _ in parts}, "videos": entries,
    }
    (out / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1), encoding="utf-8")
    log.info("%s: %s -> %s", video, ", ".join(f"{e['name']} {e['frames']} frames {e['boxes']} boxes" for e in entries), out)
    return manifest


# --------------------------------------------------------------------------- drone-agent label-video

PROG = "drone-agent label-video"


def add_arguments(parser) -> None:
    from common.cli import positive_int, set_examples

    set_examples(parser, ["drone-agent label-video --video vtest.avi --out data/real-vtest",
                          "drone-agent train --data data/photo-train --extra-data data/real-vtest --extra-repeat 2 ..."])
    parser.add_argument("--video", required=True, help="a video of a camera that does not move")
    parser.add_argument("--out", required=True, help="directory of the data set to write")
    parser.add_argument("--every", type=positive_int, default=2, help="keep every N-th frame")
    parser.add_argument("--max-frames", type=positive_int, default=None, help="stop after this many kept frames")
    parser.add_argument("--test-fraction", type=float, default=0.0,
                        help="the video's last fraction of frames becomes a test video (for `evaluate`) left out of training")
    parser.add_argument("--threshold", type=float, default=MovingSettings.threshold,
                        help="colour distance from the empty scene that counts as moving")
    parser.add_argument("--min-height", type=positive_int, default=MovingSettings.min_height, help="pixels")


def main(args) -> int:
    from common.cli import EXIT_RUNTIME, fail

    settings = MovingSettings(threshold=args.threshold, min_height=args.min_height)
    try:
        m = label_video(args.video, args.out, every=args.every, settings=settings, test_fraction=args.test_fraction,
                        max_frames=args.max_frames)
    except DataSetError as exc:
        return fail(PROG, exc)
    except OSError as exc:
        return fail(PROG, f"expected to write {args.out}, got {exc.strerror or exc}", EXIT_RUNTIME)
    for v in m["videos"]:
        print(f"wrote {v['name']}: {v['frames']} frames, {v['boxes']} people boxes ({m['split'][v['name']]}; "
              f"look at {args.out}/{v['name']}_sheet.jpg)")
    return 0
