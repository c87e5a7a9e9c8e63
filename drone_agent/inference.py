"""The inference settings that `drone-agent detect`, `evaluate` and `run` share: the network input
size and tiled inference (drone_agent/perception/tiling.py).

    --input-size WxH     the network input in place of the weights' own (multiples of 32); a frame
                         is resized to fit it, keeping its aspect
    --tiles COLSxROWS    each frame cut into COLS x ROWS overlapping tiles, each one resized to fit
                         the input, their boxes merged (1x1: the whole frame)
    --tile-overlap F     with --tiles: at least this fraction of a tile is shared with its neighbour

``load_options`` turns them into keyword arguments of ``Perception.load``, only those set, so a
perception factory that knows neither still loads when neither is asked for.
"""

from __future__ import annotations

import argparse

from common.cli import number_in, pair_of_ints
from drone_agent.perception.tiling import INPUT_MULTIPLE, INPUT_SIDE_RANGE, MAX_OVERLAP, MAX_TILES_PER_SIDE, Tiling, check_input_wh

DEFAULT_OVERLAP = 0.2

input_size = pair_of_ints("WxH (e.g. 1280x736)", *INPUT_SIDE_RANGE, multiple=INPUT_MULTIPLE)
tile_grid = pair_of_ints("COLSxROWS (e.g. 2x2)", 1, MAX_TILES_PER_SIDE)


def add_arguments(parser: argparse.ArgumentParser, overlap: float = DEFAULT_OVERLAP) -> None:
    """--input-size (dest input_wh), --tiles (dest tiles), --tile-overlap (dest tile_overlap)."""
    group = parser.add_argument_group("inference size and tiles")
    group.add_argument("--input-size", dest="input_wh", type=input_size, default=None, metavar="WxH",
                       help="network input size, multiples of 32, in place of the weights' own "
                            "(a frame is resized to fit it, keeping its aspect); none given: the weights' (960x544)")
    group.add_argument("--tiles", dest="tiles", type=tile_grid, default=None, metavar="COLSxROWS",
                       help="cut each frame into COLS x ROWS overlapping tiles, each resized to fit the input, and "
                            "merge their boxes (for frames much larger than the input, e.g. 2x2 for 4K); "
                            "none given: the whole frame at once")
    group.add_argument("--tile-overlap", dest="tile_overlap", type=number_in(0, MAX_OVERLAP), default=overlap,
                       metavar="F", help="with --tiles: fraction of a tile shared with its neighbour, at least; "
                                         "wider than the tallest person for best merging")


def load_options(input_wh: tuple[int, int] | None, tiles: tuple[int, int] | None,
                 tile_overlap: float = DEFAULT_OVERLAP) -> dict:
    """Keyword arguments of ``Perception.load`` for the settings given (none: {}); ConfigError
    for values out of range."""
    options: dict = {}
    if input_wh is not None:
        options["input_wh"] = check_input_wh(input_wh)
    if tiles is not None:
        options["tiling"] = Tiling(int(tiles[0]), int(tiles[1]), float(tile_overlap))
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
