"""Sorting of frame file names the way people number them (2.jpg before 10.jpg)."""

import re
from pathlib import Path

_DIGITS = re.compile(r"(\d+)")


def natural_key(path: str | Path) -> list:
    """Sort key: digit runs compare as numbers, the rest as text."""
    return [int(t) if t.isdigit() else t for t in _DIGITS.split(Path(path).name)]
