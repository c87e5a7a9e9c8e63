"""ground-station and ground-station tail as real processes over a loopback field-router."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from common import keys
from common.report import decode_alert, encode_report
from common.router import RouterProcess, free_tcp_endpoint
from common.zenoh_config import client_config
from ground_station.fleet import LYING
from tests.ground_station.doubles_link import person, report

DEADLINE_S = 20


def wait_for(predicate, what: str, timeout_s: float = DEADLINE_S):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def read_stats(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


class LineReader:
    """Non-blocking line reads from a child's stdout (raw fd reads: no buffer hides lines)."""

    def __init__(self, proc: subprocess.Popen):
        self.fd = proc.stdout.fileno()
        os.set_blocking(self.fd, False)
        self.buf = b""
        self.lines: list[str] = []

    def pump(self) -> list[str]:
        while True:
            try:
                chunk = os.read(self.fd, 65536)
            except BlockingIOError:
                break
            if not chunk:
                break
            self.buf += chunk
        *done, self.buf = self.buf.split(b"\n")
        self.lines += [line.decode() for line in done]
        return self.lines


@pytest.fixture(scope="module")
def router():
    endpoint = free_tcp_endpoint()
    with RouterProcess([endpoint]) as r:
        yield r.endpoints[0]


def spawn(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "ground_station.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def stop(proc: subprocess.Popen) -> tuple[int, str, str]:
    proc.send_signal(signal.SIGTERM)
    try:
        out, err = proc.communicate(timeout=DEADLINE_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err


def test_ground_station_end_to_end(router: str, tmp_path: Path) -> None:
    db, stats_path = tmp_path / "gs.db", tmp_path / "stats.json"
    gs = spawn(["--connect", router, "--db", str(db), "--stats-json", str(stats_path), "--lying-s", "0.5",
                "--stale-s", "30", "--tick-ms", "50"])
    tail = spawn(["tail", "--connect", router, "--json"])
    reader = LineReader(tail)
    alerts_seen = []
    try:
        wait_for(lambda: read_stats(stats_path), "the ground station's first stats")
        with zenoh.open(client_config(router)) as s:
            sub = s.declare_subscriber(keys.ALL_ALERTS, lambda sample: alerts_seen.append(decode_alert(sample.payload.to_bytes())))
            token = s.liveliness().declare_token(keys.alive_key("u1"))
            wait_for(lambda: read_stats(stats_path).get("uavs", {}).get("u1", {}).get("alive") is True, "u1 alive")
            # the tail has subscribed once it sees a report: keep putting until it does
            seq = 0
            t0 = time.time_ns() // 1_000_000

            def put_next() -> None:
                nonlocal seq
                s.put(keys.report_key("u1"), encode_report(report(seq=seq, stamp_ms=t0 + 100 * seq,
                                                                  people=[person(3, primary=LYING)])))
                seq += 1

            wait_for(lambda: put_next() or any('"report"' in line for line in reader.pump()), "tail to print a report")
            s.put(keys.report_key("u1"), b"\x93garbage")
            s.put(keys.report_key("u2"), b"")
            for _ in range(10):
                put_next()
            wait_for(lambda: read_stats(stats_path).get("malformed_total") == 2, "the malformed payloads to be counted")
            wait_for(lambda: read_stats(stats_path).get("reports") == seq, "every report decoded")
            wait_for(lambda: any(a.type == "possible_casualty" for a in alerts_seen), "the casualty alert on the wire")
            token.undeclare()
            wait_for(lambda: any(a.type == "uav_lost" for a in alerts_seen), "the uav_lost alert")
            sub.undeclare()
        wait_for(lambda: sum('"alert"' in line for line in reader.pump()) >= 2, "tail to print the alerts")
    finally:
        rc, _out, err = stop(gs)
        trc, _tout, terr = stop(tail)
    assert rc == 0, err
    assert trc == 0, terr
    stats = read_stats(stats_path)
    assert stats["malformed"] == {"fleet/u1/report": 1, "fleet/u2/report": 1}
    assert stats["lost"] == 0 and stats["reports"] == seq and stats["inbox_drops"] == 0
    assert "ground-station: stats" in err
    rows = sqlite3.connect(db).execute("SELECT seq FROM reports WHERE uav = 'u1' ORDER BY seq").fetchall()
    assert [r[0] for r in rows] == list(range(seq))
    types = [r[0] for r in sqlite3.connect(db).execute("SELECT type FROM alerts ORDER BY stamp_ms")]
    assert types == ["possible_casualty", "uav_lost"]

    lines = [json.loads(line) for line in reader.lines]
    rep = next(o for o in lines if o["kind"] == "report")
    for k in ("uav", "seq", "stamp_ms", "lat_deg", "lon_deg", "alt_m", "bytes", "people"):
        assert k in rep
    assert rep["uav"] == "u1" and rep["bytes"] > 0
    [p] = rep["people"]
    assert set(p) >= {"track", "xyxy", "primary", "secondary", "conf", "lat_deg", "lon_deg"}
    assert (p["primary"], p["secondary"], p["track"]) == ("Lying", "none", 3)
    alert = next(o for o in lines if o["kind"] == "alert")
    assert {"type", "uav", "id", "stamp_ms", "message"} <= set(alert)


def test_bad_arguments_exit_2(tmp_path: Path) -> None:
    zone = tmp_path / "zone.json"
    zone.write_text("[]]")
    for args in (["--db", str(tmp_path / "x.db")], ["--connect", "tcp/127.0.0.1:1", "--db", str(tmp_path / "x.db"), "--zone", str(zone)]):
        proc = subprocess.run([sys.executable, "-m", "ground_station.cli", *args], capture_output=True, text=True, timeout=30)
        assert proc.returncode == 2 and "expected" in proc.stderr


def test_no_router_exits_1(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "ground_station.cli", "--connect", free_tcp_endpoint(), "--db",
                           str(tmp_path / "x.db"), "--duration", "1"], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 1 and "cannot open the Zenoh session" in proc.stderr
