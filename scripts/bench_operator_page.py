"""Measure the operator's page during a simulated fleet: how far behind the reports it is, and
the size and round trip of a person's crop.

    python scripts/bench_operator_page.py [--drones 3] [--seconds 30] [--crops 60] [--real-model] [--json OUT]

It runs ``fleet-sim`` (the model-free fake perception unless ``--real-model``; ``--no-events``
so no drone goes silent), reads the page's server-sent events (``/api/events``, as the page
does) and, for each UAV whose newest report changed in an event, takes

- ``rx_to_page_ms``: the event's arrival here minus the ground station's receive time of that
  report (what the page adds: the loop's tick, JSON, SSE);
- ``capture_to_page_ms``: the event's arrival minus the report's capture stamp (the whole way:
  perception, Zenoh, the ground station, the page).

Then it asks ``/api/crop/<uav>/<track>`` for the people on the map (HTTP -> ground station ->
Zenoh query -> the agent's ring of frames -> JPEG -> back): ``crop_bytes`` and ``crop_rtt_ms``
(median, p90, max) and how many were answered. One machine, loopback: the figures are of this
CPU under this load (the agents and the ground station share it).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    return round(v[min(len(v) - 1, int(q * len(v)))], 1)


def summary(values: list[float]) -> dict:
    return {"n": len(values), "median": round(statistics.median(values), 1) if values else None,
            "p90": pct(values, 0.9), "p99": pct(values, 0.99), "max": round(max(values), 1) if values else None}


def read_events(url: str, stop: threading.Event, out: list[tuple[float, dict]]) -> None:
    with urllib.request.urlopen(url + "api/events", timeout=30) as r:
        while not stop.is_set():
            line = r.readline()
            if not line:
                return
            if line.startswith(b"data: "):
                out.append((time.time() * 1000, json.loads(line[6:])))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--drones", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=30.0, help="how long to read the events")
    ap.add_argument("--crops", type=int, default=60, help="crop requests")
    ap.add_argument("--fps", type=float, default=5.0)
    ap.add_argument("--real-model", action="store_true", help="the shipped model instead of the fake perception")
    ap.add_argument("--json", type=Path, help="write the figures here too")
    args = ap.parse_args()

    port = free_port()
    out_dir = Path(tempfile.mkdtemp(prefix="bench-page-"))
    cmd = [sys.executable, "-m", "ground_station.fleet_sim", "--drones", str(args.drones), "--fps", str(args.fps),
           "--duration", str(args.seconds + 120), "--no-events", "--http", f"127.0.0.1:{port}", "--out", str(out_dir)]
    if not args.real_model:
        cmd += ["--perception-factory", "tests.doubles:FakePerception"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    sim = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           start_new_session=True)
    url = f"http://127.0.0.1:{port}/"
    try:
        deadline = time.monotonic() + 300
        while True:  # the fleet is up: every UAV has reported
            try:
                with urllib.request.urlopen(url + "api/state", timeout=5) as r:
                    state = json.loads(r.read())
                if len([u for u in state["uavs"] if u["reports"] > 0]) == args.drones:
                    break
            except (urllib.error.URLError, ConnectionError):
                pass
            if sim.poll() is not None or time.monotonic() > deadline:
                print(f"fleet-sim did not come up (exit {sim.poll()}): see {out_dir}", file=sys.stderr)
                return 1
            time.sleep(0.5)

        events: list[tuple[float, dict]] = []
        stop = threading.Event()
        reader = threading.Thread(target=read_events, args=(url, stop, events), daemon=True)
        reader.start()
        time.sleep(args.seconds)
        stop.set()

        rx_to_page, capture_to_page = [], []
        last: dict[str, int] = {}
        for got_ms, st in list(events):
            for u in st["uavs"]:
                if u["last_rx_ms"] is not None and last.get(u["id"]) != u["last_rx_ms"]:
                    last[u["id"]] = u["last_rx_ms"]
                    rx_to_page.append(got_ms - u["last_rx_ms"])
                    capture_to_page.append(got_ms - u["last_stamp_ms"])
        gaps = [b[0] - a[0] for a, b in zip(events, events[1:])]

        sizes, rtts, failures = [], [], {}
        for i in range(args.crops):
            with urllib.request.urlopen(url + "api/state", timeout=5) as r:
                people = [p for p in json.loads(r.read())["people"] if p["track"] < 65535]
            if not people:
                time.sleep(0.2)
                continue
            p = people[i % len(people)]
            t0 = time.perf_counter()
            try:
                with urllib.request.urlopen(url + f"api/crop/{p['uav']}/{p['track']}", timeout=10) as r:
                    data = r.read()
                rtts.append((time.perf_counter() - t0) * 1000)
                sizes.append(len(data))
            except urllib.error.HTTPError as e:
                failures[str(e.code)] = failures.get(str(e.code), 0) + 1
        result = {
            "drones": args.drones, "fps": args.fps, "model": "shipped" if args.real_model else "fake perception",
            "seconds": args.seconds, "events": len(events),
            "event_gap_ms": summary(gaps),
            "rx_to_page_ms": summary(rx_to_page),
            "capture_to_page_ms": summary(capture_to_page),
            "crop_bytes": {**summary(sizes), "min": min(sizes) if sizes else None},
            "crop_rtt_ms": summary(rtts),
            "crop_failures": failures,
            "cpu": re.sub(r"\s+", " ", next((ln.split(":", 1)[1] for ln in Path("/proc/cpuinfo").read_text().splitlines()
                                             if ln.startswith("model name")), "?")).strip(),
            "cores": os.cpu_count(),
        }
    finally:
        if sim.poll() is None:
            os.kill(sim.pid, signal.SIGTERM)  # fleet-sim stops its children by PID
            try:
                sim.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(sim.pid, signal.SIGKILL)
    print(json.dumps(result, indent=1))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
