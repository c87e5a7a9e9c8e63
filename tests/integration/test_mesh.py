"""Two routers in a mesh, as a field with two radio masts runs it: the drones on one, the ground
station on the other, the routers connected (loopback)."""

from __future__ import annotations

import os
import signal
import sqlite3

from ground_station.fleet_sim import free_port, module_cmd
from tests.integration.conftest import FAKE, STATIC_POSE, read_stats, wait_for


def uav(stats, name: str) -> dict:
    return read_stats(stats).get("uavs", {}).get(name, {})


def test_drones_on_one_mast_ground_station_on_the_other(procs, tmp_path, image_folder):
    mast_a, endpoint_a = procs.router()
    endpoint_b = f"tcp/127.0.0.1:{free_port()}"
    mast_b = procs.start("router-b", module_cmd("common.router", "--listen", endpoint_b, "--connect", endpoint_a),
                         stdout_pipe=True)
    mast_b.wait_for_line("field-router listening on", 20.0)
    db, stats = tmp_path / "gs.db", tmp_path / "stats.json"
    gs = procs.ground_station(endpoint_b, db, stats, "--stale-s", "60", "--tick-ms", "100")
    for name in ("uav-1", "uav-2"):
        procs.agent(name, endpoint_a, str(image_folder), "--loop", "--source-fps", "10", "--max-rate", "5",
                    "--perception-factory", FAKE, *STATIC_POSE)
    wait_for(lambda: all(uav(stats, u).get("reports", 0) >= 5 and uav(stats, u).get("alive") for u in ("uav-1", "uav-2")),
             60.0, "both drones' reports and liveliness across the mesh")
    # the link between the masts breaks: the ground station's own router is still up, so it is
    # the drones that are gone from its view; the mast comes back and the queued reports arrive
    os.kill(mast_a.pid, signal.SIGKILL)
    mast_a.proc.wait(timeout=10)
    mast_a.expected_exit = True
    wait_for(lambda: uav(stats, "uav-1").get("alive") is False, 20.0, "the drones' liveliness gone")
    assert read_stats(stats)["router_link"]["ok"] is True
    procs.router(int(endpoint_a.rsplit(":", 1)[1]))
    try:
        wait_for(lambda: all(uav(stats, u).get("alive") and uav(stats, u).get("late", 0) > 0 and uav(stats, u).get("lost") == 0
                             for u in ("uav-1", "uav-2")), 90.0, "the drones back, their queued reports in, none lost")
    except AssertionError as exc:
        raise AssertionError(f"{exc}: {read_stats(stats).get('uavs')}\n{procs.log('uav-1')[-3000:]}") from None
    assert gs.stop() == 0
    types = [t for (t,) in sqlite3.connect(db).execute("SELECT type FROM alerts")]
    assert types.count("uav_lost") == 2 and "router_outage" not in types, types
