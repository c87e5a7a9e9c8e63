"""The field system end to end: real agents, router and ground station processes on loopback.

Agents use the fake perception (tests.doubles:FakePerception) and small looped image folders,
so the tests measure the plumbing, not the model; one test runs the real model if its weights
exist.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from common import keys
from common.report import decode_report, decode_status
from common.zenoh_config import DEFAULT_LEASE_MS, client_config
from ground_station.fleet_sim import REPO_ROOT, module_cmd
from ground_station.store import Store
from tests.integration.conftest import FAKE, STATIC_POSE, read_stats, wait_for

UAVS = ("uav-1", "uav-2", "uav-3")
LEASE_S = DEFAULT_LEASE_MS / 1000.0


def folder_agent(procs, uav: str, endpoint: str, folder: Path, *extra: str, duration_s: float = 120.0):
    return procs.agent(uav, endpoint, str(folder), "--loop", "--source-fps", "10", "--perception-factory", FAKE,
                       *STATIC_POSE, *extra, duration_s=duration_s)


def lost_alerts(db: Path, uav: str) -> list:
    with Store(db) as store:
        return [a for a in store.alerts() if a.type == "uav_lost" and a.uav == uav]


def test_fleet_reports_query_malformed_lost_and_restart(procs, tmp_path, image_folder):
    _, endpoint = procs.router()
    db, stats = tmp_path / "gs.db", tmp_path / "gs-stats.json"
    gs = procs.ground_station(endpoint, db, stats)
    agents = {uav: folder_agent(procs, uav, endpoint, image_folder) for uav in UAVS}
    tail = procs.start("tail", module_cmd("ground_station.cli", "tail", "--connect", endpoint, "--json",
                                          "--duration", "60"), stdout_pipe=True)

    # 1. reports of every UAV arrive at a client and decode (ground-station tail --json)
    seen: dict[str, dict] = {}
    deadline = time.monotonic() + 30.0
    while set(seen) != set(UAVS) and time.monotonic() < deadline:
        line = tail.read_line(0.5)
        if line and line.startswith("{"):
            obj = json.loads(line)
            if obj.get("kind") == "report":
                seen[obj["uav"]] = obj
    assert set(seen) == set(UAVS), f"reports only from {sorted(seen)}"
    for obj in seen.values():
        assert obj["frame_wh"] == [320, 240] and obj["gps_fix"] is True
        assert sorted(p["primary"] for p in obj["people"]) == ["Lying", "Running", "Walking"]
        assert all(p["lat_deg"] is not None and abs(p["lat_deg"] - 35.789) < 0.001 for p in obj["people"])
    tail.stop()

    # ... and the ground station stores them
    wait_for(lambda: all(read_stats(stats).get("uavs", {}).get(u, {}).get("reports", 0) > 0 for u in UAVS),
             10.0, "the ground station to count reports of every UAV")

    with zenoh.open(client_config(endpoint)) as session:
        # 2. the agent answers the latest-report query
        replies = list(session.get(keys.latest_key("uav-2"), timeout=5.0))
        assert len(replies) == 1 and replies[0].ok is not None
        latest = decode_report(replies[0].ok.payload.to_bytes())
        assert latest.uav == "uav-2" and len(latest.people) == 3
        assert latest.seq >= seen["uav-2"]["seq"]

        # 3. malformed payloads: the ground station counts them and goes on
        before = read_stats(stats).get("malformed_total", 0)
        bad = [
            (keys.report_key("uav-1"), b""),
            (keys.report_key("uav-1"), b"\xc1\xff garbage"),
            (keys.report_key("uav-2"), b"\x93\x01\x02\x03"),  # a msgpack array, not a report
            (keys.report_key("uav-3"), b"\x9c" + b"\x01" * 12),  # 12 fields of the wrong types
            (keys.status_key("uav-1"), b"\x00" * 64),
            (keys.report_key("uav-9"), bytes(range(256))),
        ]
        for key, payload in bad:
            session.put(key, payload)
        wait_for(lambda: read_stats(stats).get("malformed_total", 0) >= before + len(bad), 10.0,
                 "the ground station to count the malformed payloads")
    assert gs.alive()
    reports_before = read_stats(stats)["reports"]
    wait_for(lambda: read_stats(stats).get("reports", 0) > reports_before + 5, 10.0, "reports after the bad ones")

    # 4a. a drone that goes silent (frozen: its TCP link stays open): a UAV-lost alert once the
    # liveliness lease runs out, and alive again once it talks again
    frozen_at = time.monotonic()
    os.kill(agents["uav-2"].pid, signal.SIGSTOP)
    try:
        wait_for(lambda: lost_alerts(db, "uav-2"), LEASE_S + 5.0, "a uav_lost alert for the silent uav-2")
        silent_s = time.monotonic() - frozen_at
        assert LEASE_S - 0.5 <= silent_s <= LEASE_S + 2.0, silent_s
    finally:
        os.kill(agents["uav-2"].pid, signal.SIGCONT)
    wait_for(lambda: read_stats(stats).get("uavs", {}).get("uav-2", {}).get("alive"), 15.0, "uav-2 alive again")

    # 4b. SIGKILL of an agent: the kernel closes its link, the alert comes at once
    killed_at = time.monotonic()
    os.kill(agents["uav-3"].pid, signal.SIGKILL)
    agents["uav-3"].proc.wait(5.0)
    alerts = wait_for(lambda: lost_alerts(db, "uav-3"), LEASE_S + 5.0, "a uav_lost alert for uav-3")
    assert time.monotonic() - killed_at <= LEASE_S + 2.0  # lease + the ground station's tick and commit
    assert not lost_alerts(db, "uav-1")
    assert agents["uav-2"].alive()

    # 5. a restarted ground station still has its alerts (and does not raise them again)
    assert gs.stop() == 0
    stats2 = tmp_path / "gs2-stats.json"
    gs2 = procs.ground_station(endpoint, db, stats2, name="ground-station-2")
    wait_for(lambda: all(read_stats(stats2).get("uavs", {}).get(u, {}).get("reports", 0) > 0 for u in UAVS[:2]),
             20.0, "the restarted ground station to get reports")
    assert [a.id for a in lost_alerts(db, "uav-3")] == [alerts[0].id]
    assert len(lost_alerts(db, "uav-2")) == 1
    assert read_stats(stats2)["alerts"] == 0 and gs2.alive()


def test_agent_survives_router_restart(procs, tmp_path, image_folder):
    router, endpoint = procs.router()
    port = int(endpoint.rsplit(":", 1)[1])
    agent = folder_agent(procs, "uav-7", endpoint, image_folder)

    def seqs_within(timeout_s: float, above: int = -1) -> list[int]:
        """The first 3 seqs above ``above`` (the outbox sends again what the last subscriber may
        have missed as it left: those come too, and are not counted here)."""
        with zenoh.open(client_config(endpoint)) as session:
            sub = session.declare_subscriber(keys.report_key("uav-7"))
            got: list[int] = []
            deadline = time.monotonic() + timeout_s
            while len(got) < 3 and time.monotonic() < deadline:
                sample = sub.try_recv()
                if sample is None:
                    time.sleep(0.05)
                    continue
                seq = decode_report(sample.payload.to_bytes()).seq
                if seq > above:
                    got.append(seq)
            return got

    first = seqs_within(20.0)
    assert len(first) == 3
    assert router.stop() == 0
    # the agent keeps processing while the router is down: its reports wait in its outbox, counted
    wait_for(lambda: re.search(r"offline-dropped [1-9]", procs.log("uav-7")), 10.0, "reports dropped while offline")
    assert agent.alive()
    procs.router(port)  # the same port: the agent reconnects by itself
    again = seqs_within(20.0, above=max(first))
    assert len(again) == 3
    assert agent.alive()
    assert "router link back" in procs.log("uav-7")
    assert agent.stop() == 0  # SIGTERM: clean exit


def test_agent_stops_by_itself_after_duration(procs, image_folder):
    _, endpoint = procs.router()
    bounded = folder_agent(procs, "uav-5", endpoint, image_folder, duration_s=3.0)
    assert bounded.proc.wait(30.0) == 0
    assert "stopped after" in procs.log("uav-5")


def fleet_sim(tmp_path: Path, *args: str) -> subprocess.Popen:
    cmd = module_cmd("ground_station.fleet_sim", "--out", str(tmp_path / "runs"), *args)
    return subprocess.Popen(cmd, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def child_pids(text: str) -> dict[str, int]:
    return {m.group(1): int(m.group(2)) for m in re.finditer(r"fleet-sim: (\S+).*?\(pid (\d+)\)", text)}


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_fleet_sim_runs_and_cleans_up(tmp_path):
    proc = fleet_sim(tmp_path, "--drones", "2", "--duration", "15", "--perception-factory", FAKE, "--fps", "5")
    try:
        out, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, err[-2000:]
    pids = child_pids(out)
    assert set(pids) == {"router", "ground", "uav-1", "uav-2"}, out
    assert all(gone(pid) for pid in pids.values())
    final = out.split("--- t=")[-1]
    for uav in ("uav-1", "uav-2"):
        m = re.search(rf"{uav}\s+alive\s+(\d+) reports.*?(\d+) people \((\d+) located\), GPS (\S+)", final)
        assert m and int(m.group(1)) > 10 and m.group(2) == "3" and m.group(3) == "3", final
    assert (tmp_path / "runs" / "fleet-sim.db").exists()
    assert "pose mavlink" in (tmp_path / "runs" / "fleet-sim" / "uav-1.log").read_text()
    # one shared world (a view each), the operator's page on, the world's zone given to the ground station
    assert "uav-1 (pid" in out and "on synthetic:0:0," in out and "on synthetic:0:1," in out
    assert re.search(r"fleet-sim: operator page at http://127\.0\.0\.1:\d+/", out), out
    assert "river" in (tmp_path / "runs" / "fleet-sim" / "zones.json").read_text()


def test_fleet_sim_shuts_down_when_a_child_dies(tmp_path):
    proc = fleet_sim(tmp_path, "--drones", "2", "--duration", "60", "--perception-factory", FAKE, "--fps", "5",
                     "--no-mavlink")
    lines: list[str] = []
    try:
        while len(child_pids("\n".join(lines))) < 4:
            line = proc.stdout.readline()
            assert line, f"fleet-sim ended early: {proc.stderr.read()[-2000:]}"
            lines.append(line)
        pids = child_pids("\n".join(lines))
        os.kill(pids["uav-2"], signal.SIGKILL)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 1
    assert "uav-2" in err and "exited with -9" in err
    assert all(gone(pid) for pid in pids.values())


def test_fleet_sim_without_weights_says_so(tmp_path):
    proc = fleet_sim(tmp_path, "--drones", "1", "--duration", "5", "--weights", str(tmp_path / "missing.pt"))
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 3
    assert "cannot be loaded" in err and "--perception-factory" in err
    assert child_pids(out) == {}


WEIGHTS = REPO_ROOT / "drone_agent" / "weights" / "default.pt"


@pytest.mark.skipif(not WEIGHTS.exists(), reason=f"no shipped model weights at {WEIGHTS} (not trained yet)")
def test_agent_with_the_real_model(procs):
    _, endpoint = procs.router()
    with zenoh.open(client_config(endpoint)) as session:
        reports = session.declare_subscriber(keys.report_key("uav-r"))
        statuses = session.declare_subscriber(keys.status_key("uav-r"))
        agent = procs.agent("uav-r", endpoint, "synthetic:11", "--source-fps", "4", "--weights", str(WEIGHTS),
                            duration_s=60.0)
        got = []
        deadline = time.monotonic() + 90.0
        while len(got) < 5 and time.monotonic() < deadline and agent.alive():
            sample = reports.try_recv()
            if sample is None:
                time.sleep(0.05)
                continue
            got.append(decode_report(sample.payload.to_bytes()))
        assert len(got) == 5, procs.log("uav-r")[-2000:]
        assert all(r.gps_fix and r.frame_wh == (960, 544) for r in got)
        status = wait_for(lambda: statuses.try_recv(), 10.0, "a status")
        model_id = decode_status(status.payload.to_bytes()).model_id
        assert model_id != "fake-perception" and model_id


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
