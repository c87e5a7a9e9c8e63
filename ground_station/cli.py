"""`ground-station`: the fleet's ground station (and `ground-station tail`).

    ground-station --connect tcp/127.0.0.1:7447 --db gs.db [--lying-s 30] [--stale-s 10]
                   [--zone zones.json] [--duration S] [--json-log] [--stats-json PATH]
                   [--roster FILE | --max-uavs N] [--clock-skew-s S]
    ground-station tail --connect tcp/127.0.0.1:7447 [--json] [--duration S]

Shows a live view (redrawn a few times a second on a terminal; plain lines otherwise; JSON
lines with --json-log), stores every report and alert in SQLite, publishes alerts on
fleet/alerts/<id>. SIGTERM / Ctrl-C stop it cleanly (exit 0); the final counters go to stderr
as one line ``ground-station: stats {...}`` and to --stats-json when given.

It starts whether the router is up or not: it says once on stderr that it is waiting for the
router and retries until one answers, and it keeps running through a router that goes away and
comes back. Every flag, path and file is checked before that: a bad one is one line on stderr,
``ground-station: <what was wrong, what was expected>``, exit 2. Exit 1: the session could not
be set up, or no router answered within ``--duration``.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from pathlib import Path

from common.cli import EXIT_RUNTIME, EXIT_USAGE, fail, make_parser, non_negative_int, positive_float, positive_int
from common.errors import ConfigError
from common.zenoh_config import add_zenoh_arguments, build_config, check_zenoh_args, settings_from_args, zenoh_message
from ground_station.fleet import DEFAULT_MAX_UAVS
from ground_station.roster import load_roster
from ground_station.sequence import DEFAULT_SKEW_MS

log = logging.getLogger("ground_station")
PROG = "ground-station"
TICK_MS_RANGE = (10, 5000)
DESCRIPTION = """the fleet's ground station: a live view, the SQLite history, the alerts (published on fleet/alerts/<id>).

Starts whether the router is up or not (says once that it waits for it, and retries); keeps
running through a router that goes away and comes back. Exit codes: 0 done (--duration, SIGTERM,
Ctrl-C), 1 the session could not be set up or no router answered within --duration, 2 bad flags,
paths or files (checked before anything starts). Subcommand: ground-station tail --help."""
EXAMPLES = [
    "ground-station --connect tcp/127.0.0.1:7447 --db runs/gs.db",
    "ground-station --connect tcp/10.0.0.1:7447 --db gs.db --zone river.json --lying-s 20 --json-log --stats-json gs-stats.json",
    "ground-station --connect tcp/127.0.0.1:7447 --db gs.db --http 127.0.0.1:8080 --basemap area.png",
    "ground-station tail --connect tcp/127.0.0.1:7447 --json",
]


def build_parser() -> argparse.ArgumentParser:
    parser = make_parser(PROG, DESCRIPTION, examples=EXAMPLES)
    add_zenoh_arguments(parser)
    parser.add_argument("--db", type=Path, required=True, metavar="FILE.db", help="SQLite history (created if missing; required)")
    parser.add_argument("--lying-s", type=positive_float, default=30.0, metavar="S", help="lying this long = possible casualty")
    parser.add_argument("--stale-s", type=positive_float, default=10.0, metavar="S", help="no report this long = stale UAV")
    parser.add_argument("--zone", type=Path, action="append", default=[], metavar="FILE.json",
                        help='zones {"zones": [{"name", "polygon": [[lat, lon], ...]}]} (repeatable)')
    parser.add_argument("--person-timeout-s", type=positive_float, default=10.0, metavar="S", help="forget a person unseen this long")
    parser.add_argument("--no-fusion", action="store_true", help="do not fuse people seen by several UAVs")
    parser.add_argument("--fusion-gate-m", type=positive_float, default=3.0, metavar="M",
                        help="minimum fusion gate in metres, at most 25")
    parser.add_argument("--fusion-every-ms", type=non_negative_int, default=1000, metavar="MS",
                        help="run the fusion at most this often (0: every tick)")
    parser.add_argument("--duration", type=positive_float, metavar="S", help="stop after S seconds; not given: run until stopped")
    parser.add_argument("--json-log", action="store_true", help="JSON lines (alerts, UAV changes, stats) instead of the view")
    parser.add_argument("--stats-json", type=Path, metavar="PATH", help="counters as JSON, rewritten every second")
    trust = parser.add_argument_group("trust", "which UAVs and which values are taken")
    trust.add_argument("--roster", type=Path, metavar="FILE",
                       help="the fleet's UAV ids, one a line (# comments); messages of any other id are refused and counted")
    trust.add_argument("--max-uavs", type=non_negative_int, default=DEFAULT_MAX_UAVS, metavar="N",
                       help="without --roster: the first N ids heard are taken, later new ids refused and counted "
                            f"(one alert; default {DEFAULT_MAX_UAVS})")
    trust.add_argument("--clock-skew-s", type=positive_float, default=DEFAULT_SKEW_MS / 1000, metavar="S",
                       help="reports stamped more than S ahead of this clock are refused; older than S, stored as late "
                            f"(default {DEFAULT_SKEW_MS / 1000:g})")
    parser.add_argument("--tick-ms", type=positive_int, default=200, metavar="MS",
                        help=f"rules / view period, {TICK_MS_RANGE[0]} to {TICK_MS_RANGE[1]}")
    parser.add_argument("--http", metavar="HOST:PORT",
                        help="serve the operator's page (map, alerts, crops) at http://HOST:PORT/ (port 0: any free one); off by default")
    parser.add_argument("--basemap", type=Path, metavar="FILE",
                        help="the page's base map: FILE.mbtiles, or an image with a world file beside it (or --basemap-bounds); "
                             "default: a metric grid")
    parser.add_argument("--basemap-bounds", metavar="S,W,N,E", help="where an image --basemap lies, in degrees")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def say(prog: str):
    """One line ``<prog>: <line>`` on stderr, flushed (the link's events: waiting, connected, lost, back)."""
    def _say(line: str) -> None:
        print(f"{prog}: {line}", file=sys.stderr, flush=True)
    return _say


def link_failure(link, stopped: bool, duration_s: float | None) -> str | None:
    """Why a run's link came to nothing: its error, or no router before --duration ran out; None
    when it opened or the run was stopped."""
    if link.error is not None or link.is_open or stopped:
        return link.error
    return (f"cannot open the Zenoh session: no router answered at {' '.join(link.endpoints) or '(config)'} "
            f"in {link.open_attempts} attempt(s) within --duration {duration_s:g} s")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["tail"]:
        from ground_station import tail

        return tail.main(argv[1:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from common.cli import ensure_file, ensure_writable_file
    from ground_station.alerts import AlertEngine, default_rules, load_zones
    from ground_station.fleet import FleetState, FusionHook
    from ground_station.node import FleetLink, GroundStation, NodeConfig
    from ground_station.store import Store
    from ground_station.view import JsonLogView, PlainView, TtyView

    # every check before the session and the loop start
    web = None
    try:
        check_zenoh_args(args)
        config = build_config(settings_from_args(args))
        for path in args.zone:
            ensure_file(path, "zone file (--zone)")
        zones = tuple(z for path in args.zone for z in load_zones(path))
        rules = default_rules(lying_s=args.lying_s, stale_s=args.stale_s, zones=zones)
        if not TICK_MS_RANGE[0] <= args.tick_ms <= TICK_MS_RANGE[1]:
            raise ConfigError(f"expected --tick-ms in [{TICK_MS_RANGE[0]}, {TICK_MS_RANGE[1]}], got {args.tick_ms}")
        fusion_step = None
        if not args.no_fusion:
            from ground_station.fusion import Fusion

            try:
                fusion_step = Fusion(gate_m=args.fusion_gate_m, window_ms=round(args.person_timeout_s * 1000))
            except ValueError:
                raise ConfigError(f"expected --fusion-gate-m in (0, 25] m, got {args.fusion_gate_m:g}") from None
        roster = None if args.roster is None else load_roster(args.roster)
        ensure_writable_file(args.stats_json, "stats file (--stats-json)")
        ensure_writable_file(args.db, "SQLite database (--db)")
        if args.http is not None or args.basemap is not None or args.basemap_bounds is not None:
            from ground_station.web import start_web

            web = start_web(args.http, args.basemap, args.basemap_bounds, zones)
        store = Store(args.db)
    except ConfigError as exc:
        if web is not None:
            web.close()
        return fail(PROG, zenoh_message(exc), EXIT_USAGE)
    if web is not None:
        say(PROG)(f"operator page at {web.url}")
    fusion = None
    if fusion_step is not None:
        fusion = FusionHook(fusion_step, every_ms=args.fusion_every_ms, background=True)
    view = JsonLogView() if args.json_log else (TtyView() if sys.stdout.isatty() else PlainView())
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())

    try:
        with store, FleetLink(config, acks=True, on_event=say(PROG)) as link:
            fleet = FleetState(person_timeout_ms=round(args.person_timeout_s * 1000), roster=roster,
                               max_uavs=args.max_uavs, skew_ms=round(args.clock_skew_s * 1000))
            gs = GroundStation(link, store, fleet,
                               AlertEngine(rules), fusion=fusion,
                               config=NodeConfig(tick_ms=args.tick_ms, stats_path=args.stats_json))
            if web is not None:
                web.attach(gs, link)
            show = lambda g, final=False: view.update(g.snapshot, g.stats(with_latency=final), list(g.recent_alerts), final)  # noqa: E731

            def on_tick(g: GroundStation) -> None:
                show(g)
                if web is not None:
                    web.publish_from(g)
                if link.error is not None:  # the session opened but could not subscribe: nothing to wait for
                    stop.set()

            gs.run(stop, duration_s=args.duration, on_tick=on_tick)
            show(gs, final=True)
            stats = gs.stats()
            error = link_failure(link, stop.is_set(), args.duration)
    except ConfigError as exc:
        return fail(PROG, exc, EXIT_USAGE)
    except OSError as exc:  # the stats file or the database became unwritable while running
        return fail(PROG, f"cannot write {exc.filename or 'a file'}: {exc.strerror or exc}", EXIT_RUNTIME)
    finally:
        if fusion is not None:
            fusion.close()
        if web is not None:
            web.close()
    print("ground-station: stats " + json.dumps(stats, sort_keys=True), file=sys.stderr)
    if error is not None:
        return fail(PROG, error, EXIT_RUNTIME)
    return 0


if __name__ == "__main__":
    sys.exit(main())
