"""`drone-agent convert`: a data set's labels as COCO ground truth.

    drone-agent convert --data DIR --to coco OUT.json [--split all|train|test] [--label-set MultiActionLabels]

One image per frame (id = okutama.image_id(video index in the split "all", frame)), category 1
"person", one annotation per visible (lost = 0) person box with bbox [x, y, w, h] in the pixels of
the frames, area, iscrowd 0, and the extra fields track_id, occluded, actions (strings as written),
primary and secondary (indices, see common/actions.py; primary null when none was given).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from common.actions import PRIMARY, SECONDARY_WITH_NONE
from common.cli import EXIT_RUNTIME, ensure_writable_file, fail, set_examples
from common.errors import ConfigError, DataSetError, LabelFormatError
from drone_agent.data.okutama import LABEL_SETS, DataSet, image_id

log = logging.getLogger(__name__)
PROG = "drone-agent convert"

FORMATS = ("coco",)


def video_indices(root, label_set: str = "MultiActionLabels") -> dict[str, int]:
    """Video name -> its index in DataSet.open(root, split="all"), the index image ids are built from."""
    return {v.name: i for i, v in enumerate(DataSet.open(root, "all", label_set, skip_corrupt=True).videos)}


def to_coco(dataset: DataSet, indices: dict[str, int]) -> dict:
    """COCO ground-truth dict of the visible person boxes of every frame of dataset."""
    images, annotations = [], []
    for video in dataset.videos:
        vi = indices[video.name]
        w, h = video.frame_wh
        for frame, path in enumerate(video.frame_paths):
            iid = image_id(vi, frame)
            rel = path.relative_to(dataset.root) if path.is_relative_to(dataset.root) else path
            images.append({"id": iid, "file_name": str(rel), "width": w, "height": h, "video": video.name, "frame": frame})
            for lb in video.labels.get(frame, ()):
                if lb.lost:
                    continue
                x0, y0, x1, y1 = (round(v, 3) for v in lb.xyxy)
                bw, bh = round(x1 - x0, 3), round(y1 - y0, 3)
                annotations.append({
                    "id": len(annotations) + 1,
                    "image_id": iid,
                    "category_id": 1,
                    "bbox": [x0, y0, bw, bh],
                    "area": round(bw * bh, 3),
                    "iscrowd": 0,
                    "track_id": lb.track_id,
                    "occluded": int(lb.occluded),
                    "actions": list(lb.actions),
                    "primary": lb.primary,
                    "secondary": lb.secondary,
                })
    return {
        "info": {"description": f"person ground truth of {dataset.root}", "primary": list(PRIMARY),
                 "secondary": list(SECONDARY_WITH_NONE)},
        "images": images,
        "annotations": annotations,
        "categories": [{"id": 1, "name": "person"}],
    }


def convert(data, out, split: str = "all", label_set: str = "MultiActionLabels", skip_corrupt: bool = False) -> dict:
    dataset = DataSet.open(data, split, label_set, skip_corrupt=skip_corrupt)
    coco = to_coco(dataset, video_indices(data, label_set))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(coco), encoding="utf-8")
    return coco


def add_arguments(parser: argparse.ArgumentParser) -> None:
    set_examples(parser, ["drone-agent convert --data data/test --to coco runs/test_gt.json",
                          "drone-agent convert --data data/synth --split train --to coco runs/train_gt.json"])
    parser.add_argument("--data", required=True, help="data set directory (Okutama-Action layout)")
    parser.add_argument("--to", nargs=2, metavar=("FORMAT", "OUT"), required=True, help="e.g. --to coco gt.json")
    parser.add_argument("--split", default="all", choices=("all", "train", "test"), help="which videos")
    parser.add_argument("--label-set", default="MultiActionLabels", choices=LABEL_SETS, help="Okutama-Action label set")
    parser.add_argument("--skip-corrupt", action="store_true", help="skip (and count) corrupt label lines")


def main(args: argparse.Namespace) -> int:
    fmt, out = args.to
    if fmt not in FORMATS:
        return fail(PROG, f"expected a format in {FORMATS}, got {fmt!r}")
    try:
        ensure_writable_file(out, "COCO file")
        coco = convert(args.data, out, args.split, args.label_set, args.skip_corrupt)
    except (ConfigError, DataSetError, LabelFormatError) as exc:
        return fail(PROG, exc)
    except OSError as exc:
        return fail(PROG, f"expected to write {out}, got {exc.strerror or exc}", EXIT_RUNTIME)
    print(f"wrote {len(coco['images'])} images, {len(coco['annotations'])} person boxes to {out}")
    return 0
