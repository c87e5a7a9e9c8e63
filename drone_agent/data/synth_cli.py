"""`drone-agent synth`: write a synthetic aerial data set in the Okutama-Action layout.

    drone-agent synth --out DIR --videos N --frames F --seed S [--size WxH] [--split auto|train|test]
                      [--fps 10] [--workers K] [--backgrounds DIR [--hold-out NAME,...] [--procedural F]]

``--backgrounds DIR``: real aerial photos of terrain without people (DIR/<place>/*.jpg) as the
ground of each video, one photo per video drawn from the seed; ``--hold-out`` names places whose
photos only test videos stand on (and test videos only on them), so a test set's ground is
unseen in training; ``--procedural`` is the fraction of videos on procedural ground.

Bad arguments and an output folder that cannot be written are one line on stderr, exit 2,
before anything is rendered.

Layout (docs/CONTRACTS.md): DIR/Frames/<video>/<k>.jpg, DIR/Labels/{MultiActionLabels,
SingleActionTrackingLabels}/<W>x<H>/<video>.txt, DIR/Poses/<video>.jsonl, DIR/manifest.json
(written last: a set without a manifest is incomplete). Video i is rendered by
SceneStream(video_seed(S, i)) at t = k / fps; the same seed gives identical files.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from common.actions import SECONDARY_NONE_INDEX, primary_index
from common.cli import EXIT_RUNTIME, ensure_writable_dir, fail, non_negative_int, positive_float, positive_int, set_examples, unit_interval
from common.errors import ConfigError
from drone_agent.data.okutama import LABEL_SETS, MANIFEST_NAME, PersonLabel, make_label, write_label_file
from drone_agent.data.synth import GENERATOR_VERSION, SceneStream

log = logging.getLogger(__name__)

GENERATOR_NAME = "drone-fleet-synth"
DEFAULT_SIZE = (960, 544)
DEFAULT_FPS = 10.0


@dataclass(frozen=True, slots=True)
class SynthJob:
    out: Path
    name: str
    seed: int
    frames: int
    size: tuple[int, int]
    fps: float
    background: str | None = None  # ground photo (None: procedural ground)


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"expected a size WxH like 960x544, got {text!r}") from None
    if w < 64 or h < 64 or w > 8192 or h > 8192:
        raise ConfigError(f"expected a size between 64x64 and 8192x8192, got {text!r}")
    return w, h


def video_seed(seed: int, index: int) -> int:
    """The SceneStream seed of video `index` of a data set generated with `seed`."""
    return int(np.random.SeedSequence([int(seed), int(index), 0x51D]).generate_state(1)[0])


def video_name(index: int) -> str:
    return f"synth.{index:04d}"


def video_split(index: int, mode: str) -> str:
    if mode == "auto":
        return "test" if index % 5 == 4 else "train"
    return mode


def single_action(label: PersonLabel) -> PersonLabel:
    """The SingleActionTrackingLabels line: one action (the secondary if any, else the primary)."""
    if label.secondary != SECONDARY_NONE_INDEX:
        keep = tuple(a for a in label.actions if primary_index(a) is None)
    else:
        keep = label.actions
    return make_label(label.track_id, label.xyxy, label.frame, keep[:1], label.lost, label.occluded, label.generated)


def pose_record(k: int, frame) -> dict:
    p = frame.pose
    return {
        "frame": k,
        "east_m": p.east_m,
        "north_m": p.north_m,
        "alt_m": p.alt_m,
        "heading_deg": p.heading_deg,
        "pitch_deg": p.pitch_deg,
        "roll_deg": p.roll_deg,
        "hfov_deg": p.hfov_deg,
        "width": p.width,
        "height": p.height,
        "origin_lat_deg": frame.origin_lat_deg,
        "origin_lon_deg": frame.origin_lon_deg,
        "stamp_s": frame.stamp_s,
        "people": [{"track": t, "east_m": en[0], "north_m": en[1]} for t, en in sorted(frame.ground_en.items())],
    }


def render_video(job: SynthJob, progress=None) -> dict:
    """Render and write one video (OpenCV on one thread meanwhile); returns its manifest entry."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return _render_video(job, progress)
    finally:
        cv2.setNumThreads(threads)


def _render_video(job: SynthJob, progress) -> dict:
    photo = None
    if job.background is not None:
        photo = cv2.imread(job.background, cv2.IMREAD_COLOR)
        if photo is None:
            raise ConfigError(f"expected a readable background photo at {job.background}, got none")
    stream = SceneStream(job.seed, job.size, jpeg_roundtrip=False, ground_photo=photo)
    quality = stream.look.jpeg_quality
    frame_dir = job.out / "Frames" / job.name
    frame_dir.mkdir(parents=True, exist_ok=True)
    labels: list[PersonLabel] = []
    poses: list[str] = []
    for k in range(job.frames):
        frame = stream.advance_to(k / job.fps)
        ok, buf = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise ConfigError(f"expected JPEG encoding of frame {k} to succeed, got failure")
        (frame_dir / f"{k}.jpg").write_bytes(buf.tobytes())
        labels.extend(frame.labels)
        poses.append(json.dumps(pose_record(k, frame), separators=(",", ":")))
        if progress is not None:
            progress(1)
    res = f"{job.size[0]}x{job.size[1]}"
    write_label_file(job.out / "Labels" / "MultiActionLabels" / res / f"{job.name}.txt", labels)
    write_label_file(job.out / "Labels" / "SingleActionTrackingLabels" / res / f"{job.name}.txt", [single_action(lb) for lb in labels])
    poses_path = job.out / "Poses" / f"{job.name}.jsonl"
    poses_path.parent.mkdir(parents=True, exist_ok=True)
    poses_path.write_text("\n".join(poses) + ("\n" if poses else ""), encoding="utf-8")
    visible = [lb for lb in labels if not lb.lost]
    return {"name": job.name, "seed": job.seed, "frames": job.frames, "jpeg_quality": quality,
            "boxes": len(visible), "tracks": len({lb.track_id for lb in labels}), "background": job.background}


def _render_job(job: SynthJob) -> dict:
    return render_video(job)


def background_photos(root: Path) -> dict[str, list[str]]:
    """{place: sorted photo paths} of a backgrounds folder (DIR/<place>/*.jpg|png; photos directly in DIR form place ".")."""
    root = Path(root)
    if not root.is_dir():
        raise ConfigError(f"expected a folder of background photos at {root}, got none")
    places: dict[str, list[str]] = {}
    for path in sorted(root.rglob("*")):
        if path.suffix.lower() in (".jpg", ".jpeg", ".png") and path.is_file():
            places.setdefault(str(path.parent.relative_to(root)), []).append(str(path))
    if not places:
        raise ConfigError(f"expected .jpg or .png photos under {root}, got none")
    return places


def assign_backgrounds(seed: int, splits: list[str], places: dict[str, list[str]], hold_out: tuple[str, ...],
                       procedural: float) -> list[str | None]:
    """The ground photo of each video (None: procedural): test videos stand on the held-out places,
    train videos on the others (all places when none is held out); drawn from the seed."""
    unknown = sorted(set(hold_out) - set(places))
    if unknown:
        raise ConfigError(f"expected --hold-out places among {sorted(places)}, got {', '.join(unknown)}")
    held = [p for name in hold_out for p in places[name]]
    rest = [p for name, paths in places.items() if name not in hold_out for p in paths]
    pools = {"test": held or rest, "train": rest}
    for split in sorted(set(splits)):
        if not pools[split]:
            raise ConfigError(f"expected photos for the {split} videos, got none (every place is held out)")
    out: list[str | None] = []
    for i, split in enumerate(splits):
        rng = np.random.default_rng([int(seed), i, 0xB6])
        out.append(None if rng.uniform() < procedural else pools[split][int(rng.integers(len(pools[split])))])
    return out


def generate(out, videos: int, frames: int, seed: int, size=DEFAULT_SIZE, split: str = "auto",
             fps: float = DEFAULT_FPS, workers: int = 1, show_progress: bool = True,
             backgrounds: Path | None = None, hold_out: tuple[str, ...] = (), procedural: float = 0.0) -> dict:
    """Write the data set; returns the manifest."""
    if videos < 0 or frames < 0:
        raise ConfigError(f"expected videos >= 0 and frames >= 0, got {videos} and {frames}")
    if split not in ("auto", "train", "test"):
        raise ConfigError(f"expected split auto, train or test, got {split!r}")
    if fps <= 0:
        raise ConfigError(f"expected fps > 0, got {fps}")
    if not 0.0 <= procedural <= 1.0:
        raise ConfigError(f"expected a procedural fraction in [0, 1], got {procedural}")
    splits = [video_split(i, split) for i in range(videos)]
    if backgrounds is not None:
        grounds = assign_backgrounds(seed, splits, background_photos(backgrounds), tuple(hold_out), procedural)
    elif hold_out:
        raise ConfigError("expected --backgrounds with --hold-out, got no backgrounds")
    else:
        grounds = [None] * videos
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / MANIFEST_NAME).unlink(missing_ok=True)
    for sub in ("Frames", "Poses", "Labels"):
        if (out / sub).exists():
            shutil.rmtree(out / sub)
    for label_set in LABEL_SETS:
        (out / "Labels" / label_set / f"{size[0]}x{size[1]}").mkdir(parents=True, exist_ok=True)
    jobs = [SynthJob(out, video_name(i), video_seed(seed, i), frames, tuple(size), fps, grounds[i]) for i in range(videos)]
    bar = tqdm(total=videos * frames, unit="frame", desc="synth", disable=not show_progress)
    entries: list[dict] = []
    if workers <= 1:
        for job in jobs:
            entries.append(render_video(job, bar.update))
    else:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            for entry in pool.imap(_render_job, jobs):
                entries.append(entry)
                bar.update(frames)
    bar.close()
    manifest = {
        "generator": GENERATOR_NAME,
        "version": GENERATOR_VERSION,
        "seed": int(seed),
        "parameters": {"videos": videos, "frames": frames, "size": list(size), "fps": fps, "split": split,
                       "backgrounds": None if backgrounds is None else str(backgrounds), "hold_out": list(hold_out),
                       "procedural": procedural},
        "videos": entries,
        "split": {job.name: splits[i] for i, job in enumerate(jobs)},
    }
    (out / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1), encoding="utf-8")
    return manifest


PROG = "drone-agent synth"
EXAMPLES = (
    "drone-agent synth --out data/synth --videos 20 --frames 100 --seed 1",
    "drone-agent synth --out data/synth_test --videos 5 --frames 200 --seed 2 --split test --workers 2",
    "drone-agent synth --out data/photo --videos 100 --frames 20 --fps 1 --seed 3 --workers 2 "
    "--backgrounds ../shared/data/backgrounds --hold-out odm_lewis --procedural 0.15",
)


def place_list(text: str) -> tuple[str, ...]:
    """argparse type of --hold-out: comma-separated place names."""
    names = tuple(v.strip() for v in text.split(",") if v.strip())
    if not names:
        raise argparse.ArgumentTypeError(f"expected place names like odm_lewis,odm_caliterra, got {text!r}")
    return names


def size_arg(text: str) -> tuple[int, int]:
    """argparse type of --size: ``parse_size``."""
    try:
        return parse_size(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    set_examples(parser, EXAMPLES)
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder (its Frames, Labels, Poses and manifest.json are replaced)")
    parser.add_argument("--videos", type=positive_int, required=True, metavar="N", help="number of videos")
    parser.add_argument("--frames", type=positive_int, required=True, metavar="F", help="frames per video")
    parser.add_argument("--seed", type=non_negative_int, required=True, metavar="S",
                        help="random seed (same seed = same data set)")
    parser.add_argument("--size", type=size_arg, default=f"{DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]}", metavar="WxH",
                        help="frame size, 64x64 to 8192x8192")
    parser.add_argument("--split", default="auto", choices=("auto", "train", "test"),
                        help="split of every video; auto = every 5th video is test")
    parser.add_argument("--fps", type=positive_float, default=DEFAULT_FPS, help="frame rate of the simulated camera")
    parser.add_argument("--workers", type=positive_int, default=1, metavar="K", help="processes")
    parser.add_argument("--backgrounds", type=Path, default=None, metavar="DIR",
                        help="real aerial photos without people (DIR/<place>/*.jpg) as the ground of each video")
    parser.add_argument("--hold-out", type=place_list, default=(), metavar="NAME,...",
                        help="places (subfolders of --backgrounds) only test videos stand on")
    parser.add_argument("--procedural", type=unit_interval, default=0.0, metavar="F",
                        help="fraction of videos on procedural ground when --backgrounds is given")


def main(args: argparse.Namespace) -> int:
    size = parse_size(args.size) if isinstance(args.size, str) else tuple(args.size)
    try:
        ensure_writable_dir(args.out)
        manifest = generate(args.out, args.videos, args.frames, args.seed, size, args.split, args.fps, args.workers,
                            backgrounds=args.backgrounds, hold_out=args.hold_out, procedural=args.procedural)
    except ConfigError as exc:
        return fail(PROG, exc)
    except OSError as exc:  # e.g. the disk filled up while writing
        return fail(PROG, f"expected to write {args.out}, got {exc}", EXIT_RUNTIME)
    boxes = sum(v["boxes"] for v in manifest["videos"])
    print(f"wrote {args.videos} videos x {args.frames} frames ({boxes} visible person boxes) to {args.out}")
    return 0
