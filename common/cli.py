"""What every command line of the project shares: ``--version``, helps with defaults and examples,
one-line errors, and argument types that refuse nonsense before any work starts.

An expected fault (a bad flag value, a missing or unwritable path, no data) is one line on
stderr, ``<command>: <what was wrong, what was expected>``, and exit code 2 (``EXIT_USAGE``);
weights that are missing or invalid exit 3 (``EXIT_WEIGHTS``). No traceback for either.

    parser = make_parser("drone-agent synth", __doc__, examples=["drone-agent synth --out data/s --videos 4"])
    parser.add_argument("--videos", type=positive_int, default=20, help="videos to write")
    ...
    try:
        ensure_writable_file(args.json)
    except ConfigError as exc:
        return fail("drone-agent synth", exc)
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

from common import __version__
from common.errors import ConfigError

EXIT_RUNTIME = 1
EXIT_USAGE = 2
EXIT_WEIGHTS = 3


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults after every option's help (not where there is none to show: a required option, a flag,
    an unset value), descriptions and examples kept as written."""

    def _format_action(self, action: argparse.Action) -> str:
        if action.help is None and action.option_strings and not action.required \
                and action.default not in (None, False, argparse.SUPPRESS):
            action = copy.copy(action)  # an option without help still shows its default
            action.help = "default: %(default)s"
        return super()._format_action(action)

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.help and action.help.startswith("default: %(default)"):
            return action.help
        if action.required or action.default in (None, False, argparse.SUPPRESS) or "(default" in (action.help or ""):
            return action.help or ""
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line, ``<prog>: <message>``, exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: {message} (see {self.prog} --help)\n")


def make_parser(prog: str, description: str | None, examples: Sequence[str] = (), **kwargs) -> Parser:
    """A ``Parser`` with ``--version``, defaults in the help and the examples after the options."""
    epilog = "examples:\n" + "\n".join(f"  {e}" for e in examples) if examples else None
    parser = Parser(prog=prog, description=description, epilog=epilog, formatter_class=HelpFormatter, **kwargs)
    add_version(parser)
    return parser


def add_version(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")


def set_examples(parser: argparse.ArgumentParser, examples: Sequence[str]) -> None:
    """Examples shown after the options of an existing (sub)parser."""
    parser.epilog = "examples:\n" + "\n".join(f"  {e}" for e in examples)
    parser.formatter_class = HelpFormatter


def fail(prog: str, message: object, code: int = EXIT_USAGE) -> int:
    """Print ``<prog>: <message>`` (first line only) to stderr and return ``code``."""
    text = str(message).strip().splitlines()[0] if str(message).strip() else type(message).__name__
    print(f"{prog}: {text}", file=sys.stderr)
    return code


# --------------------------------------------------------------------------- argument types


def _number(kind: Callable, text: str, ok: Callable[[float], bool], expected: str):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text}")
    return value


def positive_int(text: str) -> int:
    return _number(int, text, lambda v: v >= 1, "an integer >= 1")


def non_negative_int(text: str) -> int:
    return _number(int, text, lambda v: v >= 0, "an integer >= 0")


def positive_float(text: str) -> float:
    return _number(float, text, lambda v: v > 0 and v != float("inf"), "a number > 0")


def non_negative_float(text: str) -> float:
    return _number(float, text, lambda v: 0 <= v < float("inf"), "a number >= 0")


def unit_interval(text: str) -> float:
    """A probability or confidence: a number in [0, 1]."""
    return _number(float, text, lambda v: 0.0 <= v <= 1.0, "a number in [0, 1]")


def number_in(lo: float, hi: float, *, open_lo: bool = False, open_hi: bool = False) -> Callable[[str], float]:
    """An argparse type: a number in [lo, hi] (an open end with ``open_lo`` / ``open_hi``)."""
    expected = f"a number in {'(' if open_lo else '['}{lo:g}, {hi:g}{')' if open_hi else ']'}"
    return lambda text: _number(float, text, lambda v: (lo < v if open_lo else lo <= v) and (v < hi if open_hi else v <= hi),
                                expected)


def finite_float(text: str) -> float:
    """An argparse type: any finite number."""
    return _number(float, text, math.isfinite, "a finite number")


def pair_of_ints(form: str, lo: int, hi: int, multiple: int = 1) -> Callable[[str], tuple[int, int]]:
    """An argparse type: two integers written ``AxB`` (``form`` names them, e.g. "WxH"), each in
    [lo, hi] and a multiple of ``multiple``; returns (a, b)."""
    rule = f"integers in [{lo}, {hi}]" + (f" that are multiples of {multiple}" if multiple > 1 else "")
    expected = f"{form} with {rule}"

    def parse(text: str) -> tuple[int, int]:
        parts = text.lower().split("x")
        if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        a, b = (int(p) for p in parts)
        if not all(lo <= v <= hi and v % multiple == 0 for v in (a, b)):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text}")
        return a, b

    return parse


# --------------------------------------------------------------------------- paths, checked before work


def ensure_writable_file(path: str | Path | None, what: str = "output file") -> None:
    """ConfigError unless ``path`` can be written: its folder exists or can be made, and is writable.
    Makes the folder; writes nothing else. None passes (an optional output not asked for)."""
    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"expected a writable {what}, got {p}, which is a folder")
    _ensure_dir(p.parent if str(p.parent) else Path("."), what, p)


def ensure_writable_dir(path: str | Path, what: str = "output folder") -> None:
    """ConfigError unless ``path`` is (or can be made) a writable folder. Makes it."""
    _ensure_dir(Path(path), what, Path(path))


def _ensure_dir(folder: Path, what: str, shown: Path) -> None:
    for parent in (folder, *folder.parents):
        if parent.exists() and not parent.is_dir():
            raise ConfigError(f"expected a writable {what}, got {shown}: {parent} is a file, not a folder")
        if parent.exists():
            break
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"expected a writable {what}, got {shown} ({exc.strerror or exc})") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ConfigError(f"expected a writable {what}, got {shown}: no write permission in {folder}")


def ensure_file(path: str | Path, what: str = "input file") -> None:
    """ConfigError unless ``path`` is an existing readable file."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"expected an existing {what}, got {p}" + (" (a folder)" if p.is_dir() else ""))
    if not os.access(p, os.R_OK):
        raise ConfigError(f"expected a readable {what}, got {p}: no read permission")
