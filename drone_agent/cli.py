"""`drone-agent` entry point: one subcommand per module, only the one used is imported.

Each subcommand module defines ``add_arguments(parser)`` (which may call
``common.cli.set_examples``) and ``main(args) -> int``. Every parser is a ``common.cli.Parser``:
an error is one line ``drone-agent <sub>: <message> (see drone-agent <sub> --help)``, exit 2;
helps show the defaults. ``main`` returns the exit code (0 done, 1 runtime failure, 2 bad
configuration or usage, 3 weights missing or invalid) and never lets one of the project's own
errors (common.errors.FleetError) through as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from common.cli import EXIT_RUNTIME, EXIT_USAGE, EXIT_WEIGHTS, HelpFormatter, Parser, add_version, fail, make_parser
from common.errors import ConfigError, DataSetError, FleetError, KeyExprError, LabelFormatError, SourceError, WeightsError

PROG = "drone-agent"

# subcommand -> (module, one-line help). The drone's runtime (run, detect) never imports
# training code; evaluate and train live on the training side.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("drone_agent.data.synth_cli", "write a synthetic aerial data set in the Okutama-Action layout"),
    "label-video": ("drone_agent.data.moving", "label the people who walk through a fixed camera's video (real frames for training)"),
    "convert": ("drone_agent.data.convert", "convert a data set's labels (e.g. to COCO ground truth)"),
    "evaluate": ("drone_agent.training.evaluate_cli", "evaluate a model on a data set (the paper's tables)"),
    "train": ("drone_agent.training.train", "train a model, stage by stage: detector, box refiner, ActivityNet, joint"),
    "detect": ("drone_agent.detect", "run perception on a video / folder / image / camera, write annotated frames"),
    "run": ("drone_agent.run", "the on-board agent: perception + reports over Zenoh"),
    "export": ("drone_agent.training.export", "export a checkpoint to ONNX"),
    "bench": ("drone_agent.onboard.bench", "time the on-board pipeline beside other detectors' ONNX graphs"),
    "quantize": ("drone_agent.training.quantize_cli", "a copy of a checkpoint whose detector network runs in int8"),
}

EXAMPLES = (
    "drone-agent synth --out data/synth --videos 4 --frames 50 --seed 1",
    "drone-agent run --uav-id d1 --source synthetic:1 --connect tcp/127.0.0.1:7447",
    "drone-agent run --help",
)

# errors a subcommand should have caught itself; if one gets through, it is still one line
_USAGE_ERRORS = (ConfigError, DataSetError, LabelFormatError, SourceError, KeyExprError)


# what the training side needs beyond the on-board install: pip install ".[train]" (scripts/setup.sh adds it)
TRAINING_EXTRAS = ("torch", "tqdm", "pycocotools", "matplotlib", "onnx")


def build_parser(command: str | None) -> argparse.ArgumentParser:
    """The parser; only the module of ``command`` is imported (none for the top-level help)."""
    parser = make_parser(PROG, "On-board perception and tools of the drone fleet.", EXAMPLES)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=Parser)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text, formatter_class=HelpFormatter)
        add_version(p)
        p.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="debug logging")
        p.set_defaults(_parser=p)
        if name != command:
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name and (exc.name or "").split(".")[0] not in TRAINING_EXTRAS:
                raise
            p.set_defaults(_missing=exc.name)
            continue
        module.add_arguments(p)
        p.set_defaults(_main=module.main)
    return parser


def parse(argv: list[str]) -> argparse.Namespace:
    """The parsed arguments; SystemExit (code 2, one line on stderr) on a usage error."""
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command)
    args, extra = parser.parse_known_args(argv)
    if extra:  # reported by the subcommand's parser, so the message names it
        getattr(args, "_parser", parser).error(f"unrecognized arguments: {' '.join(extra)}")
    return args


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = parse(argv)
    except SystemExit as exc:  # --help, --version, a usage error (already printed)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else EXIT_USAGE)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    prog = f"{PROG} {args.command}"
    if getattr(args, "_missing", None):
        return fail(prog, f"expected the training extras for this command, got {args._missing} missing (pip install '.[train]')")
    try:
        return int(args._main(args) or 0)
    except KeyboardInterrupt:
        return fail(prog, "interrupted", 130)
    except WeightsError as exc:
        return fail(prog, exc, EXIT_WEIGHTS)
    except FleetError as exc:
        return fail(prog, exc, EXIT_USAGE if isinstance(exc, _USAGE_ERRORS) else EXIT_RUNTIME)


if __name__ == "__main__":
    sys.exit(main())
