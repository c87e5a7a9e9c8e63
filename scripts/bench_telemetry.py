"""Telemetry intake speed and pose latency, over UDP loopback.

    .venv/bin/python scripts/bench_telemetry.py [--tlog PATH] [--json OUT]

1. Messages per second that Telemetry handles, replaying the recorded flight (76 791 packets,
   1 314 with a bad CRC) over loopback: closed loop (the sender keeps at most 64 packets in
   flight, so nothing is lost: the reader's own ceiling), and open loop (a separate process
   sends as fast as it can: what gets through and what the socket drops). For reference, the
   rate of pymavlink parsing the same file directly.
2. Pose latency: GLOBAL_POSITION_INT sent at 50 Hz, time from sendto() to the sample being in
   the ring (pose_at can use it from then on); median / p99.
3. Interpolation delay of a frame: with a 10 Hz stream (SimFlightController), a frame captured at
   a random time can be interpolated once the next position sample is in: median / p95 of that
   wait (without waiting, pose_at dead-reckons up to max_extrapolate_s). And the cost of one
   pose_at call.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from drone_agent.sim_fc import SimFlightController, iter_tlog, replay_tlog  # noqa: E402
from drone_agent.telemetry import Telemetry  # noqa: E402

DEFAULT_TLOG = Path(__file__).resolve().parents[2] / "shared" / "data" / "mavlink" / "cmac-copter-flight.tlog"


def handled(tel) -> int:
    s = tel.status()
    return s["messages"] + s["rejected"]


def wait_until(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.001)
    return False


def direct_parse_rate(tlog: Path) -> float:
    m = mavutil.mavlink_connection(str(tlog))
    n, t0 = 0, time.perf_counter()
    while m.recv_msg() is not None:
        n += 1
    dt = time.perf_counter() - t0
    m.close()
    return n / dt


def closed_loop(tlog: Path, packets: list[bytes]) -> dict:
    with Telemetry("udpin:127.0.0.1:0", history_len=4000) as tel:
        port = tel.status()["local_port"]
        t0 = time.perf_counter()
        sent = replay_tlog(tlog, "127.0.0.1", port, packets=packets, chunk=32,
                           wait=lambda n: wait_until(lambda: handled(tel) >= n - 32, 10.0))
        wait_until(lambda: handled(tel) >= sent, 10.0)
        dt = time.perf_counter() - t0
        st = tel.status()
    return {"sent": sent, "handled": st["messages"] + st["rejected"], "rejected": st["rejected"],
            "msgs_per_s": round((st["messages"] + st["rejected"]) / dt)}


def open_loop(tlog: Path) -> dict:
    with Telemetry("udpin:127.0.0.1:0", history_len=4000) as tel:
        port = tel.status()["local_port"]
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "drone_agent.sim_fc", "--port", str(port), "--replay", str(tlog),
                               "--speed", "inf"], capture_output=True, text=True, timeout=120,
                              cwd=Path(__file__).resolve().parents[1])
        sent = int(proc.stdout.split()[1]) if proc.returncode == 0 else 0
        last = -1
        while handled(tel) != last:  # until the reader has drained the socket
            last = handled(tel)
            time.sleep(0.2)
        dt = time.perf_counter() - t0 - 0.2
        got = handled(tel)
    return {"sent": sent, "handled": got, "lost_share": round(1 - got / max(sent, 1), 3), "handled_per_s": round(got / dt)}


def latency(n: int = 200, rate_hz: float = 50.0) -> dict:
    enc = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    with Telemetry("udpin:127.0.0.1:0", history_len=n + 10) as tel:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        addr = ("127.0.0.1", tel.status()["local_port"])
        sock.sendto(enc.heartbeat_encode(2, 3, 81, 0, 4, 3).pack(enc), addr)
        sock.sendto(enc.attitude_encode(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(enc), addr)
        wait_until(lambda: handled(tel) >= 2, 5.0)
        sent_at = {}
        for i in range(n):
            pkt = enc.global_position_int_encode(i, 100000000 + i, 200000000, 0, 30000, 0, 0, 0, 0).pack(enc)
            sent_at[i] = time.time()
            sock.sendto(pkt, addr)
            if i % 20 == 0:
                sock.sendto(enc.attitude_encode(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(enc), addr)
                sock.sendto(enc.heartbeat_encode(2, 3, 81, 0, 4, 3).pack(enc), addr)
            time.sleep(1.0 / rate_hz)
        wait_until(lambda: len(tel.history()) >= n, 5.0)
        lat_ms = [(p.stamp_s - sent_at[round(p.lat_deg * 1e7) - 100000000]) * 1000 for p in tel.history()]
        sock.close()
    return {"samples": len(lat_ms), "median_ms": round(float(np.median(lat_ms)), 3), "p99_ms": round(float(np.percentile(lat_ms, 99)), 3)}


def interpolation_delay(seconds: float = 3.0) -> dict:
    with Telemetry("udpin:127.0.0.1:0") as tel:
        with SimFlightController(f"udpout:127.0.0.1:{tel.status()['local_port']}", rate_hz=10):
            time.sleep(seconds)
        stamps = np.array([p.stamp_s for p in tel.history()])
        rng = np.random.default_rng(0)
        capture = rng.uniform(stamps[0], stamps[-1], 2000)
        nxt = stamps[np.searchsorted(stamps, capture)]
        delay_ms = (nxt - capture) * 1000
        t_mid = float(np.median(capture))
        t0 = time.perf_counter()
        for _ in range(5000):
            tel.pose_at(t_mid)
        call_us = (time.perf_counter() - t0) / 5000 * 1e6
    return {"stream_hz": round(1 / float(np.median(np.diff(stamps))), 2), "wait_median_ms": round(float(np.median(delay_ms)), 1),
            "wait_p95_ms": round(float(np.percentile(delay_ms, 95)), 1), "pose_at_us": round(call_us, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tlog", type=Path, default=DEFAULT_TLOG)
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()
    packets = [p for _, p in iter_tlog(args.tlog)]
    result = {
        "direct_pymavlink_file_parse_msgs_per_s": round(direct_parse_rate(args.tlog)),
        "closed_loop": [closed_loop(args.tlog, packets) for _ in range(2)],
        "open_loop": open_loop(args.tlog),
        "pose_latency": latency(),
        "interpolation": interpolation_delay(),
        "load_average": round(os.getloadavg()[0], 2),
        "threads_alive_after": threading.active_count(),
    }
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
