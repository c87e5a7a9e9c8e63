"""scripts/fuzz_decoders.py, bounded: a few hundred cases, none crashes, the counts add up."""

from __future__ import annotations

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "fuzz_decoders.py"


def load():
    spec = importlib.util.spec_from_file_location("fuzz_decoders", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bounded_fuzz_finds_no_crash() -> None:
    fuzz = load()
    result = fuzz.run(300, 1)
    t = result["total"]
    assert t["crashed"] == 0, result["first_crash"]
    assert t["cases"] == 300 and t["accepted"] + t["rejected"] == 300
    assert t["accepted"] > 0 and t["rejected"] > 0  # both paths reached


def test_a_crash_is_counted() -> None:
    fuzz = load()
    tally = fuzz.Tally()
    fuzz.DECODE["report"], saved = (lambda data: 1 / 0), fuzz.DECODE["report"]
    try:
        tally.check("report", b"x")
    finally:
        fuzz.DECODE["report"] = saved
    assert tally.counts["report"]["crashed"] == 1 and "ZeroDivisionError" in tally.first_crash["report"]
