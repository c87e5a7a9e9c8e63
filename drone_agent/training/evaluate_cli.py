"""`drone-agent evaluate`: the paper's tables for a model on a data set split, or person
detection on a COCO folder.

    drone-agent evaluate --data DIR [--weights W] [--split test] --json OUT
                         [--predictions-out P.json] [--max-frames N] [--plots DIR] [--float]
                         [--input-size WxH] [--tiles COLSxROWS] [--pictures DIR]

DIR is an Okutama-layout data set, or a COCO folder: ``DIR/coco.json`` (COCO ground truth, one
category ``person``, file names relative to DIR; drone_agent/data/coco.py), e.g. real footage.
For an Okutama set it prints the detection row and the action table; for a COCO folder person AP
at IoU 0.3 and 0.5 with AP by person height in network-input pixels, 95 % intervals over
resamples of the images (1000 unless --bootstrap says otherwise) and no action figures (a COCO
folder has no action labels). Both write the results JSON, the PR curves (PNG, next to the JSON
unless --plots says where) and, with --predictions-out, COCO results (image ids of
`drone-agent convert`, ``okutama.image_id``, or of the folder's coco.json); --pictures writes
every frame drawn with its truth and detections and a contact sheet (training/pictures.py).

Expected faults are one line, ``drone-agent evaluate: ...``, found before the model runs: exit 2
for a bad flag, an output that cannot be written, a missing or unreadable data set or coco.json, a
split without videos or with too few frames to time; exit 3 for weights that are missing or invalid.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from common.actions import PRIMARY, SECONDARY
from common.cli import (
    EXIT_USAGE,
    EXIT_WEIGHTS,
    ensure_writable_dir,
    ensure_writable_file,
    fail,
    positive_int,
    set_examples,
    unit_interval,
)
from common.errors import ConfigError, DataSetError, FleetError, WeightsError
from drone_agent import inference
from drone_agent.data.coco import COCO_FILE, CocoFolder
from drone_agent.data.okutama import LABEL_SETS, DataSet, image_id
from drone_agent.training.evaluate import (
    COCO_DETECTION,
    HEADLINE,
    HEIGHT_BANDS_PX,
    Collected,
    bootstrap_intervals,
    coco_results,
    collect,
    collect_folder,
    folder_bootstrap,
    folder_results_of,
    frames_to_evaluate,
    results_of,
)
from drone_agent.training.plots import save_pr_curves

PROG = "drone-agent evaluate"
NO_WEIGHTS_MESSAGE = "no shipped weights yet: pass --weights"
DEFAULT_SPLIT = "test"
FOLDER_BOOTSTRAP = 1000  # resamples of a COCO folder's images unless --bootstrap says otherwise
PICTURES_IOU = 0.3


class _CannotLoad(Exception):
    """The model cannot be loaded; the message is for the user."""


def resamples(text: str) -> int:
    """--bootstrap: 0 (none) or at least 2 resamples."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 0 (no intervals) or an integer >= 2, got {text!r}") from None
    if n != 0 and n < 2:
        raise argparse.ArgumentTypeError(f"expected 0 (no intervals) or an integer >= 2, got {text}")
    return n


def add_arguments(parser: argparse.ArgumentParser) -> None:
    set_examples(parser, [
        "drone-agent evaluate --data data/okutama --weights runs/a/best.pt --json results/a.json",
        "drone-agent evaluate --data data/synth --weights w.pt --split all --max-frames 60 --json r.json "
        "--predictions-out r_coco.json --bootstrap 200",
        "drone-agent evaluate --data data/real/sdd_val --json results/real.json --tiles 2x2 --pictures results/real_pictures",
    ])
    parser.add_argument("--data", required=True, type=Path, default=argparse.SUPPRESS, metavar="DIR",
                        help=f"data set directory: Okutama-Action layout, or a COCO folder (DIR/{COCO_FILE})")
    parser.add_argument("--weights", type=Path, default=None,
                        help="on-board model file (.onnx.zip) or torch checkpoint (.pt); none given: the shipped model file")
    parser.add_argument("--split", default=None, choices=("train", "test", "all"),
                        help=f"videos to evaluate (default: {DEFAULT_SPLIT}), Okutama layout only")
    parser.add_argument("--json", required=True, type=Path, default=argparse.SUPPRESS, metavar="FILE", help="results JSON to write")
    parser.add_argument("--predictions-out", type=Path, default=None, metavar="FILE",
                        help="also write the detections as COCO results")
    parser.add_argument("--max-frames", type=positive_int, default=None, metavar="N",
                        help="only the first N frames of each video, or images of a COCO folder (None: all)")
    parser.add_argument("--plots", type=Path, default=None, metavar="DIR",
                        help="folder for the PR-curve PNGs (None: next to --json)")
    parser.add_argument("--label-set", default=None, choices=LABEL_SETS,
                        help=f"ground-truth label set (default: {LABEL_SETS[0]}), Okutama layout only")
    parser.add_argument("--threads", type=positive_int, default=2, metavar="N", help="inference threads")
    parser.add_argument("--float", action="store_true",
                        help="run the float network of a checkpoint that has an int8 one (`drone-agent quantize`)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--bootstrap", type=resamples, default=None, metavar="N",
                        help="also give 95 %% intervals over N resamples (key \"bootstrap\"; 0: none): of det_ap50 / "
                             "primary_map / secondary_map over the videos of an Okutama set, of det_ap30 / det_ap50 / "
                             f"det_ap_centre over the images of a COCO folder (default: 0 for an Okutama set, {FOLDER_BOOTSTRAP} for a "
                             "COCO folder)")
    parser.add_argument("--pictures", type=Path, default=None, metavar="DIR",
                        help="also draw every evaluated frame with its truth and detections, and a contact sheet, "
                             "into DIR (a person is found at IoU 0.3; in a COCO folder, by a detection's centre in its box)")
    parser.add_argument("--pictures-min-score", type=unit_interval, default=0.3, metavar="S",
                        help="with --pictures: detections scoring below S are not drawn")
    inference.add_arguments(parser)


def load_perception(weights: Path | None, threads: int, int8: bool = True, **options):
    """Perception.load(weights, ...) (``options``: inference.load_options); _CannotLoad with a
    one-line reason when it cannot."""
    try:
        from drone_agent.onboard.loader import load
    except ImportError as exc:
        if weights is None:
            raise _CannotLoad(f"{NO_WEIGHTS_MESSAGE} (perception pipeline not importable: {exc})") from None
        raise _CannotLoad(f"perception pipeline not importable: {exc}") from None
    try:
        return load(weights, threads=threads, int8=int8, **options)
    except WeightsError as exc:
        if weights is None:
            raise _CannotLoad(f"{NO_WEIGHTS_MESSAGE} ({exc})") from None
        raise _CannotLoad(f"cannot load weights {weights}: {exc}") from None


def _pct(v: float | None, width: int) -> str:
    return f"{'-' if v is None else f'{100 * v:.1f}':>{width}}"


def format_tables(results: dict) -> str:
    """The paper's layout: detection row (AP by height, time), then primary and secondary actions."""
    model = results["model"]
    w = max(len(model), 12)
    lines = [
        f"Detection, AP at IoU 0.5 (%) - {results['frames']} frames, {results['videos']} videos, split {results['data']['split']}",
        f"{'model':<{w}}  {'AP50':>6} {'<16px':>6} {'16-32':>6} {'>=32':>6}   ms/frame (mean ± 2σ, median)",
        f"{model:<{w}}  {_pct(results['det_ap50'], 6)} {_pct(results['det_ap50_small'], 6)} "
        f"{_pct(results['det_ap50_medium'], 6)} {_pct(results['det_ap50_large'], 6)}   "
        f"{results['ms_mean']:.1f} ± {results['ms_2sigma']:.1f}, {results['ms_median']:.1f}",
    ]
    for title, names, aps, m in (
        ("Primary actions", PRIMARY, results["primary_ap"], results["primary_map"]),
        ("Secondary actions", SECONDARY, results["secondary_ap"], results["secondary_map"]),
    ):
        cols = [max(len(n), 5) for n in names]
        lines += [
            "",
            f"{title}, AP at IoU 0.5 (%)" + ("" if m is not None else " - no action head or no ground truth"),
            f"{'model':<{w}}  " + " ".join(f"{n:>{c}}" for n, c in zip(names, cols)) + f" {'mAP':>6}",
            f"{model:<{w}}  " + " ".join(_pct(aps.get(n), c) for n, c in zip(names, cols)) + f" {_pct(m, 6)}",
        ]
    if results.get("id_switches_per_100") is not None:
        t = results["tracking"]
        lines += ["", f"Tracking: {results['id_switches_per_100']:.2f} identity switches per 100 frames "
                      f"({t['id_switches']} switches, {t['matches']} matches, {t['misses']} misses, "
                      f"{t['false_positives']} false positives)"]
    if results.get("bootstrap"):
        b = results["bootstrap"]
        spans = [f"{k} {100 * v[0]:.1f}-{100 * v[1]:.1f}" for k in HEADLINE if (v := b.get(k)) is not None]
        lines += ["", f"{100 * b['level']:.0f} % intervals over {b['resamples']} resamples of the videos (%): " + ", ".join(spans)]
    return "\n".join(lines)


def format_folder_tables(results: dict) -> str:
    """A COCO folder: person AP at IoU 0.3 and 0.5 by height (network-input pixels), time, intervals."""
    model = results["model"]
    w = max(len(model), 12)
    bands = f"{'<16px':>6} {'16-32':>6} {'>=32':>6}"
    cells = []
    for key in COCO_DETECTION:
        cells.append(" ".join(_pct(results[k], 6) for k in (key, *(f"{key}_{b}" for b in HEIGHT_BANDS_PX))))
    ms = "-" if results.get("ms_mean") is None else (
        f"{results['ms_mean']:.1f} ± {0.0 if results['ms_2sigma'] is None else results['ms_2sigma']:.1f}, "
        f"{results['ms_median']:.1f}")
    lines = [
        f"Person detection, AP (%) - {results['frames']} frames, {results['people']} people, COCO folder "
        f"{results['data']['path']}; person height in network-input pixels",
        f"{'model':<{w}}  {'AP30':>6} {bands}  {'AP50':>6} {bands}   ms/frame (mean ± 2σ, median)",
        f"{model:<{w}}  {cells[0]}  {cells[1]}   {ms}",
        f"people found at any score: {_pct(results['det_ap30_recall'], 0)} % at IoU 0.3, "
        f"{_pct(results['det_ap50_recall'], 0)} % at IoU 0.5",
        f"centre-hit AP (a detection's centre inside the person's box, any box size): {_pct(results['det_ap_centre'], 0)} %, "
        f"people found {_pct(results['det_ap_centre_recall'], 0)} %",
    ]
    if results.get("bootstrap"):
        b = results["bootstrap"]
        spans = [f"{k} {100 * v[0]:.1f}-{100 * v[1]:.1f}" for k in (*COCO_DETECTION, "det_ap_centre") if (v := b.get(k)) is not None]
        lines += [f"{100 * b['level']:.0f} % intervals over {b['resamples']} resamples of the images (%): " + ", ".join(spans)]
    lines += ["", "Actions and tracking: not scored (a COCO folder has no action labels and no videos)"]
    return "\n".join(lines)


def _inference_line(info: dict) -> str:
    size = "the weights'" if info["input_wh"] is None else "x".join(str(v) for v in info["input_wh"])
    cols, rows = info["tiles"]
    tiles = "whole frames" if cols * rows == 1 else f"tiles {cols}x{rows}, overlap {info['tile_overlap']:g}"
    return f"Inference: network input {size}, {tiles}"


def _image_ids(collected: Collected, root: Path, split: str, label_set: str, dataset: DataSet) -> list[int]:
    """COCO image ids, by each video's index in the whole data set (split "all"), as convert numbers them."""
    listing = dataset if split == "all" else DataSet.open(root, split="all", label_set=label_set)
    index_of = {v.name: i for i, v in enumerate(listing.videos)}
    return [image_id(index_of[collected.video_names[v]], f) for v, f in collected.frames]


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    tmp.replace(path)


def _check_before_work(args: argparse.Namespace) -> DataSet | CocoFolder:
    """Everything that can be refused without running the model: outputs writable, the data set
    (or COCO folder) readable, with enough frames in the split. ConfigError / DataSetError, one line."""
    ensure_writable_file(args.json, "results file (--json)")
    ensure_writable_file(args.predictions_out, "COCO results file (--predictions-out)")
    ensure_writable_dir(args.plots if args.plots is not None else args.json.parent, "plots folder (--plots)")
    if args.pictures is not None:
        ensure_writable_dir(args.pictures, "pictures folder (--pictures)")
    if CocoFolder.is_one(args.data):
        for flag, value in (("--split", args.split), ("--label-set", args.label_set)):
            if value is not None:
                raise ConfigError(f"expected no {flag} for a COCO folder ({args.data / COCO_FILE}), got {value}")
        return CocoFolder.open(args.data)
    try:
        dataset = DataSet.open(args.data, split=args.split, label_set=args.label_set)
    except DataSetError as exc:
        if args.data.is_dir() and not any((args.data / d).is_dir() for d in ("Labels", "Frames")):
            raise DataSetError(f"{exc} (nor is it a COCO folder: no {args.data / COCO_FILE})") from None
        raise
    if not dataset.videos:
        raise DataSetError(f"expected videos of split {args.split!r} in {args.data}, got none (see --split)")
    frames_to_evaluate(dataset.videos, args.max_frames)
    return dataset


def main(args: argparse.Namespace) -> int:
    coco_folder = CocoFolder.is_one(args.data)
    if not coco_folder:
        args.split = DEFAULT_SPLIT if args.split is None else args.split
        args.label_set = LABEL_SETS[0] if args.label_set is None else args.label_set
    try:
        options = inference.load_options(args.input_wh, args.tiles, args.tile_overlap, args.provider, args.yolo,
                                         args.person_class)
        data = _check_before_work(args)
    except FleetError as exc:
        return fail(PROG, exc, EXIT_USAGE)
    try:
        perception = load_perception(args.weights, args.threads, int8=not args.float, **options)
    except _CannotLoad as exc:
        return fail(PROG, exc, EXIT_WEIGHTS)
    try:
        if coco_folder:
            collected = collect_folder(data, perception, max_frames=args.max_frames, progress=not args.no_progress)
            results = folder_results_of(collected, str(perception.model_id), args.data, data.people)
            boot = FOLDER_BOOTSTRAP if args.bootstrap is None else args.bootstrap
            if boot:
                results["bootstrap"] = folder_bootstrap(collected, boot)
            image_ids = [im.id for im in data.images[:len(collected.frames)]]
            pictures = [(name, data.root / name) for name in collected.video_names]
        else:
            collected = collect(data, perception, max_frames=args.max_frames, progress=not args.no_progress)
            results = results_of(collected, str(perception.model_id), args.data, args.split, args.label_set)
            if args.bootstrap:
                results["bootstrap"] = bootstrap_intervals(collected.gt, collected.pred, args.bootstrap)
            image_ids = _image_ids(collected, args.data, args.split, args.label_set, data) if args.predictions_out else None
            pictures = [(f"{collected.video_names[v]}/{f}", data.videos[v].frame_paths[f]) for v, f in collected.frames]
        results["weights"] = None if args.weights is None else str(args.weights)
        results["network"] = "float" if getattr(perception, "int8", None) is None else "int8"
        results["inference"] = inference.describe(perception, options)
    except FleetError as exc:
        return fail(PROG, exc, EXIT_USAGE)
    print(format_folder_tables(results) if coco_folder else format_tables(results))
    if coco_folder or options:
        print(_inference_line(results["inference"]))
    try:
        _write_json(args.json, results)
        print(f"\nresults: {args.json}")
        if args.predictions_out is not None:
            category = data.category_id if coco_folder else 1
            _write_json(args.predictions_out, coco_results(collected, image_ids, category))
            print(f"COCO predictions: {args.predictions_out}")
        plots = save_pr_curves(results, args.plots if args.plots is not None else args.json.parent, args.json.stem)
    except OSError as exc:
        return fail(PROG, f"expected to write {exc.filename or 'the outputs'}, got {exc.strerror or exc}", EXIT_USAGE)
    print("PR curves: " + (", ".join(str(p) for p in plots) if plots else "none (no curve has ground truth)"))
    if args.pictures is not None:
        try:
            from drone_agent.training.pictures import write_pictures

            # a COCO folder's boxes are loose (they take in the shadow): found is its centre-hit rule there
            shown = write_pictures(args.pictures, pictures, collected.gt, collected.pred, args.pictures_min_score,
                                   None if coco_folder else PICTURES_IOU)
        except OSError as exc:
            return fail(PROG, f"expected to write the pictures into {args.pictures}, got {exc.strerror or exc}", EXIT_USAGE)
        except FleetError as exc:
            return fail(PROG, exc, EXIT_USAGE)
        sheet = "no contact sheet (no person, no false positive)" if shown.sheet is None else (
            f"contact sheet {shown.sheet} ({shown.people_tiles} of {shown.people} people, "
            f"{shown.fp_tiles} of {shown.false_positives} false positives)")
        print(f"pictures: {shown.frames} frames in {shown.folder}, detections >= {args.pictures_min_score:g}; {sheet}")
    return 0
