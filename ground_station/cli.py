"""`ground-station`: the fleet's ground station (and `ground-station tail`).

    ground-station --connect tcp/127.0.0.1:7447 --db gs.db [--lying-s 30] [--stale-s 10]
                   [--zone zones.json] [--duration S] [--json-log] [--stats-json PATH]
    ground-station tail --connect tcp/127.0.0.1:7447 [--json] [--duration S]

Shows a live view (redrawn a few times a second on a terminal; plain lines otherwise; JSON
lines with --json-log), stores every report and alert in SQLite, publishes alerts on
fleet/alerts/<id>. SIGTERM / Ctrl-C stop it cleanly (exit 0); the final counters go to stderr
as one line ``ground-station: stats {...}`` and to --stats-json when given.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from pathlib import Path

from common.errors import ConfigError
from common.zenoh_config import add_zenoh_arguments, build_config, settings_from_args

log = logging.getLogger("ground_station")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ground-station", description=__doc__.splitlines()[0],
                                     epilog="subcommand: ground-station tail --help")
    add_zenoh_arguments(parser)
    parser.add_argument("--db", type=Path, required=True, help="SQLite history (created if missing)")
    parser.add_argument("--lying-s", type=float, default=30.0, help="lying this long = possible casualty (default 30)")
    parser.add_argument("--stale-s", type=float, default=10.0, help="no report this long = stale UAV (default 10)")
    parser.add_argument("--zone", type=Path, action="append", default=[], metavar="FILE.json",
                        help='zones {"zones": [{"name", "polygon": [[lat, lon], ...]}]} (repeatable)')
    parser.add_argument("--person-timeout-s", type=float, default=10.0, help="forget a person unseen this long")
    parser.add_argument("--no-fusion", action="store_true", help="do not fuse people seen by several UAVs")
    parser.add_argument("--fusion-gate-m", type=float, default=3.0, help="minimum fusion gate in metres")
    parser.add_argument("--fusion-every-ms", type=int, default=1000, help="run the fusion at most this often (default 1000)")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument("--json-log", action="store_true", help="JSON lines (alerts, UAV changes, stats) instead of the view")
    parser.add_argument("--stats-json", type=Path, metavar="PATH", help="counters as JSON, rewritten every second")
    parser.add_argument("--tick-ms", type=int, default=200, help="rules / view period (default 200)")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["tail"]:
        from ground_station import tail

        return tail.main(argv[1:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from ground_station.alerts import AlertEngine, default_rules, load_zones
    from ground_station.fleet import FleetState, FusionHook
    from ground_station.node import FleetLink, GroundStation, NodeConfig
    from ground_station.store import Store
    from ground_station.view import JsonLogView, PlainView, TtyView

    try:
        config = build_config(settings_from_args(args))
        zones = tuple(z for path in args.zone for z in load_zones(path))
        rules = default_rules(lying_s=args.lying_s, stale_s=args.stale_s, zones=zones)
        if not 10 <= args.tick_ms <= 5000:
            raise ConfigError(f"expected --tick-ms in [10, 5000], got {args.tick_ms}")
        store = Store(args.db)
    except ConfigError as exc:
        print(f"ground-station: {exc}", file=sys.stderr)
        return 2
    fusion = None
    if not args.no_fusion:
        from ground_station.fusion import Fusion

        fusion = FusionHook(Fusion(gate_m=args.fusion_gate_m, window_ms=round(args.person_timeout_s * 1000)),
                            every_ms=args.fusion_every_ms, background=True)
    view = JsonLogView() if args.json_log else (TtyView() if sys.stdout.isatty() else PlainView())
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    import zenoh

    try:
        with store, FleetLink(config) as link:
            gs = GroundStation(link, store, FleetState(person_timeout_ms=round(args.person_timeout_s * 1000)),
                               AlertEngine(rules), fusion=fusion,
                               config=NodeConfig(tick_ms=args.tick_ms, stats_path=args.stats_json))
            show = lambda g, final=False: view.update(g.snapshot, g.stats(with_latency=final), list(g.recent_alerts), final)  # noqa: E731
            gs.run(stop, duration_s=args.duration, on_tick=show)
            show(gs, final=True)
            stats = gs.stats()
    except zenoh.ZError as exc:
        print(f"ground-station: cannot open the Zenoh session: {exc}", file=sys.stderr)
        return 1
    finally:
        if fusion is not None:
            fusion.close()
    print("ground-station: stats " + json.dumps(stats, sort_keys=True), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
