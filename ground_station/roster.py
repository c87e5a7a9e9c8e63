"""The fleet roster: the UAV ids a ground station takes messages from (``--roster FILE``).

One id a line; blank lines and ``#`` comments are ignored; every id must be a valid UAV id
(common/keys.py). An empty roster is valid (nothing is taken) but said so by the caller.
"""

from __future__ import annotations

from pathlib import Path

from common.errors import ConfigError, KeyExprError
from common.keys import validate_uav_id

MAX_ROSTER = 10_000


def parse_roster(text: str, where: str = "roster") -> frozenset[str]:
    ids = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            ids.append(validate_uav_id(line))
        except KeyExprError as exc:
            raise ConfigError(f"expected one UAV id a line in {where}, got {line!r} on line {n}: {exc}") from None
    if len(ids) > MAX_ROSTER:
        raise ConfigError(f"expected at most {MAX_ROSTER} UAV ids in {where}, got {len(ids)}")
    return frozenset(ids)


def load_roster(path: str | Path) -> frozenset[str]:
    """The ids of a roster file (ConfigError if unreadable or malformed)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"expected a readable roster file (--roster), got {str(path)!r}: {exc}") from None
    return parse_roster(text, f"roster {str(path)!r}")
