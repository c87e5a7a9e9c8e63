"""Okutama-Action labels and frames: reader (real and synthetic layouts) and label writer.

Label line (space separated, strings double-quoted, "Hand Shaking" contains a space):

    track_id xmin ymin xmax ymax frame lost occluded generated "Person" ["action" ...]

Coordinates are in the pixels of the ``<W>x<H>`` folder that holds the file; the reader scales
them to the size of the frames it actually reads (real data: 3840x2160 labels, 1280x720 frames).
The real data set writes integer coordinates and so does the writer; the reader also takes
fractional ones.

Layouts understood (label files and frame folders are found by video name, recursively):

- synthetic (``drone-agent synth``): ``DIR/manifest.json``, ``DIR/Labels/<set>/<W>x<H>/<video>.txt``,
  ``DIR/Frames/<video>/<frame>.jpg``, ``DIR/Poses/<video>.jsonl``; the manifest declares each
  video's split.
- real Okutama-Action: e.g. ``TrainSetFrames/Labels/MultiActionLabels/3840x2160/1.1.1.txt`` and
  ``TrainSetFrames/.../Extracted-Frames-1280x720/1.1.1/0.jpg``; the official test split.
"""

from __future__ import annotations

import json
import logging
import math
import re
import shlex
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.actions import PRIMARY, SECONDARY_NONE_INDEX, SECONDARY_WITH_NONE, primary_index, secondary_index
from common.errors import DataSetError, LabelFormatError

log = logging.getLogger(__name__)

LABEL_SETS: tuple[str, ...] = ("MultiActionLabels", "SingleActionTrackingLabels")
SPLITS: tuple[str, ...] = ("train", "test", "all")
OKUTAMA_TEST_VIDEOS: frozenset[str] = frozenset(
    {"1.1.8", "1.1.9", "1.2.1", "1.2.3", "1.2.10", "2.1.8", "2.1.9", "2.2.1", "2.2.3", "2.2.10"}
)
MANIFEST_NAME = "manifest.json"
# Frames per video at most; keeps image ids of different videos apart.
IMAGE_ID_STRIDE = 100_000

_RES_DIR = re.compile(r"^(\d+)x(\d+)$")
_FRAME_FILE = re.compile(r"^(\d+)\.(jpg|jpeg|png)$", re.IGNORECASE)


@dataclass(frozen=True, slots=True)
class PersonLabel:
    track_id: int
    xyxy: tuple[float, float, float, float]  # pixels of the frames as read
    frame: int
    lost: bool
    occluded: bool
    generated: bool
    actions: tuple[str, ...]  # as written, e.g. ("Walking", "Carrying")
    primary: int | None  # index in PRIMARY, None if none given
    secondary: int  # index in SECONDARY_WITH_NONE (none = last)


@dataclass(frozen=True)
class Video:
    name: str
    frame_paths: tuple[Path, ...]  # index = frame number
    frame_wh: tuple[int, int]
    labels: dict[int, tuple[PersonLabel, ...]]  # frame -> labels (lost ones included)
    poses: tuple[dict, ...] | None  # Poses/<video>.jsonl lines, synthetic only


def image_id(video_index: int, frame: int) -> int:
    """COCO image id of a frame, shared by convert and evaluate (deterministic)."""
    if video_index < 0 or not 0 <= frame < IMAGE_ID_STRIDE:
        raise DataSetError(f"expected video_index >= 0 and 0 <= frame < {IMAGE_ID_STRIDE}, got {video_index}, {frame}")
    return video_index * IMAGE_ID_STRIDE + frame


def read_frame(path) -> np.ndarray:
    """BGR uint8 image at path; DataSetError if it is missing or unreadable."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataSetError(f"expected a readable image at {path}, got none")
    return img


def actions_to_indices(actions: Iterable[str]) -> tuple[int | None, int]:
    """(primary index or None, secondary index with none = last) of action strings."""
    primary: int | None = None
    secondary = SECONDARY_NONE_INDEX
    for name in actions:
        p = primary_index(name)
        if p is not None:
            if primary is None:
                primary = p
            continue
        s = secondary_index(name)
        if s is not None and secondary == SECONDARY_NONE_INDEX:
            secondary = s
    return primary, secondary


def make_label(
    track_id: int,
    xyxy: tuple[float, float, float, float],
    frame: int,
    actions: tuple[str, ...],
    lost: bool = False,
    occluded: bool = False,
    generated: bool = False,
) -> PersonLabel:
    """A PersonLabel with primary/secondary derived from the action strings."""
    primary, secondary = actions_to_indices(actions)
    return PersonLabel(
        int(track_id), tuple(float(v) for v in xyxy), int(frame), bool(lost), bool(occluded), bool(generated),
        tuple(actions), primary, secondary,
    )


# --------------------------------------------------------------------------- writing


def _pixel(v: float) -> int:
    """The nearest integer pixel, halves up."""
    return math.floor(float(v) + 0.5)


def _pixel_span(lo: float, hi: float) -> tuple[int, int]:
    """Integer ends of a box side; a side that would round to nothing keeps 1 px (the reader
    needs min < max)."""
    a, b = _pixel(lo), _pixel(hi)
    return a, max(b, a + 1)


def format_label_line(label: PersonLabel, scale_xy: tuple[float, float] = (1.0, 1.0)) -> str:
    """One Okutama-Action label line; coordinates multiplied by scale_xy (to the folder's size)
    and written as integer pixels, as the real data set writes them (so each is within 0.5 px of
    the scaled value). The reader also takes fractional coordinates."""
    sx, sy = scale_xy
    x0, y0, x1, y1 = label.xyxy
    (ix0, ix1), (iy0, iy1) = _pixel_span(x0 * sx, x1 * sx), _pixel_span(y0 * sy, y1 * sy)
    coords = f"{ix0} {iy0} {ix1} {iy1}"
    flags = f"{int(label.lost)} {int(label.occluded)} {int(label.generated)}"
    names = "".join(f' "{a}"' for a in label.actions)
    return f'{label.track_id} {coords} {label.frame} {flags} "Person"{names}'


def write_label_file(path, labels: Iterable[PersonLabel], scale_xy: tuple[float, float] = (1.0, 1.0)) -> int:
    """Write labels (one line each, sorted by frame then track) to path; returns the line count."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = sorted(labels, key=lambda lb: (lb.frame, lb.track_id))
    with path.open("w", encoding="utf-8") as f:
        for lb in rows:
            f.write(format_label_line(lb, scale_xy) + "\n")
    return len(rows)


# --------------------------------------------------------------------------- parsing


def parse_label_line(line: str, scale_xy: tuple[float, float] = (1.0, 1.0), where: str = "<line>") -> PersonLabel:
    """Parse one label line; LabelFormatError naming ``where`` (file:line) if it is malformed."""

    def bad(msg: str) -> LabelFormatError:
        return LabelFormatError(f"{where}: {msg}")

    try:
        tok = shlex.split(line, posix=True)
    except ValueError as exc:
        raise bad(f"expected balanced quotes, got {exc}") from None
    if len(tok) < 10:
        raise bad(f"expected at least 10 fields, got {len(tok)}")

    def integer(i: int, name: str) -> int:
        try:
            return int(tok[i])
        except ValueError:
            raise bad(f"expected an integer {name}, got {tok[i]!r}") from None

    def flag(i: int, name: str) -> bool:
        if tok[i] not in ("0", "1"):
            raise bad(f"expected {name} 0 or 1, got {tok[i]!r}")
        return tok[i] == "1"

    track_id = integer(0, "track_id")
    if track_id < 0:
        raise bad(f"expected track_id >= 0, got {track_id}")
    coords = []
    for i, name in zip(range(1, 5), ("xmin", "ymin", "xmax", "ymax")):
        try:
            v = float(tok[i])
        except ValueError:
            raise bad(f"expected a number {name}, got {tok[i]!r}") from None
        if not math.isfinite(v):
            raise bad(f"expected a finite {name}, got {tok[i]!r}")
        coords.append(v)
    x0, y0, x1, y1 = coords
    if not (x0 < x1 and y0 < y1):
        raise bad(f"expected xmin < xmax and ymin < ymax, got {x0} {y0} {x1} {y1}")
    frame = integer(5, "frame")
    if frame < 0:
        raise bad(f"expected frame >= 0, got {frame}")
    lost, occluded, generated = flag(6, "lost"), flag(7, "occluded"), flag(8, "generated")
    if tok[9].lower() != "person":
        raise bad(f'expected label "Person", got {tok[9]!r}')
    actions = tuple(tok[10:])
    for a in actions:
        if primary_index(a) is None and secondary_index(a) is None:
            raise bad(f"expected an action in {PRIMARY + SECONDARY_WITH_NONE}, got {a!r}")
    sx, sy = scale_xy
    return make_label(track_id, (x0 * sx, y0 * sy, x1 * sx, y1 * sy), frame, actions, lost, occluded, generated)


def read_label_file(
    path, scale_xy: tuple[float, float] = (1.0, 1.0), skip_corrupt: bool = False
) -> tuple[list[PersonLabel], int]:
    """All labels of a file (coordinates x scale_xy) and the number of corrupt lines skipped.

    Blank lines are ignored; an empty file is a video without people.
    """
    path = Path(path)
    out: list[PersonLabel] = []
    skipped = 0
    with path.open("r", encoding="utf-8") as f:
        for n, line in enumerate(f, start=1):
            if not line.strip():
                continue
            try:
                out.append(parse_label_line(line, scale_xy, where=f"{path}:{n}"))
            except LabelFormatError as exc:
                if not skip_corrupt:
                    raise
                skipped += 1
                log.warning("skipping corrupt label line: %s", exc)
    return out, skipped


# --------------------------------------------------------------------------- data set


def _image_wh(path: Path) -> tuple[int, int]:
    img = read_frame(path)
    return img.shape[1], img.shape[0]


def _find_label_files(root: Path, label_set: str) -> dict[str, tuple[Path, tuple[int, int]]]:
    """video -> (label file, (W, H) of its folder), searching every ``<label_set>/<W>x<H>/`` below root."""
    found: dict[str, tuple[Path, tuple[int, int]]] = {}
    for set_dir in sorted(p for p in root.rglob(label_set) if p.is_dir()):
        for res_dir in sorted(p for p in set_dir.iterdir() if p.is_dir()):
            m = _RES_DIR.match(res_dir.name)
            if not m:
                continue
            wh = (int(m.group(1)), int(m.group(2)))
            for f in sorted(res_dir.glob("*.txt")):
                if f.stem in found and found[f.stem][0] != f:
                    log.warning("video %s has labels in %s and %s; using the first", f.stem, found[f.stem][0], f)
                    continue
                found[f.stem] = (f, wh)
    return found


def _frame_paths(folder: Path) -> tuple[Path, ...]:
    """Frames 0, 1, 2, ... of a folder (numeric names); stops at the first gap (logged)."""
    by_index: dict[int, Path] = {}
    for p in folder.iterdir():
        m = _FRAME_FILE.match(p.name)
        if m:
            by_index[int(m.group(1))] = p
    out = []
    while len(out) in by_index:
        out.append(by_index[len(out)])
    if len(out) != len(by_index):
        log.warning("%s: frames stop at %d (gap), %d frame files ignored", folder, len(out), len(by_index) - len(out))
    return tuple(out)


def _find_frame_dirs(root: Path, names: set[str]) -> dict[str, Path]:
    """video -> folder named after it that holds numbered frames (prefers synthetic Frames/<video>)."""
    found: dict[str, Path] = {}
    for name in sorted(names):
        direct = root / "Frames" / name
        if direct.is_dir():
            found[name] = direct
    missing = names - found.keys()
    if missing:
        for d in sorted(root.rglob("*")):
            if d.name in missing and d.name not in found and d.is_dir() and any(
                _FRAME_FILE.match(p.name) for p in d.iterdir()
            ):
                found[d.name] = d
    return found


def _read_poses(path: Path) -> tuple[dict, ...] | None:
    if not path.is_file():
        return None
    out = []
    with path.open("r", encoding="utf-8") as f:
        for n, line in enumerate(f, start=1):
            if line.strip():
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise DataSetError(f"{path}:{n}: expected a JSON pose line, got {exc}") from None
    return tuple(out)


def read_manifest(root) -> dict | None:
    path = Path(root) / MANIFEST_NAME
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise DataSetError(f"{path}: expected JSON, got {exc}") from None


def video_split(name: str, manifest: dict | None) -> str:
    """'train' or 'test': the manifest's declaration (synthetic) or the official Okutama split."""
    if manifest is not None:
        split = manifest.get("split", {}).get(name)
        if split not in ("train", "test"):
            raise DataSetError(f"expected manifest split 'train' or 'test' for video {name}, got {split!r}")
        return split
    return "test" if name in OKUTAMA_TEST_VIDEOS else "train"


def _video_sort_key(name: str) -> tuple:
    return tuple((0, int(p), "") if p.isdigit() else (1, 0, p) for p in re.split(r"[._-]", name))


class DataSet:
    """Videos of an Okutama-Action style data set (real or synthetic), one label set."""

    def __init__(self, root: Path, videos: tuple[Video, ...], skipped: int = 0, manifest: dict | None = None):
        self.root = root
        self.videos = videos
        self.skipped = skipped
        self.manifest = manifest

    @classmethod
    def open(cls, root, split: str = "all", label_set: str = "MultiActionLabels", skip_corrupt: bool = False) -> DataSet:
        root = Path(root)
        if split not in SPLITS:
            raise DataSetError(f"expected split in {SPLITS}, got {split!r}")
        if label_set not in LABEL_SETS:
            raise DataSetError(f"expected label_set in {LABEL_SETS}, got {label_set!r}")
        if not root.is_dir():
            raise DataSetError(f"expected a data set directory, got {root}")
        manifest = read_manifest(root)
        label_files = _find_label_files(root, label_set)
        if not label_files:
            raise DataSetError(f"expected label files under {root}/**/{label_set}/<W>x<H>/, got none")
        splits = {n: video_split(n, manifest) for n in label_files}  # validates the manifest for every split
        names = [n for n in label_files if split in ("all", splits[n])]
        names.sort(key=_video_sort_key)
        frame_dirs = _find_frame_dirs(root, set(names))
        manifest_wh = tuple(manifest["parameters"]["size"]) if manifest and "parameters" in manifest else None
        videos = []
        skipped = 0
        for name in names:
            if name not in frame_dirs:
                raise DataSetError(f"expected a frame folder named {name} under {root}, got none")
            paths = _frame_paths(frame_dirs[name])
            if not paths:
                raise DataSetError(f"expected frames 0.jpg, 1.jpg, ... in {frame_dirs[name]}, got none")
            frame_wh = manifest_wh if manifest_wh else _image_wh(paths[0])
            label_path, label_wh = label_files[name]
            scale = (frame_wh[0] / label_wh[0], frame_wh[1] / label_wh[1])
            rows, n_skipped = read_label_file(label_path, scale, skip_corrupt)
            skipped += n_skipped
            by_frame: dict[int, list[PersonLabel]] = {k: [] for k in range(len(paths))}
            for lb in rows:
                by_frame.setdefault(lb.frame, []).append(lb)
            labels = {k: tuple(v) for k, v in sorted(by_frame.items())}
            poses = _read_poses(root / "Poses" / f"{name}.jsonl")
            videos.append(Video(name, paths, (int(frame_wh[0]), int(frame_wh[1])), labels, poses))
        return cls(root, tuple(videos), skipped, manifest)

    def __len__(self) -> int:
        return len(self.videos)
