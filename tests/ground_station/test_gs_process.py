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


def reports_seen(lines: list[str]) -> list[int]:
    return [o["seq"] for o in map(json.loads, lines) if o.get("kind") == "report"]


def test_started_before_the_router_and_through_a_router_restart(tmp_path: Path) -> None:
    """Both processes start with no router, wait for it, get reports once it is up, and get them
    again after the router went away and came back on the same endpoint."""
    endpoint = free_tcp_endpoint()
    db, stats_path = tmp_path / "gs.db", tmp_path / "stats.json"
    gs = spawn(["--connect", endpoint, "--db", str(db), "--stats-json", str(stats_path), "--tick-ms", "50",
                "--json-log", "--stale-s", "60"])
    tail = spawn(["tail", "--connect", endpoint, "--json"])
    reader = LineReader(tail)
    router = None
    seq = 0
    t0 = time.time_ns() // 1_000_000

    def put_until(session, predicate, what: str) -> None:
        def step():
            nonlocal seq
            session.put(keys.report_key("u1"), encode_report(report(seq=seq, stamp_ms=t0 + 100 * seq)))
            seq += 1
            return predicate()
        wait_for(step, what)

    try:
        # no router yet: the ground station runs its loop (stats say no link) and neither exits
        wait_for(lambda: read_stats(stats_path).get("link_ok") is False, "the ground station's stats while it waits")
        time.sleep(1.5)  # more than one connect attempt each
        assert gs.poll() is None and tail.poll() is None
        router = RouterProcess([endpoint])
        with zenoh.open(client_config(endpoint)) as s:
            put_until(s, lambda: reader.pump() and reports_seen(reader.lines) and read_stats(stats_path).get("reports", 0) > 0,
                      "reports at the tail and the ground station once the router is up")
        assert router.stop()[0] == 0
        router = None
        wait_for(lambda: read_stats(stats_path).get("link_ok") is False, "the ground station to see the router gone")
        assert gs.poll() is None and tail.poll() is None
        before, printed = read_stats(stats_path)["reports"], len(reports_seen(reader.pump()))
        router = RouterProcess([endpoint])  # the same endpoint: both reconnect by themselves
        with zenoh.open(client_config(endpoint)) as s:
            put_until(s, lambda: len(reports_seen(reader.pump())) > printed and read_stats(stats_path).get("reports", 0) > before,
                      "reports at the tail and the ground station after the router came back")
        wait_for(lambda: read_stats(stats_path).get("link_ok") is True, "the ground station's stats to show the link")
    finally:
        rc, _out, err = stop(gs)
        trc, _tout, terr = stop(tail)
        if router is not None:
            router.stop()
    assert rc == 0, err
    assert trc == 0, terr
    for text in (err, terr):
        assert "waiting for the router at " + endpoint in text, text
        assert "router link lost" in text and "router link back" in text, text
        assert "Traceback" not in text, text
    rows = sqlite3.connect(db).execute("SELECT seq FROM reports WHERE uav = 'u1'").fetchall()
    assert len(rows) == read_stats(stats_path)["reports"] and len(rows) >= 2


def test_made_up_ids_are_capped_and_sigterm_is_honoured_at_once(router: str, tmp_path: Path) -> None:
    """2000 valid reports from made-up UAV ids: the first --max-uavs are taken, the rest refused
    and counted with one alert, and SIGTERM ends the ground station within 2 s."""
    db, stats_path = tmp_path / "gs.db", tmp_path / "stats.json"
    gs = spawn(["--connect", router, "--db", str(db), "--stats-json", str(stats_path), "--tick-ms", "50",
                "--max-uavs", "50", "--json-log"])
    try:
        wait_for(lambda: read_stats(stats_path).get("link_ok") is True, "the ground station's link")
        with zenoh.open(client_config(router)) as s:
            t0 = time.time_ns() // 1_000_000
            for i in range(2000):
                s.put(keys.report_key(f"made-up-{i}"), encode_report(report(
                    uav=f"made-up-{i}", seq=0, stamp_ms=t0,
                    people=[person(1, lat_deg=35.0 + (i % 50) * 1e-4, lon_deg=139.0 + (i // 50) * 1e-4)])))
            wait_for(lambda: read_stats(stats_path).get("reports") == 2000, "every report judged", timeout_s=60)
    finally:
        t_stop = time.monotonic()
        rc, _out, err = stop(gs)
        stop_s = time.monotonic() - t_stop
    assert rc == 0, err
    assert stop_s < 2.0, f"SIGTERM took {stop_s:.2f} s"
    stats = read_stats(stats_path)
    assert (len(stats["uavs"]), stats["refused_uavs"]) == (50, 1950)
    types = [r[0] for r in sqlite3.connect(db).execute("SELECT type FROM alerts")]
    assert types.count("uav_refused") == 1
