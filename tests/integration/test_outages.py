"""Outages through real processes: router kills with store-and-forward, told truthfully."""

from __future__ import annotations

import os
import signal
import sqlite3
import time

from tests.integration.conftest import FAKE, STATIC_POSE, read_stats, wait_for

KILLS = 2
DOWN_S = 3.0


def uav_stats(path, uav: str) -> dict:
    return read_stats(path).get("uavs", {}).get(uav, {})


def test_router_kills_lose_no_report_and_make_one_alert_each(procs, tmp_path, image_folder):
    router, endpoint = procs.router()
    port = int(endpoint.rsplit(":", 1)[1])
    db, stats = tmp_path / "gs.db", tmp_path / "stats.json"
    gs = procs.ground_station(endpoint, db, stats, "--stale-s", "60", "--tick-ms", "100")
    agent = procs.agent("uav-5", endpoint, str(image_folder), "--loop", "--source-fps", "10", "--max-rate", "5",
                        "--catchup-rate", "50", "--perception-factory", FAKE, *STATIC_POSE)
    wait_for(lambda: uav_stats(stats, "uav-5").get("reports", 0) >= 10, 60.0, "reports at the ground station")
    for _ in range(KILLS):
        os.kill(router.pid, signal.SIGKILL)
        router.proc.wait(timeout=10)
        router.expected_exit = True
        wait_for(lambda: read_stats(stats).get("router_link", {}).get("ok") is False, 10.0, "the ground station to see its link down")
        time.sleep(DOWN_S)
        assert agent.alive() and gs.alive()
        router, _ = procs.router(port)
        wait_for(lambda: read_stats(stats).get("router_link", {}).get("ok") is True, 20.0, "the link back")
    # the agent's queue drains (oldest first, 50/s) and fills every gap
    wait_for(lambda: uav_stats(stats, "uav-5").get("late", 0) >= 10 and uav_stats(stats, "uav-5").get("lost") == 0,
             40.0, "the queued reports to arrive and no report lost")
    assert agent.stop() == 0
    assert gs.stop() == 0
    final = read_stats(stats)
    u = final["uavs"]["uav-5"]
    assert u["lost"] == 0 and u["refused"] == 0, u
    con = sqlite3.connect(db)
    rows, distinct, span = con.execute(
        "SELECT COUNT(*), COUNT(DISTINCT seq), MAX(seq) - MIN(seq) + 1 FROM reports WHERE uav = 'uav-5' AND boot IS NOT NULL").fetchone()
    assert rows == distinct == span  # every report of the run, each once
    late = con.execute("SELECT COUNT(*) FROM reports WHERE uav = 'uav-5' AND outcome = 'late'").fetchone()[0]
    assert late >= 10
    types = [t for (t,) in con.execute("SELECT type FROM alerts")]
    assert types.count("router_outage") == KILLS and "uav_lost" not in types and "uav_stale" not in types, types


def test_a_ground_station_restart_loses_no_report(procs, tmp_path, image_folder):
    """While the ground station is away no subscriber matches: the drone keeps its reports and
    sends them to the restarted one, which counts lost across its restart from its store."""
    _, endpoint = procs.router()
    db, stats = tmp_path / "gs.db", tmp_path / "stats.json"
    gs = procs.ground_station(endpoint, db, stats, "--stale-s", "60", "--tick-ms", "100")
    agent = procs.agent("uav-6", endpoint, str(image_folder), "--loop", "--source-fps", "10", "--max-rate", "5",
                        "--catchup-rate", "50", "--perception-factory", FAKE, *STATIC_POSE)
    wait_for(lambda: uav_stats(stats, "uav-6").get("reports", 0) >= 10, 60.0, "reports at the ground station")
    assert gs.stop() == 0
    stats.unlink()
    time.sleep(DOWN_S)
    procs.ground_station(endpoint, db, stats, "--stale-s", "60", "--tick-ms", "100", name="ground-station-2")
    wait_for(lambda: uav_stats(stats, "uav-6").get("late", 0) >= 10 and uav_stats(stats, "uav-6").get("lost") == 0,
             60.0, "the reports of the restart to arrive, none lost")
    assert agent.stop() == 0
    rows, distinct, span = sqlite3.connect(db).execute(
        "SELECT COUNT(*), COUNT(DISTINCT seq), MAX(seq) - MIN(seq) + 1 FROM reports WHERE uav = 'uav-6'").fetchone()
    assert rows == distinct == span
