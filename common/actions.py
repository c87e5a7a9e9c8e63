"""Action classes of Okutama-Action, in the fixed order every module uses.

Indices are part of the wire contract (reports carry actions as small ints) and of the model
heads: never reorder, only append.
"""

PRIMARY: tuple[str, ...] = ("Standing", "Walking", "Running", "Sitting", "Lying")
SECONDARY: tuple[str, ...] = (
    "Carrying",
    "Pushing/Pulling",
    "Calling",
    "Reading",
    "Drinking",
    "Hand Shaking",
    "Hugging",
)
NONE = "none"
# Secondary head outputs len(SECONDARY) + 1 classes; the last one is "none".
SECONDARY_WITH_NONE: tuple[str, ...] = SECONDARY + (NONE,)
SECONDARY_NONE_INDEX = len(SECONDARY)

_PRIMARY_INDEX = {name.lower(): i for i, name in enumerate(PRIMARY)}
_SECONDARY_INDEX = {name.lower(): i for i, name in enumerate(SECONDARY_WITH_NONE)}


def primary_index(name: str) -> int | None:
    """Index of a primary action name (case-insensitive), None if it is not one."""
    return _PRIMARY_INDEX.get(name.lower())


def secondary_index(name: str) -> int | None:
    """Index of a secondary action name (case-insensitive, "none" included), None otherwise."""
    return _SECONDARY_INDEX.get(name.lower())
