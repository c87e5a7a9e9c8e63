"""`ground-station tail`: every decoded report and alert as it arrives, one line each.

    ground-station tail --connect tcp/127.0.0.1:7447 [--json] [--status] [--duration S]

With ``--json`` each line is a JSON object: reports
``{"kind": "report", "uav", "seq", "stamp_ms", "lat_deg", "lon_deg", "alt_m", "bytes", "people":
[{"track", "xyxy", "primary", "secondary", "conf", "lat_deg", "lon_deg"}, ...], ...}`` (action
names from common/actions.py, null where unknown), alerts ``{"kind": "alert", "type", "uav",
"id", "stamp_ms", "message", ...}``, statuses (``--status``) ``{"kind": "status", ...}``.
Malformed payloads are counted and reported on stderr (rate-limited); the tail goes on.

It starts whether the router is up or not (one line on stderr says it waits for it; it retries)
and keeps running through a router that goes away and comes back. Bad flags: one line, exit 2;
no router within ``--duration``: one line, exit 1.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from typing import TextIO

from common.actions import PRIMARY, SECONDARY_WITH_NONE
from common.cli import EXIT_RUNTIME, EXIT_USAGE, fail, make_parser, positive_float
from common.errors import ConfigError, ReportDecodeError
from common.report import Report, Status, decode_alert, decode_report, decode_status
from common.zenoh_config import add_zenoh_arguments, build_config, check_zenoh_args, settings_from_args, zenoh_message
from ground_station.view import action_name, alert_json, alert_line

log = logging.getLogger("ground_station.tail")


def report_json(r: Report, n_bytes: int, rx_ms: int | None = None) -> dict:
    return {
        "kind": "report", "uav": r.uav, "seq": r.seq, "stamp_ms": r.stamp_ms, "rx_ms": rx_ms,
        "lat_deg": r.lat_deg, "lon_deg": r.lon_deg, "alt_m": r.alt_m, "heading_deg": r.heading_deg,
        "gps_fix": r.gps_fix, "frame_wh": list(r.frame_wh), "bytes": n_bytes,
        "people": [
            {"track": p.track, "xyxy": list(p.xyxy), "primary": action_name(PRIMARY, p.primary),
             "secondary": action_name(SECONDARY_WITH_NONE, p.secondary), "conf": round(p.conf, 3),
             "lat_deg": p.lat_deg, "lon_deg": p.lon_deg, "pos_err_m": p.pos_err_m}
            for p in r.people
        ],
    }


def status_json(s: Status) -> dict:
    return {"kind": "status", "uav": s.uav, "seq": s.seq, "stamp_ms": s.stamp_ms, "fps": s.fps,
            "frames_dropped": s.frames_dropped, "camera_ok": s.camera_ok, "gps_fix": s.gps_fix,
            "link_ok": s.link_ok, "model_id": s.model_id, "queue_depth": s.queue_depth}


def report_line(r: Report, n_bytes: int) -> str:
    acts = Counter(action_name(PRIMARY, p.primary) or "?" for p in r.people)
    people = ", ".join(f"{n} {a}" for a, n in sorted(acts.items()))
    pos = f"@{r.lat_deg:.6f},{r.lon_deg:.6f}" if r.lat_deg is not None else "@?"
    alt = f" alt {r.alt_m:.1f} m" if r.alt_m is not None else ""
    return f"report {r.uav} #{r.seq} {len(r.people)} people{(' (' + people + ')') if people else ''} {pos}{alt} {n_bytes} B"


class Tail:
    """Decodes inbound messages and writes one line each; counts what it could not decode."""

    def __init__(self, out: TextIO, as_json: bool, log_every_ms: int = 10_000):
        self.out, self.as_json = out, as_json
        self.counts: Counter = Counter()
        self.malformed: Counter = Counter()
        self._last_log: dict[str, int] = {}
        self.log_every_ms = log_every_ms

    def handle(self, msg) -> None:
        try:
            if msg.kind == "report":
                r = decode_report(msg.payload)
                line = report_json(r, len(msg.payload), msg.rx_ms) if self.as_json else report_line(r, len(msg.payload))
            elif msg.kind == "alert":
                a = decode_alert(msg.payload)
                line = alert_json(a) if self.as_json else "ALERT" + alert_line(a)
            elif msg.kind == "status":
                s = decode_status(msg.payload)
                line = status_json(s) if self.as_json else (
                    f"status {s.uav} #{s.seq} fps {s.fps:.1f} queue {s.queue_depth} camera "
                    f"{'ok' if s.camera_ok else 'BAD'} gps {'fix' if s.gps_fix else 'no'} model {s.model_id}")
            else:
                return
        except ReportDecodeError as exc:
            self.malformed[msg.key] += 1
            last = self._last_log.get(msg.key)
            if last is None or msg.rx_ms - last >= self.log_every_ms:
                self._last_log[msg.key] = msg.rx_ms
                log.warning("malformed %s on %s (%d so far): %s", msg.kind, msg.key, self.malformed[msg.key], exc)
            return
        self.counts[msg.kind] += 1
        self.out.write((json.dumps(line, sort_keys=True) if self.as_json else line) + "\n")
        self.out.flush()


PROG = "ground-station tail"
EXAMPLES = [
    "ground-station tail --connect tcp/127.0.0.1:7447",
    "ground-station tail --connect tcp/127.0.0.1:7447 --json --status | jq 'select(.kind == \"alert\")'",
    "ground-station tail --connect tcp/127.0.0.1:7447 --json --duration 60 > reports.jsonl",
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(parser)
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument("--status", action="store_true", help="also print UAV status messages")
    parser.add_argument("--duration", type=positive_float, metavar="S", help="stop after S seconds; not given: run until stopped")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def build_parser() -> argparse.ArgumentParser:
    parser = make_parser(PROG, __doc__.splitlines()[0].replace("`", ""), examples=EXAMPLES)
    add_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from ground_station.cli import link_failure, say
    from ground_station.node import FleetLink  # the Zenoh side

    try:
        check_zenoh_args(args)
        config = build_config(settings_from_args(args))
    except ConfigError as exc:
        return fail(PROG, zenoh_message(exc), EXIT_USAGE)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    tail = Tail(sys.stdout, args.json)
    end = None if args.duration is None else time.monotonic() + args.duration
    try:
        with FleetLink(config, reports=True, statuses=args.status, alive=False, alerts=True, on_event=say(PROG)) as link:
            while not stop.is_set() and (end is None or time.monotonic() < end) and link.error is None:
                msg = link.get(0.2)
                if msg is not None:
                    tail.handle(msg)
            drops = link.drops
            error = link_failure(link, stop.is_set(), args.duration)
    except ConfigError as exc:
        return fail(PROG, exc, EXIT_USAGE)
    except BrokenPipeError:  # `tail | head`: quiet exit
        sys.stdout = open(os.devnull, "w")
        return 0
    print(f"ground-station tail: {dict(tail.counts)} printed, malformed {dict(tail.malformed)}, inbox drops {drops}",
          file=sys.stderr)
    if error is not None:
        return fail(PROG, error, EXIT_RUNTIME)
    return 0
