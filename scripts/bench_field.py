#!/usr/bin/env python
"""Field-system benchmark: report sizes, capture-to-ground-station latency, ground-station CPU.

    .venv/bin/python scripts/bench_field.py [--out runs/bench_field.json] [--quick]

1. Report bytes for 0, 1, 4, 16 people (typical values and the format's worst case).
2. Latency: a field-router on 127.0.0.1, a ground-station process, 3 "agent" processes each
   publishing one UAV's reports stamped at capture (inference excluded; a publisher stamps on a
   whole millisecond so the ms wire stamp loses nothing). Measured at the ground station's
   decode: its ``latency_ms`` median / p99 over every report.
3. Load: 20 simulated UAVs (4 generator processes x 5 UAVs, 4 people each, statuses at 1 Hz,
   liveliness tokens) sending 5 reports/s each for ~20 s. The ground station's CPU = its process
   CPU time (/proc/PID/stat utime+stime, Zenoh's threads included) / wall time over the sending
   window; reports lost = sent - decoded (counted by sequence numbers, and rows in its SQLite).

Prints a table and writes JSON. Every process is a child of this one, stopped by PID.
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
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import keys  # noqa: E402
from common.report import PersonReport, Report, Status, encode_report, encode_status  # noqa: E402
from common.router import RouterProcess, free_tcp_endpoint  # noqa: E402

ORIGIN = (35.6895, 139.6917)
CLK_TCK = os.sysconf("SC_CLK_TCK")


# -- report contents -----------------------------------------------------------------------


class SimUav:
    """One simulated UAV over its own patch of ground: it drifts, its people walk (~1 m/s)."""

    def __init__(self, uav: str, n_people: int, rng: random.Random):
        self.uav, self.rng = uav, rng
        self.lat, self.lon = ORIGIN[0] + rng.uniform(-0.01, 0.01), ORIGIN[1] + rng.uniform(-0.01, 0.01)
        self.people = [[self.lat + rng.uniform(-3e-4, 3e-4), self.lon + rng.uniform(-3e-4, 3e-4), rng.randrange(5)]
                       for _ in range(n_people)]

    def report(self, seq: int, stamp_ms: int) -> Report:
        rng, step = self.rng, 2e-6  # ~0.2 m per report
        self.lat += rng.uniform(-step, step)
        self.lon += rng.uniform(-step, step)
        people = []
        for i, p in enumerate(self.people):
            p[0] += rng.uniform(-step, step)
            p[1] += rng.uniform(-step, step)
            x0, y0 = 100 + 60 * i % 800, 100 + 37 * i % 400
            people.append(PersonReport(track=100 + i, xyxy=(x0, y0, x0 + 14, y0 + 40), primary=p[2],
                                       secondary=rng.randrange(8), conf=rng.uniform(0.3, 1.0),
                                       lat_deg=p[0], lon_deg=p[1], pos_err_m=rng.uniform(1, 8)))
        return Report(uav=self.uav, seq=seq, stamp_ms=stamp_ms, frame_wh=(960, 544), lat_deg=self.lat,
                      lon_deg=self.lon, alt_m=30.0, heading_deg=rng.uniform(0, 360), gps_fix=True,
                      people=tuple(people))


def make_report(uav: str, seq: int, stamp_ms: int, n_people: int, rng: random.Random) -> Report:
    return SimUav(uav, n_people, rng).report(seq, stamp_ms)


def worst_report(n_people: int) -> Report:
    p = PersonReport(2**32 - 1, (0, 0, 65535, 65535), 4, 7, 1.0, -89.9999999, -179.9999999, 6000.0)
    return Report("u" * 32, 2**32 - 1, 2**62, (65535, 65535), -89.9999999, -179.9999999, -3276.8, 359.99, True,
                  (p,) * n_people)


def sizes() -> dict:
    rng = random.Random(0)
    return {str(n): {"typical": len(encode_report(make_report("uav-01", 123456, 1_717_171_717_171, n, rng))),
                     "worst": len(encode_report(worst_report(n)))} for n in (0, 1, 4, 16)}


# -- publisher child process ----------------------------------------------------------------


def publisher(args) -> int:
    """Child: UAVs ``args.uavs`` publish ``args.rate_hz`` reports/s each for ``args.seconds``
    after a "go" line on stdin; prints one JSON line {uav: reports sent} at the end."""
    import zenoh

    from common.zenoh_config import client_config

    uavs = args.uavs.split(",")
    rng = random.Random(args.seed)
    sims = {u: SimUav(u, args.people, rng) for u in uavs}
    with zenoh.open(client_config(args.connect)) as s:
        pubs = {u: s.declare_publisher(keys.report_key(u)) for u in uavs}
        spubs = {u: s.declare_publisher(keys.status_key(u)) for u in uavs}
        tokens = [s.liveliness().declare_token(keys.alive_key(u)) for u in uavs]
        print("ready", flush=True)
        if sys.stdin.readline().strip() != "go":
            return 1
        period = 1.0 / args.rate_hz
        t0 = time.monotonic()
        # UAVs spread over the period; event i of UAV k is due at t0 + (i + k / n) * period
        due = [(t0 + k * period / len(uavs), k) for k in range(len(uavs))]
        sent = {u: 0 for u in uavs}
        end = t0 + args.seconds
        while True:
            due.sort()
            t_due, k = due[0]
            if t_due >= end:
                break
            delay = t_due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if args.align_ms:  # stamp on a whole millisecond: the wire's ms stamp then loses nothing
                ms = time.time_ns() // 1_000_000 + 1
                while time.time_ns() < ms * 1_000_000:
                    pass
                stamp = ms
            else:
                stamp = time.time_ns() // 1_000_000
            u = uavs[k]
            pubs[u].put(encode_report(sims[u].report(sent[u], stamp)))
            if sent[u] % args.rate_hz == 0:
                spubs[u].put(encode_status(Status(u, sent[u] // args.rate_hz, stamp, float(args.rate_hz), 0, True,
                                                  True, True, "bench", 0)))
            sent[u] += 1
            due[0] = (t_due + period, k)
        for t in tokens:
            t.undeclare()
        for p in [*pubs.values(), *spubs.values()]:
            p.undeclare()
    print(json.dumps(sent), flush=True)
    return 0


# -- orchestration --------------------------------------------------------------------------


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def wait_for(predicate, what: str, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise RuntimeError(f"timed out waiting for {what}")


def stop(proc: subprocess.Popen, timeout_s: float = 15) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def run_phase(endpoint: str, workdir: Path, name: str, groups: list[list[str]], rate_hz: int, seconds: float,
              people: int, align_ms: bool, gs_args: tuple[str, ...] = ()) -> dict:
    stats_path, db = workdir / f"{name}.stats.json", workdir / f"{name}.db"
    gs = subprocess.Popen([sys.executable, "-m", "ground_station.cli", "--connect", endpoint, "--db", str(db),
                           "--stats-json", str(stats_path), "--stale-s", "60", *gs_args],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    pubs = []
    try:
        wait_for(lambda: read_json(stats_path), "the ground station to start", 30)
        for i, uavs in enumerate(groups):
            pubs.append(subprocess.Popen(
                [sys.executable, __file__, "_publish", "--connect", endpoint, "--uavs", ",".join(uavs),
                 "--rate-hz", str(rate_hz), "--seconds", str(seconds), "--people", str(people), "--seed", str(i)]
                + (["--align-ms"] if align_ms else []),
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT))
        for p in pubs:
            if p.stdout.readline().strip() != "ready":
                raise RuntimeError("a publisher did not start")
        all_uavs = [u for g in groups for u in g]
        wait_for(lambda: all(read_json(stats_path).get("uavs", {}).get(u, {}).get("alive") for u in all_uavs),
                 "the ground station to see every UAV alive", 30)
        cpu0, t0 = cpu_s(gs.pid), time.monotonic()
        for p in pubs:
            p.stdin.write("go\n")
            p.stdin.flush()
        sent: dict[str, int] = {}
        for p in pubs:
            line = p.stdout.readline()
            sent.update(json.loads(line))
            p.wait(timeout=30)
        total = sum(sent.values())
        try:
            wait_for(lambda: read_json(stats_path).get("reports", 0) >= total, "every report to be decoded", 15)
        except RuntimeError:
            pass  # counted as lost below
        cpu1, t1 = cpu_s(gs.pid), time.monotonic()
    finally:
        for p in pubs:
            stop(p)
        rc = stop(gs)
        err = gs.stderr.read()
    final = read_json(stats_path)
    stored = sqlite3.connect(db).execute("SELECT COUNT(*) FROM reports").fetchone()[0]
    lat = final.get("latency_ms") or {}
    return {
        "gs_args": list(gs_args), "uavs": len(sent), "rate_hz": rate_hz, "seconds": seconds, "people_per_report": people,
        "sent": total, "decoded": final.get("reports"), "stored": stored, "lost_by_seq": final.get("lost"),
        "lost": total - (final.get("reports") or 0), "inbox_drops": final.get("inbox_drops"),
        "malformed": final.get("malformed_total"),
        "latency_ms_median": lat.get("median"), "latency_ms_p99": lat.get("p99"), "latency_ms_max": lat.get("max"),
        "latency_n": lat.get("n"),
        "gs_cpu_s": round(cpu1 - cpu0, 3), "wall_s": round(t1 - t0, 3),
        "gs_cpu_pct_of_core": round(100 * (cpu1 - cpu0) / (t1 - t0), 1),
        "gs_exit": rc, "gs_stderr_tail": err[-500:] if rc else "",
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd")
    p = sub.add_parser("_publish")
    p.add_argument("--connect", required=True)
    p.add_argument("--uavs", required=True)
    p.add_argument("--rate-hz", type=int, default=5)
    p.add_argument("--seconds", type=float, default=20)
    p.add_argument("--people", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--align-ms", action="store_true")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_field.json")
    parser.add_argument("--quick", action="store_true", help="shorter phases (a smoke run)")
    args = parser.parse_args(argv)
    if args.cmd == "_publish":
        return publisher(args)

    result = {"machine": {"cpus": os.cpu_count(), "load_avg_at_start": os.getloadavg()}, "report_bytes": sizes()}
    lat_s, load_s = (4, 6) if args.quick else (15, 20)
    endpoint = free_tcp_endpoint()
    with tempfile.TemporaryDirectory() as tmp, RouterProcess([endpoint]):
        work = Path(tmp)
        result["latency"] = run_phase(endpoint, work, "latency", [[f"agent-{i}"] for i in range(3)], rate_hz=20,
                                      seconds=lat_s, people=4, align_ms=True)
        groups = [[f"sim-{g}-{k}" for k in range(5)] for g in range(4)]
        result["load"] = run_phase(endpoint, work, "load", groups, rate_hz=5, seconds=load_s, people=4, align_ms=False)
        result["load_no_fusion"] = run_phase(endpoint, work, "load_nf", groups, rate_hz=5, seconds=load_s, people=4,
                                             align_ms=False, gs_args=("--no-fusion",))
    result["machine"]["load_avg_at_end"] = os.getloadavg()

    rb = result["report_bytes"]
    lat = result["latency"]
    print("report bytes (typical / worst case):  " + "   ".join(f"{n} people {v['typical']}/{v['worst']}" for n, v in rb.items()))
    print(f"latency capture->GS decode, 3 agents x 20 Hz x {lat_s} s ({lat['latency_n']} reports): "
          f"median {lat['latency_ms_median']} ms, p99 {lat['latency_ms_p99']} ms, max {lat['latency_ms_max']} ms, lost {lat['lost']}")
    for name in ("load", "load_no_fusion"):
        load = result[name]
        print(f"GS {name}, {load['uavs']} UAVs x {load['rate_hz']} Hz x {load_s} s: sent {load['sent']}, decoded {load['decoded']}, "
              f"stored {load['stored']}, lost {load['lost']} (by seq {load['lost_by_seq']}), inbox drops {load['inbox_drops']}, "
              f"GS CPU {load['gs_cpu_pct_of_core']}% of one core ({load['gs_cpu_s']} s / {load['wall_s']} s), "
              f"latency median {load['latency_ms_median']} ms p99 {load['latency_ms_p99']} ms")
    load = result["load"]
    sizes_ok = all(v["typical"] <= (100 if n in ("0", "1") else 500) for n, v in rb.items())
    ok = load["lost"] == 0 and load["gs_cpu_pct_of_core"] < 25 and sizes_ok
    result["pass"] = ok
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"{'PASS' if ok else 'FAIL'}: wrote {args.out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
