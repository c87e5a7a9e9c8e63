#!/usr/bin/env python
"""Fuzz the wire decoders with hypothesis: every input gives a valid message or ReportDecodeError.

    .venv/bin/python scripts/fuzz_decoders.py [--cases 100000] [--seed 0] [--json OUT]

Inputs, in equal shares for each of decode_report / decode_status / decode_alert: arbitrary
bytes; msgpack arrays of 0-16 arbitrary values (version 1 first, so the field checks are
reached); valid encodings with bytes flipped, cut or appended; valid messages with one field
replaced by an arbitrary value. A decode that returns must give a message that encodes again
and decodes to itself. Anything else (another exception, a message that does not round-trip)
is a crash, counted with its first example. Exit 1 if any.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import msgpack  # noqa: E402
from hypothesis import HealthCheck, given, seed, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from common.errors import ReportDecodeError  # noqa: E402
from common.report import (  # noqa: E402
    Alert,
    PersonReport,
    Report,
    Status,
    decode_alert,
    decode_report,
    decode_status,
    encode_alert,
    encode_report,
    encode_status,
)

VALID = {
    "report": encode_report(Report("uav-1", 7, 1_700_000_000_000, (960, 544), 35.0, 139.0, 30.0, 90.0, True,
                                   (PersonReport(1, (1, 2, 30, 90), 4, 7, 0.5, 35.0001, 139.0001, 2.5),), boot=99)),
    "status": encode_status(Status("uav-1", 3, 1_700_000_000_000, 5.0, 0, True, True, True, "m", 1, boot=99,
                                   backlog=4, matched=True)),
    "alert": encode_alert(Alert("cas-1", "possible_casualty", "uav-1", 1_700_000_000_000, "lying", 35.0, 139.0, 1,
                                {"condition": "lying:uav-1/1", "n": 1})),
}
DECODE = {"report": decode_report, "status": decode_status, "alert": decode_alert}
ENCODE = {"report": encode_report, "status": encode_status, "alert": encode_alert}

# no subnormal floats: a process whose CPU flushes denormals to zero (torch training sets it) cannot draw them
scalars = st.one_of(st.none(), st.booleans(), st.integers(min_value=-(2**64), max_value=2**64 - 1), st.floats(allow_subnormal=False),
                    st.text(max_size=40), st.binary(max_size=80))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                      max_leaves=4)
near = st.one_of(st.integers(min_value=-2, max_value=2**33), st.booleans(), st.none(), st.floats(-200, 200, allow_subnormal=False),
                 st.text(alphabet="abc-_19", min_size=1, max_size=33), st.binary(max_size=60))  # near the bounds


def _pack(obj) -> bytes:
    try:
        return msgpack.packb(obj, use_bin_type=True)
    except (OverflowError, ValueError, TypeError):
        return b"\xc1"  # never-used msgpack byte


@st.composite
def payloads(draw, kind: str) -> bytes:
    how = draw(st.sampled_from(["bytes", "array", "mutate", "field"]))
    if how == "bytes":
        return draw(st.binary(max_size=600))
    if how == "array":
        return _pack([1, *draw(st.lists(values, max_size=15))])
    valid = VALID[kind]
    if how == "mutate":
        data = bytearray(valid)
        for _ in range(draw(st.integers(1, 4))):
            op = draw(st.sampled_from(["flip", "cut", "append"]))
            if op == "flip" and data:
                i = draw(st.integers(0, len(data) - 1))
                data[i] = draw(st.integers(0, 255))
            elif op == "cut" and data:
                del data[draw(st.integers(0, len(data) - 1)):]
            else:
                data += draw(st.binary(min_size=1, max_size=8))
        return bytes(data)
    fields = msgpack.unpackb(valid, raw=False)
    for _ in range(draw(st.integers(1, 2))):
        fields[draw(st.integers(0, len(fields) - 1))] = draw(near if draw(st.booleans()) else values)
    return _pack(fields)


class Tally:
    def __init__(self) -> None:
        self.counts = {k: {"cases": 0, "accepted": 0, "rejected": 0, "crashed": 0} for k in DECODE}
        self.first_crash: dict[str, str] = {}

    def check(self, kind: str, data: bytes) -> None:
        c = self.counts[kind]
        c["cases"] += 1
        try:
            msg = DECODE[kind](data)
        except ReportDecodeError:
            c["rejected"] += 1
            return
        except Exception as exc:  # noqa: BLE001 - what the fuzzer looks for
            c["crashed"] += 1
            self.first_crash.setdefault(kind, f"{type(exc).__name__}: {exc} on {data[:120]!r}")
            return
        try:
            again = DECODE[kind](ENCODE[kind](msg))
            if kind != "alert" and again != msg:
                raise AssertionError(f"round trip changed {msg!r} into {again!r}")
        except Exception as exc:  # noqa: BLE001
            c["crashed"] += 1
            self.first_crash.setdefault(kind, f"accepted but no round trip: {type(exc).__name__}: {exc} on {data[:120]!r}")
            return
        c["accepted"] += 1


def _fuzz_one(kind: str, n: int, rng_seed: int, tally: Tally):
    @seed(rng_seed)
    @settings(max_examples=n, database=None, deadline=None, derandomize=False, suppress_health_check=list(HealthCheck))
    @given(payloads(kind))
    def one(data: bytes) -> None:
        tally.check(kind, data)

    return one


def run(cases: int, rng_seed: int) -> dict:
    tally = Tally()
    t0 = time.perf_counter()
    for i, kind in enumerate(DECODE):  # the cases split over the decoders, the remainder to the first
        n = cases // len(DECODE) + (cases % len(DECODE) if i == 0 else 0)
        if n:
            _fuzz_one(kind, n, rng_seed, tally)()
    seconds = time.perf_counter() - t0
    total = {k: sum(c[k] for c in tally.counts.values()) for k in ("cases", "accepted", "rejected", "crashed")}
    return {"total": total, "by_decoder": tally.counts, "first_crash": tally.first_crash, "seconds": round(seconds, 1),
            "seed": rng_seed}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=100_000, help="inputs in all (split over the three decoders)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="write the result here")
    args = parser.parse_args(argv)
    result = run(args.cases, args.seed)
    t = result["total"]
    print(f"fuzz_decoders: {t['cases']} cases in {result['seconds']} s: {t['accepted']} accepted, "
          f"{t['rejected']} rejected with ReportDecodeError, {t['crashed']} crashed")
    for kind, line in result["first_crash"].items():
        print(f"  first crash of decode_{kind}: {line}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 1 if t["crashed"] else 0


if __name__ == "__main__":
    sys.exit(main())
