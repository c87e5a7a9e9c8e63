"""`drone-agent` entry point: one subcommand per module, only the one used is imported.

Each subcommand module defines ``add_arguments(parser)`` and ``main(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# subcommand -> (module, one-line help). The drone's runtime (run, detect) never imports
# training code; evaluate and train live on the training side.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("drone_agent.data.synth_cli", "write a synthetic aerial data set in the Okutama-Action layout"),
    "convert": ("drone_agent.data.convert", "convert a data set's labels (e.g. to COCO ground truth)"),
    "evaluate": ("drone_agent.training.evaluate_cli", "evaluate a model on a data set (the paper's tables)"),
    "train": ("drone_agent.training.train", "train the detector or the joint model"),
    "detect": ("drone_agent.detect", "run perception on a video / folder / image / camera, write annotated frames"),
    "run": ("drone_agent.run", "the on-board agent: perception + reports over Zenoh"),
    "export": ("drone_agent.training.export", "export a checkpoint to ONNX"),
    "quantize": ("drone_agent.training.quantize_cli", "a copy of a checkpoint whose detector network runs in int8"),
}


def build_parser(command: str | None) -> argparse.ArgumentParser:
    """The parser; only the module of ``command`` is imported (none for the top-level help)."""
    parser = argparse.ArgumentParser(prog="drone-agent", description="On-board perception and tools of the drone fleet.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name != command:
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            p.set_defaults(_missing=module_name)
            continue
        module.add_arguments(p)
        p.set_defaults(_main=module.main)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(command).parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if getattr(args, "_missing", None):
        print(f"drone-agent {args.command}: not available in this build ({args._missing} missing)", file=sys.stderr)
        return 2
    return int(args._main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
