#!/usr/bin/env python
"""Soak of the field system through router kills: reports lost, ground-station CPU, p99 latency.

    .venv/bin/python scripts/soak_field.py [--uavs 50] [--rate 5] [--duration 600] [--kills 3]
                                           [--down 5] [--json OUT]

A field-router on 127.0.0.1, a ground-station process, and one process of publishers: ``--uavs``
agent nodes (drone_agent/node.py, each its own Zenoh session, liveliness token and
store-and-forward outbox) putting reports built with the project's encoder (4 people each, a
boot id per UAV) at ``--rate`` Hz for ``--duration`` s. The router is SIGKILLed ``--kills`` times,
evenly spread, and restarted on the same port after ``--down`` s. Then the publishers drain their
outboxes (at most ``--drain`` s) and everything stops.

Figures: reports produced; stored by the ground station (distinct (uav, boot, seq) rows in its
SQLite); lost = produced - stored (goal 0) and the ground station's own count; the outboxes'
queued / forwarded / fell-off; the ground station's CPU (its /proc utime+stime over the sending
window / wall, Zenoh's threads included); its capture->decode latency of live reports (median,
p99: replayed ones are history, not latency). Every process is a child of this one, stopped by PID.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.report import PersonReport, Report, encode_report  # noqa: E402
from common.router import RouterProcess, free_tcp_endpoint  # noqa: E402

CLK_TCK = os.sysconf("SC_CLK_TCK")
ORIGIN = (35.6895, 139.6917)


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / CLK_TCK


def make_report(uav: str, boot: int, seq: int, stamp_ms: int, rng: random.Random, base: tuple[float, float]) -> bytes:
    people = tuple(PersonReport(i + 1, (100 + 20 * i, 100, 114 + 20 * i, 140), rng.randrange(5), rng.randrange(8), 0.8,
                                base[0] + rng.uniform(-2e-4, 2e-4), base[1] + rng.uniform(-2e-4, 2e-4), 2.0)
                   for i in range(4))
    return encode_report(Report(uav, seq, stamp_ms, (960, 544), base[0], base[1], 40.0, 90.0, True, people, boot=boot))


# -- the publishers' process -------------------------------------------------------------------


def publishers(args) -> int:
    from common.zenoh_config import ZenohSettings
    from drone_agent.node import AgentNode
    from drone_agent.outbox import Outbox, OutboxConfig

    rng = random.Random(args.seed)
    names = [f"soak-{i:03d}" for i in range(args.uavs)]
    nodes = {u: AgentNode(u, ZenohSettings(connect=(args.connect,)), outbox=Outbox(OutboxConfig(catchup_hz=args.catchup)))
             for u in names}
    for node in nodes.values():
        node.open()
    boots = {u: rng.getrandbits(32) for u in names}
    bases = {u: (ORIGIN[0] + rng.uniform(-0.01, 0.01), ORIGIN[1] + rng.uniform(-0.01, 0.01)) for u in names}
    produced = dict.fromkeys(names, 0)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    for node in nodes.values():
        node.wait_open(30)
    print("publishers ready", flush=True)
    t0 = time.monotonic()
    period = 1.0 / args.rate
    tick = 0
    while not stop.is_set() and time.monotonic() - t0 < args.duration:
        stamp_ms = time.time_ns() // 1_000_000
        for u in names:
            nodes[u].put_report(make_report(u, boots[u], produced[u], stamp_ms, rng, bases[u]), stamp_ms)
            produced[u] += 1
        tick += 1
        stop.wait(max(0.0, t0 + tick * period - time.monotonic()))
    drain_end = time.monotonic() + args.drain
    while time.monotonic() < drain_end and any(len(n.outbox) for n in nodes.values()):
        time.sleep(0.2)
    time.sleep(1.0)  # the last forwarded ones on their way
    out = {}
    for u, node in nodes.items():
        k = node.counters()
        out[u] = {"produced": produced[u], "sent_live": k.reports_sent, "queued": node.outbox.queued,
                  "forwarded": k.forwarded, "fell_off": k.outbox_dropped, "backlog": k.backlog, "boot": boots[u]}
    for node in nodes.values():
        node.close()
    Path(args.out).write_text(json.dumps(out))
    return 0


# -- the conductor -----------------------------------------------------------------------------


def conduct(args) -> dict:
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="soak-"))
    work.mkdir(parents=True, exist_ok=True)
    endpoint = free_tcp_endpoint()
    db, stats_path, pub_out = work / "gs.db", work / "stats.json", work / "publishers.json"
    router = RouterProcess([endpoint])
    gs = subprocess.Popen([sys.executable, "-m", "ground_station.cli", "--connect", endpoint, "--db", str(db),
                           "--stats-json", str(stats_path), "--json-log", "--stale-s", "60",
                           "--max-uavs", str(args.uavs + 10)], cwd=ROOT, stdout=subprocess.DEVNULL,
                          stderr=open(work / "gs.log", "w"))
    pubs = None
    kills_done = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not json.loads(stats_path.read_text() if stats_path.exists() else "{}").get("link_ok"):
            time.sleep(0.2)
        pubs = subprocess.Popen([sys.executable, __file__, "--publishers-only", "--connect", endpoint, "--uavs", str(args.uavs),
                                 "--rate", str(args.rate), "--duration", str(args.duration), "--drain", str(args.drain),
                                 "--catchup", str(args.catchup), "--seed", str(args.seed), "--out", str(pub_out)],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=open(work / "publishers.log", "w"), text=True)
        assert pubs.stdout.readline().startswith("publishers ready"), "the publishers did not start"
        t0, c0 = time.monotonic(), cpu_s(gs.pid)
        for k in range(args.kills):
            at = t0 + args.duration * (k + 1) / (args.kills + 1)
            time.sleep(max(0.0, at - time.monotonic()))
            os.kill(router.proc.pid, signal.SIGKILL)
            router.stop(timeout_s=5)
            killed = time.monotonic()
            time.sleep(args.down)
            router = RouterProcess([endpoint])
            kills_done.append({"at_s": round(killed - t0, 1), "down_s": round(time.monotonic() - killed, 1)})
        time.sleep(max(0.0, t0 + args.duration - time.monotonic()))
        wall, cpu = time.monotonic() - t0, cpu_s(gs.pid) - c0
        pubs.wait(timeout=args.drain + 60)
        time.sleep(2.0)
    finally:
        if pubs is not None and pubs.poll() is None:
            pubs.terminate()
            pubs.wait(timeout=30)
        gs.send_signal(signal.SIGTERM)
        try:
            gs.wait(timeout=30)
        except subprocess.TimeoutExpired:
            gs.kill()
            gs.wait()
        router.stop()
    published = json.loads(pub_out.read_text())
    stats = json.loads(stats_path.read_text())
    con = sqlite3.connect(db)
    stored = dict(con.execute("SELECT uav, COUNT(DISTINCT seq) FROM reports WHERE boot IS NOT NULL GROUP BY uav"))
    dup_rows = con.execute("SELECT COUNT(*) - COUNT(DISTINCT uav || '/' || boot || '/' || seq) FROM reports"
                           " WHERE boot IS NOT NULL").fetchone()[0]
    produced = sum(p["produced"] for p in published.values())
    lost = sum(max(0, p["produced"] - stored.get(u, 0)) for u, p in published.items())
    return {
        "uavs": args.uavs, "rate_hz": args.rate, "duration_s": args.duration, "kills": kills_done,
        "produced": produced, "stored": sum(stored.values()), "lost": lost, "duplicate_rows": dup_rows,
        "gs_lost": stats.get("lost"), "gs_late": stats.get("late"),
        "queued": sum(p["queued"] for p in published.values()), "forwarded": sum(p["forwarded"] for p in published.values()),
        "fell_off": sum(p["fell_off"] for p in published.values()), "left_in_outbox": sum(p["backlog"] for p in published.values()),
        "gs_cpu_percent": round(100 * cpu / wall, 1), "latency_ms_live": stats.get("latency_ms"),
        "alerts": [t for (t,) in con.execute("SELECT type FROM alerts")], "work_dir": str(work),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--uavs", type=int, default=50)
    p.add_argument("--rate", type=float, default=5.0)
    p.add_argument("--duration", type=float, default=600.0)
    p.add_argument("--kills", type=int, default=3)
    p.add_argument("--down", type=float, default=5.0)
    p.add_argument("--drain", type=float, default=120.0, help="time for the outboxes to empty after the run")
    p.add_argument("--catchup", type=float, default=20.0, help="each outbox's catch-up rate, reports/s")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path)
    p.add_argument("--work", type=Path, help="folder for the database, stats and logs (default: a new temporary one)")
    p.add_argument("--publishers-only", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--connect", help=argparse.SUPPRESS)
    p.add_argument("--out", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.publishers_only:
        return publishers(args)
    result = conduct(args)
    lat = result["latency_ms_live"] or {}
    print(f"soak: {result['uavs']} UAVs x {result['rate_hz']:g} Hz x {result['duration_s']:g} s, "
          f"{len(result['kills'])} router kills: produced {result['produced']}, stored {result['stored']}, "
          f"lost {result['lost']} (ground station says {result['gs_lost']}), late {result['gs_late']}, "
          f"duplicate rows {result['duplicate_rows']}, outboxes queued {result['queued']} / forwarded {result['forwarded']}"
          f" / fell off {result['fell_off']}; ground-station CPU {result['gs_cpu_percent']} % of a core; live latency "
          f"median {lat.get('median')} ms, p99 {lat.get('p99')} ms; alerts {sorted(set(result['alerts']))}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0 if result["lost"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
