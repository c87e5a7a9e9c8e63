"""`drone-agent detect`: perception over an image, an image folder, a video, a camera or the
synthetic scene; annotated output in ``DIR`` plus ``DIR/detections.jsonl``.

Annotated output keeps the source's names: an image or image folder gives annotated images under
the same file names (the same extension, JPEG where OpenCV cannot write it); a video gives one
annotated video ``DIR/<video stem>.mp4`` at the source's frame rate; a camera, a stream or
``synthetic:SEED`` gives one video too (``camera0.mp4``, ``stream.mp4``, ``synthetic_7.mp4``).
Boxes and labels are drawn by drone_agent/annotate.py. ``--input-size`` and ``--tiles`` set the
network input size and tiled inference (drone_agent/inference.py) for frames much larger than the
network input.

One JSON line per frame::

    {"frame": int, "image": output file name in DIR or null (--no-images),
     "image_frame"?: int (the frame's index in the output video, video output only),
     "source": source file name or null (camera), "source_frame"?: int (video source only),
     "frame_wh": [W, H],
     "people": [{"xyxy": [x0, y0, x1, y1], "conf": float, "track"?: int,
                 "primary"?: name, "primary_id"?: int, "primary_conf"?: float, "primary_p"?: [float],
                 "secondary"?: name, "secondary_id"?: int, "secondary_conf"?: float, "secondary_p"?: [float]}]}

in the source's pixels; track and actions only where the model gives them (action names and ids
as in common/actions.py; ``secondary`` may be "none"). Faults are one line on stderr, exit 2
(3 for missing or invalid weights), found before the model runs where they can be.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from common.actions import PRIMARY, SECONDARY_WITH_NONE
from common.cli import EXIT_WEIGHTS, fail, positive_int, set_examples, unit_interval
from common.errors import ConfigError, SourceError, WeightsError
from common.naming import natural_key
from drone_agent import inference
from drone_agent.annotate import draw_people
from drone_agent.perception.types import Detections
from drone_agent.run import load_perception_factory

log = logging.getLogger(__name__)

PROG = "drone-agent detect"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
DEFAULT_FPS = 25.0  # a video or camera that states no usable rate
SYNTHETIC_FPS = 10.0
JPEG_QUALITY = 90
VIDEO_FOURCC = "mp4v"


def add_arguments(p: argparse.ArgumentParser) -> None:
    set_examples(p, [
        "drone-agent detect --source clip.mp4 --out runs/clip          # runs/clip/clip.mp4 + detections.jsonl",
        "drone-agent detect --source frames/ --out runs/frames --min-conf 0.5 --max-frames 100",
        "drone-agent detect --source 4k_clip.mp4 --out runs/4k --tiles 2x2 --tile-overlap 0.2",
    ])
    p.add_argument("--source", required=True, default=argparse.SUPPRESS, metavar="SRC",
                   help="image file, image folder, video file, camera index (0), stream URL or synthetic:SEED")
    p.add_argument("--weights", default=argparse.SUPPRESS, metavar="W",
                   help="on-board model file (drone-agent export) or torch checkpoint (.pt, training install); "
                        "default: the shipped drone_agent/weights/default.onnx.zip")
    p.add_argument("--out", required=True, default=argparse.SUPPRESS, metavar="DIR",
                   help="output folder: annotated images or video + detections.jsonl (made if missing)")
    p.add_argument("--max-frames", type=positive_int, default=argparse.SUPPRESS, metavar="N",
                   help="stop after N frames (default: all; a camera or synthetic:SEED runs until Ctrl-C)")
    p.add_argument("--min-conf", type=unit_interval, default=0.3, metavar="C",
                   help="people below this confidence (in [0, 1]) are left out")
    p.add_argument("--no-images", action="store_true", help="write detections.jsonl only")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (there is none when stderr is not a terminal)")
    p.add_argument("--threads", type=positive_int, default=2, metavar="N", help="CPU threads of the model")
    p.add_argument("--float", action="store_true", help="run the float network of weights that also hold an int8 one")
    inference.add_arguments(p)
    # a test hook (call MODULE:NAME like Perception.load instead of the real model), not for users
    p.add_argument("--perception-factory", default=argparse.SUPPRESS, metavar="MODULE:NAME", help=argparse.SUPPRESS)


# --------------------------------------------------------------------------- sources


@dataclass
class Source:
    """An opened frame source: what it is, how many frames it has (None: unknown or endless), its
    frame rate where it is a stream, and the output names its frames get."""

    spec: str
    kind: str  # "images", "video", "live" or "synthetic"
    files: list[Path] = field(default_factory=list)  # kind "images"
    out_names: dict[str, str] = field(default_factory=dict)  # image file name -> output image name
    video_out: str | None = None  # output video name (every kind but "images")
    fps: float = DEFAULT_FPS
    total: int | None = None
    _cap: object = None
    _reader: object = None

    def frames(self) -> Iterator[tuple[np.ndarray, str | None, int]]:
        """(BGR frame, source file name or None, index in the source file or stream). SourceError
        when the source fails; unreadable images of a folder are logged and skipped."""
        if self.kind == "images":
            yield from self._images()
        elif self.kind == "synthetic":
            for i in range(2**62):
                yield self._reader.read().image, None, i
        else:
            yield from self._capture()

    def _images(self):
        skipped = 0
        for f in self.files:
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                if len(self.files) == 1:
                    raise SourceError(f"expected a readable image, got {self.spec!r} that cannot be decoded")
                skipped += 1
                log.warning("skipping unreadable image %s (%d skipped so far)", f, skipped)
                continue
            yield img, f.name, 0
        if skipped == len(self.files):
            raise SourceError(f"expected readable images in {self.spec!r}, got {skipped} unreadable files")

    def _capture(self):
        live = self.kind == "live"
        name = Path(self.spec).name if not live else None
        i = 0
        while True:
            ok, img = self._cap.read()
            if not ok or img is None:
                if live:
                    raise SourceError(f"expected a frame from {self.spec!r}, got a failed read (device lost?)")
                return
            yield img, name, i
            i += 1

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        if self._reader is not None:
            self._reader.close()
            self._reader = None


def output_image_name(name: str, taken: set[str]) -> str:
    """The source file name where OpenCV can write its format, else the same stem as JPEG."""
    if cv2.haveImageWriter(name):
        return name
    jpg = Path(name).stem + ".jpg"
    return jpg if jpg not in taken else name + ".jpg"


def open_source(spec: str) -> Source:
    """The opened source of a spec; SourceError when it is missing, empty or cannot be opened."""
    from drone_agent.sources import SYNTHETIC_PREFIX, parse_synthetic_seed

    if not spec:
        raise SourceError("expected --source to name an image, folder, video, camera index or synthetic:SEED, got ''")
    seed = parse_synthetic_seed(spec)
    if seed is not None:
        return _open_synthetic(seed, SYNTHETIC_PREFIX)
    if spec.isdigit() or "://" in spec or spec.startswith("/dev/"):
        if spec.isdigit():
            video_out = f"camera{int(spec)}.mp4"
        elif spec.startswith("/dev/"):
            video_out = f"{Path(spec).name or 'camera'}.mp4"
        else:
            video_out = "stream.mp4"
        cap = _open_capture(int(spec) if spec.isdigit() else spec,
                            f"expected an openable camera or stream, got {spec!r} that cannot be opened")
        return Source(spec, "live", video_out=video_out, fps=_fps(cap), _cap=cap)
    path = Path(spec)
    if path.is_dir():
        files = sorted((f for f in path.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES), key=natural_key)
        if not files:
            raise SourceError(f"expected image files ({', '.join(IMAGE_SUFFIXES)}) in {spec!r}, got none")
        return _image_source(spec, files)
    if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
        return _image_source(spec, [path])
    if path.is_file():
        cap = _open_capture(str(path), f"expected a video file OpenCV can open or an image ({', '.join(IMAGE_SUFFIXES)}), "
                                       f"got {spec!r} that cannot be opened as a video")
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        return Source(spec, "video", video_out=f"{path.stem}.mp4", fps=_fps(cap), total=count if count > 0 else None, _cap=cap)
    if path.exists():
        raise SourceError(f"expected an image, folder or video file, got {spec!r} that is neither a file nor a folder")
    raise SourceError(
        f"expected an existing image, image folder or video file (or a camera index, stream URL or synthetic:SEED), "
        f"got {spec!r} that does not exist"
    )


def _image_source(spec: str, files: list[Path]) -> Source:
    names: dict[str, str] = {}
    taken = {f.name for f in files}
    for f in files:
        names[f.name] = output_image_name(f.name, taken)
        taken.add(names[f.name])
    return Source(spec, "images", files=files, out_names=names, total=len(files))


def _open_synthetic(seed: int, prefix: str) -> Source:
    from drone_agent.sources import make_reader

    step = iter(range(2**62))  # the scene at frame k is the scene at k / fps seconds: the same frames every run
    reader = make_reader(f"{prefix}{seed}", fps=SYNTHETIC_FPS, epoch_s=0.0, clock=lambda: next(step) / SYNTHETIC_FPS)
    reader.open()
    return Source(f"{prefix}{seed}", "synthetic", video_out=f"synthetic_{seed}.mp4", fps=SYNTHETIC_FPS, _reader=reader)


def _open_capture(target, message: str):
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)  # no backend warnings: one line of ours
    try:
        cap = cv2.VideoCapture(target)
        opened = cap.isOpened()
    finally:
        cv2.utils.logging.setLogLevel(level)
    if not opened:
        cap.release()
        raise SourceError(message)
    return cap


def _fps(cap) -> float:
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    return fps if math.isfinite(fps) and 1.0 <= fps <= 240.0 else DEFAULT_FPS


# --------------------------------------------------------------------------- output


def check_out_dir(out: Path) -> None:
    """ConfigError unless ``out`` is or can become a writable folder; makes nothing."""
    for parent in (out, *out.parents):
        if parent.exists() and not parent.is_dir():
            what = "is a file" if parent == out else f"is under {parent}, which is a file"
            raise ConfigError(f"expected --out to be a folder, got {out} that {what}")
        if parent.exists():
            if not os.access(parent, os.W_OK | os.X_OK):
                raise ConfigError(f"expected a writable --out folder, got {out}: no write permission in {parent}")
            return


def check_no_overwrite(source: Source, out: Path) -> None:
    """ConfigError where an output file would replace a source file (same folder, same name)."""
    pairs = [(f, out / source.out_names[f.name]) for f in source.files]
    if source.kind == "video":
        pairs.append((Path(source.spec), out / source.video_out))
    for src, dst in pairs:
        if dst.exists() and os.path.samefile(src, dst):
            raise ConfigError(f"expected an --out folder that is not the source's own folder, got {out}: "
                              f"annotated output keeps the source names and would overwrite {src}")


class Sink:
    """Writes annotated frames: one image per source image, or one video for a stream."""

    def __init__(self, out: Path, source: Source):
        self.out = out
        self.source = source
        self.writer = None
        self.size: tuple[int, int] | None = None
        self.frames = 0

    def write(self, img: np.ndarray, src_name: str | None) -> dict:
        """The frame's output fields of detections.jsonl (``image``, ``image_frame`` for video)."""
        if self.source.kind == "images":
            name = self.source.out_names[src_name]
            params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if name.lower().endswith((".jpg", ".jpeg")) else []
            if not cv2.imwrite(str(self.out / name), img, params):
                raise ConfigError(f"expected to write {self.out / name}, got a failed write")
            return {"image": name}
        if self.writer is None:
            path = self.out / self.source.video_out
            h, w = img.shape[:2]
            self.writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*VIDEO_FOURCC), self.source.fps, (w, h))
            if not self.writer.isOpened():
                raise ConfigError(f"expected to write the video {path} ({VIDEO_FOURCC}), got a writer that cannot open it")
            self.size = (w, h)
        if (img.shape[1], img.shape[0]) != self.size:  # a stream that changed size: keep one video size
            img = cv2.resize(img, self.size)
        self.writer.write(img)
        self.frames += 1
        return {"image": self.source.video_out, "image_frame": self.frames - 1}

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()
            self.writer = None


# --------------------------------------------------------------------------- detections.jsonl


def people_json(det: Detections) -> list[dict]:
    out = []
    for i in range(len(det)):
        p: dict = {"xyxy": [round(float(v), 1) for v in det.xyxy[i]], "conf": round(float(det.conf[i]), 4)}
        if det.track is not None and det.track[i] >= 0:
            p["track"] = int(det.track[i])
        for key, probs, names in (("primary", det.primary_p, PRIMARY), ("secondary", det.secondary_p, SECONDARY_WITH_NONE)):
            if probs is None:
                continue
            k = int(np.argmax(probs[i]))
            p[key] = names[k] if k < len(names) else str(k)
            p[f"{key}_id"] = k
            p[f"{key}_conf"] = round(float(probs[i][k]), 4)
            p[f"{key}_p"] = [round(float(v), 4) for v in probs[i]]
        out.append(p)
    return out


# --------------------------------------------------------------------------- main


def _progress(source: Source, args):
    try:
        from tqdm import tqdm
    except ModuleNotFoundError:  # the on-board install has no tqdm: no bar
        return _NoBar()

    total = source.total if args.max_frames is None else min(source.total or args.max_frames, args.max_frames)
    enabled = not args.no_progress and sys.stderr.isatty()
    return tqdm(total=total, unit="frame", desc="detect", file=sys.stderr, disable=not enabled, dynamic_ncols=True)


def main(args) -> int:
    for name in ("weights", "max_frames", "perception_factory"):  # optional, not shown as "default: None"
        if not hasattr(args, name):
            setattr(args, name, None)
    out = Path(args.out)
    try:
        options = inference.load_options(args.input_wh, args.tiles, args.tile_overlap, args.provider, args.yolo,
                                         args.person_class)
        factory = load_perception_factory(args.perception_factory)
        check_out_dir(out)
        source = open_source(args.source)
    except (SourceError, ConfigError) as exc:
        return fail(PROG, exc)
    try:
        return _run(args, out, source, factory, options)
    finally:
        source.close()


def _run(args, out: Path, source: Source, factory: Callable, options: dict) -> int:
    try:
        if not args.no_images:
            check_no_overwrite(source, out)
        frames = source.frames()
        first = next(frames, None)  # an unreadable source fails before the model loads and anything is written
        if first is None:
            raise SourceError(f"expected at least one frame from {args.source!r}, got none")
    except (SourceError, ConfigError) as exc:
        return fail(PROG, exc)
    try:
        perception = factory(args.weights, threads=args.threads, **({"int8": False} if args.float else {}), **options)
    except WeightsError as exc:
        return fail(PROG, exc, EXIT_WEIGHTS)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return fail(PROG, f"expected a writable --out folder, got {out} ({exc.strerror or exc})")
    sink = None if args.no_images else Sink(out, source)
    n = people_total = 0
    bar = _progress(source, args)
    redirect = nullcontext()
    if not bar.disable:  # log lines above the bar, not through it
        from tqdm.contrib.logging import logging_redirect_tqdm

        redirect = logging_redirect_tqdm()
    try:
        with open(out / "detections.jsonl", "w", encoding="utf-8") as jf, redirect:
            for frame, name, index in _chain(first, frames):
                det = perception(frame)
                det = det.select(det.conf >= args.min_conf)
                people = people_json(det)
                line: dict = {"frame": n, "image": None}
                if sink is not None:
                    line.update(sink.write(draw_people(frame, people), name))
                line["source"] = name
                if source.kind == "video":
                    line["source_frame"] = index
                h, w = frame.shape[:2]
                line.update(frame_wh=[w, h], people=people)
                jf.write(json.dumps(line) + "\n")
                n += 1
                people_total += len(people)
                bar.update(1)
                if args.max_frames is not None and n >= args.max_frames:
                    break
    except (SourceError, ConfigError) as exc:
        return fail(PROG, f"{exc} (after {n} frames)")
    except KeyboardInterrupt:
        log.info("interrupted after %d frames", n)
    finally:
        bar.close()
        if sink is not None:
            sink.close()
    written = "" if sink is None or source.kind == "images" else f" and {out / source.video_out}"
    print(f"wrote {n} frames, {people_total} people to {out / 'detections.jsonl'}{written} "
          f"(model {getattr(perception, 'model_id', 'unknown')})")
    return 0


class _NoBar:
    disable = True

    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _chain(first, rest):
    yield first
    yield from rest
