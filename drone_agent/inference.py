"""The inference settings that `drone-agent detect`, `evaluate` and `run` share: the network input
size and tiled inference (drone_agent/perception/tiling.py).

    --input-size WxH     the network input in place of the weights' own (multiples of 32); a frame
                         is resized to fit it, keeping its aspect
    --tiles COLSxROWS    each frame cut into COLS x ROWS overlapping tiles, each one resized to fit
                         the input, their boxes merged (1x1: the whole frame)
    --tile-overlap F     with --tiles: at least this fraction of a tile is shared with its neighbour
    --provider NAME      onnxruntime execution provider: cpu (default), cuda or tensorrt (onboard/sessions.py)
    --yolo FILE.onnx     an Ultralytics-format YOLO ONNX graph in place of the project's model (onboard/yolo.py)
    --person-class K     with --yolo: the class index of a person (0 in COCO)

``load_options`` turns them into keyword arguments of ``onboard.loader.load``, only those set, so a
perception factory that knows neither still loads when neither is asked for.
"""

from __future__ import annotations

import argparse

from common.cli import non_negative_int, number_in, pair_of_ints
from common.errors import ConfigError
from drone_agent.perception.tiling import INPUT_MULTIPLE, INPUT_SIDE_RANGE, MAX_OVERLAP, MAX_TILES_PER_SIDE, Tiling, check_input_wh

DEFAULT_OVERLAP = 0.2
PROVIDER_NAMES = ("cpu", "cuda", "tensorrt")  # onboard/sessions.py's (not imported here: no onnxruntime for a --help)

input_size = pair_of_ints("WxH (e.g. 1280x736)", *INPUT_SIDE_RANGE, multiple=INPUT_MULTIPLE)
tile_grid = pair_of_ints("COLSxROWS (e.g. 2x2)", 1, MAX_TILES_PER_SIDE)


def add_arguments(parser: argparse.ArgumentParser, overlap: float = DEFAULT_OVERLAP) -> None:
    """--input-size (dest input_wh), --tiles (dest tiles), --tile-overlap (dest tile_overlap)."""
    group = parser.add_argument_group("inference size and tiles")
    group.add_argument("--input-size", dest="input_wh", type=input_size, default=None, metavar="WxH",
                       help="network input size, multiples of 32, in place of the weights' own "
                            "(a frame is resized to fit it, keeping its aspect); none given: the weights' (the shipped model: 768x448)")
    group.add_argument("--tiles", dest="tiles", type=tile_grid, default=None, metavar="COLSxROWS",
                       help="cut each frame into COLS x ROWS overlapping tiles, each resized to fit the input, and "
                            "merge their boxes (for frames much larger than the input, e.g. 2x2 for 4K); "
                            "none given: the whole frame at once")
    group.add_argument("--tile-overlap", dest="tile_overlap", type=number_in(0, MAX_OVERLAP), default=overlap,
                       metavar="F", help="with --tiles: fraction of a tile shared with its neighbour, at least; "
                                         "wider than the tallest person for best merging")
    runtime = parser.add_argument_group("on-board runtime (onnxruntime)")
    runtime.add_argument("--provider", dest="provider", choices=PROVIDER_NAMES, default=None,
                         help="onnxruntime execution provider: cuda or tensorrt on a Jetson / GPU board with the GPU build "
                              "of onnxruntime; none given: cpu")
    runtime.add_argument("--yolo", dest="yolo", default=None, metavar="FILE.onnx",
                         help="run an Ultralytics-format YOLO ONNX export (output0 1 x (4 + classes) x N) in place of the "
                              "project's model; its people are tracked and reported, their actions unknown")
    runtime.add_argument("--person-class", dest="person_class", type=non_negative_int, default=None, metavar="K",
                         help="with --yolo: the class index of a person in that model; none given: 0 (COCO)")


def load_options(input_wh: tuple[int, int] | None, tiles: tuple[int, int] | None,
                 tile_overlap: float = DEFAULT_OVERLAP, provider: str | None = None, yolo: str | None = None,
                 person_class: int | None = None) -> dict:
    """Keyword arguments of ``Perception.load`` for the settings given (none: {}); ConfigError
    for values out of range."""
    options: dict = {}
    if input_wh is not None:
        options["input_wh"] = check_input_wh(input_wh)
    if tiles is not None:
        options["tiling"] = Tiling(int(tiles[0]), int(tiles[1]), float(tile_overlap))
    if person_class is not None and yolo is None:
        raise ConfigError("expected --person-class only with --yolo")
    for key, value in (("provider", provider), ("yolo", yolo), ("person_class", person_class)):
        if value is not None:
            options[key] = value
    return options


def describe(perception, options: dict) -> dict:
    """What ran, for a results file: {"input_wh": [w, h] or None, "tiles": [cols, rows], "tile_overlap": F or None}."""
    tiling = options.get("tiling")
    input_wh = getattr(perception, "input_wh", options.get("input_wh"))
    return {
        "input_wh": None if input_wh is None else [int(v) for v in input_wh],
        "tiles": [1, 1] if tiling is None else [tiling.cols, tiling.rows],
        "tile_overlap": None if tiling is None or tiling.count == 1 else tiling.overlap,
    }
