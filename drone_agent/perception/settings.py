"""Reading a checkpoint's settings across versions: keys of removed modes are accepted only at the
value that meant "off", so an older file that never used the mode still loads, and one that did
is refused with a clear message instead of running something else."""

from __future__ import annotations

from common.errors import WeightsError


def retired_settings(d: dict, retired: dict, known: set[str], where: str, strict: bool = False) -> dict:
    """The entries of ``d`` that are in ``known``. A key of ``retired`` is dropped when its value is the
    retired "off" value (None there: any value, the setting only tuned a removed mode); otherwise
    WeightsError. Other keys are ignored, or refused with ``strict``."""
    out = {}
    for key, value in d.items():
        if key in known:
            out[key] = value
        elif key in retired:
            off = retired[key]
            if off is not None and value != off:
                raise WeightsError(f"expected {where} settings this version runs, got {key}={value!r} "
                                   f"(a mode that was removed; only {key}={off!r} loads)")
        elif strict:
            raise WeightsError(f"expected {where} settings among {sorted(known)}, got unknown {key!r}")
    return out
