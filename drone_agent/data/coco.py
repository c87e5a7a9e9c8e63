"""A COCO folder: images with person boxes described by ``DIR/coco.json`` (COCO ground truth).

``coco.json`` holds ``images`` (each with an integer ``id`` and a ``file_name`` relative to DIR),
``categories`` (one named ``person``; annotations of any other category are left out) and
``annotations`` (``image_id``, ``category_id``, ``bbox`` [x, y, w, h] in the image's pixels,
optional ``iscrowd``: 1 marks an ignore region). ``CocoFolder.open`` checks all of it, and that
every image file exists, before anything runs; a fault is one DataSetError line.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import DataSetError

COCO_FILE = "coco.json"
PERSON = "person"


@dataclass(frozen=True)
class CocoImage:
    id: int
    file_name: str  # relative to the folder
    path: Path
    xyxy: np.ndarray  # (G, 4) float64 person boxes in the image's pixels
    crowd: np.ndarray  # (G,) bool: ignore regions


@dataclass(frozen=True)
class CocoFolder:
    root: Path
    images: tuple[CocoImage, ...]
    category_id: int  # the person category's id, which predictions are written with

    @property
    def people(self) -> int:
        """Person boxes that count (ignore regions left out)."""
        return int(sum(int((~im.crowd).sum()) for im in self.images))

    @staticmethod
    def is_one(root) -> bool:
        """Whether ``root`` is a folder with a coco.json (then it is read as a COCO folder)."""
        return (Path(root) / COCO_FILE).is_file()

    @classmethod
    def open(cls, root) -> CocoFolder:
        root = Path(root)
        path = root / COCO_FILE
        if not root.is_dir():
            raise DataSetError(f"expected a COCO folder, got {root} (not a folder)")
        if not path.is_file():
            raise DataSetError(f"expected COCO ground truth at {path}, got none")
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DataSetError(f"expected COCO JSON in {path}, got an unreadable file ({exc})") from None
        if not isinstance(data, dict) or not all(isinstance(data.get(k), list) for k in ("images", "annotations", "categories")):
            raise DataSetError(f"expected a COCO object with lists images, annotations and categories in {path}, got "
                               f"{type(data).__name__ if not isinstance(data, dict) else sorted(data)}")
        category_id = _person_category(data["categories"], path)
        images = _images(data["images"], root, path)
        boxes: dict[int, list[tuple[list[float], bool]]] = {i: [] for i in images}
        for k, a in enumerate(data["annotations"]):
            if not isinstance(a, dict):
                raise DataSetError(f"expected annotation objects in {path}, got {type(a).__name__} at index {k}")
            if a.get("category_id") != category_id:
                continue
            if a.get("image_id") not in images:
                raise DataSetError(f"expected annotations of listed images in {path}, got image_id {a.get('image_id')!r} "
                                   f"(annotation index {k})")
            boxes[a["image_id"]].append((_xyxy(a.get("bbox"), path, k), bool(a.get("iscrowd", 0))))
        out = []
        for iid, file_name in images.items():
            rows = boxes[iid]
            xyxy = np.asarray([b for b, _ in rows], np.float64).reshape(-1, 4)
            out.append(CocoImage(iid, file_name, root / file_name, xyxy, np.asarray([c for _, c in rows], bool).reshape(-1)))
        if not out:
            raise DataSetError(f"expected at least one image in {path}, got none")
        return cls(root, tuple(out), category_id)


def _person_category(categories: list, path: Path) -> int:
    ids = [c.get("id") for c in categories if isinstance(c, dict) and c.get("name") == PERSON]
    if len(ids) != 1 or isinstance(ids[0], bool) or not isinstance(ids[0], int):
        names = [c.get("name") for c in categories if isinstance(c, dict)]
        raise DataSetError(f"expected one category named {PERSON!r} with an integer id in {path}, got {names}")
    return ids[0]


def _images(items: list, root: Path, path: Path) -> dict[int, str]:
    """{id: file_name} in the file's order; every file must exist inside ``root``."""
    images: dict[int, str] = {}
    for k, im in enumerate(items):
        iid = im.get("id") if isinstance(im, dict) else None
        name = im.get("file_name") if isinstance(im, dict) else None
        if isinstance(iid, bool) or not isinstance(iid, int) or not isinstance(name, str) or not name:
            raise DataSetError(f"expected images with an integer id and a file_name in {path}, got {im!r} at index {k}")
        if iid in images:
            raise DataSetError(f"expected unique image ids in {path}, got {iid} twice")
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise DataSetError(f"expected file_name relative to {root} in {path}, got {name!r}")
        if not (root / name).is_file():
            raise DataSetError(f"expected the image file {root / name} (image {iid} of {path}), got none")
        images[iid] = name
    return images


def _xyxy(bbox, path: Path, k: int) -> list[float]:
    ok = isinstance(bbox, list) and len(bbox) == 4 and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in bbox)
    if not ok or bbox[2] < 0 or bbox[3] < 0:
        raise DataSetError(f"expected bbox [x, y, w, h] of finite numbers, w, h >= 0, in {path}, got {bbox!r} "
                           f"(annotation index {k})")
    x, y, w, h = (float(v) for v in bbox)
    return [x, y, x + w, y + h]
