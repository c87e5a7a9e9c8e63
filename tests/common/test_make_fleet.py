"""deploy/make-fleet: the kit's ACL lets each drone speak only for itself (real router, mTLS and
user/password), and the commands run with its configs."""

from __future__ import annotations

import queue
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from common import keys
from common.fleet_kit import acl, main
from common.router import RouterProcess, free_tcp_endpoint

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")


@pytest.fixture(scope="module")
def kits(tmp_path_factory):
    out = {}
    for variant, extra in (("mtls", []), ("usrpwd", ["--user-password"])):
        folder = tmp_path_factory.mktemp(variant)
        proc = subprocess.run([sys.executable, str(ROOT / "deploy" / "make-fleet"), str(folder), "--uavs", "uav-1,uav-2",
                               "--ground-stations", "gs-1", *extra], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        out[variant] = folder
    return out


def session(kit: Path, ident: str | None, endpoint: str):
    conf = zenoh.Config.from_file(str(kit / f"{ident}.json5")) if ident else zenoh.Config()
    if ident is None:  # a client that only trusts the CA, without a certificate or credentials
        conf.insert_json5("transport/link/tls/root_ca_certificate", f'"{kit / "ca.pem"}"')
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("connect/timeout_ms", "2000")
    return zenoh.open(conf)


def test_acl_has_one_rule_set_per_drone() -> None:
    a = acl(["uav-1", "uav-2"], ["gs-1"])
    assert a["default_permission"] == "deny"
    by_id = {r["id"]: r for r in a["rules"]}
    assert by_id["uav-1-out"]["key_exprs"] == ["fleet/uav-1/**"] and by_id["uav-2-out"]["key_exprs"] == ["fleet/uav-2/**"]
    assert {"put", "liveliness_token", "declare_queryable", "reply"} <= set(by_id["uav-1-out"]["messages"])
    assert by_id["drones-see-subscribers"] == {"id": "drones-see-subscribers", "permission": "allow", "flows": ["egress"],
                                               "messages": ["declare_subscriber"], "key_exprs": ["fleet/**"]}
    assert {"id": "uav-2", "cert_common_names": ["uav-2"]} in a["subjects"]
    assert acl([], ["gs"])["policies"] == [{"id": "ground-stations", "rules": ["ground-listens", "ground-alerts", "ground-receives"],
                                            "subjects": ["ground-stations"]}]


@pytest.mark.parametrize("argv, expected", [
    (["--uavs", "uav-1", "--ground-stations", ""], "expected --ground-stations as a comma-separated list"),
    (["--uavs", "UAV*", "--ground-stations", "gs"], "expected --uavs ids of [a-z0-9_-]"),
    (["--uavs", "a,a", "--ground-stations", "gs"], "expected distinct --uavs ids"),
    (["--uavs", "a", "--ground-stations", "a"], "expected UAV and ground-station ids to differ"),
])
def test_bad_arguments_are_one_line(argv, expected, tmp_path, capsys) -> None:
    assert main([str(tmp_path / "kit"), *argv]) == 2
    err = capsys.readouterr().err
    assert expected in err and err.count("\n") == 1


@pytest.mark.parametrize("variant", ["mtls", "usrpwd"])
def test_each_drone_speaks_only_for_itself(kits, variant: str) -> None:
    kit = kits[variant]
    endpoint = "tls/127.0.0.1:" + free_tcp_endpoint().rsplit(":", 1)[1]
    got: queue.Queue = queue.Queue()
    alive: queue.Queue = queue.Queue()
    with RouterProcess([endpoint], ["--config", str(kit / "router.json5")]):
        with session(kit, "gs-1", endpoint) as gs, session(kit, "uav-1", endpoint) as uav1, \
                session(kit, "uav-2", endpoint) as uav2:
            sub = gs.declare_subscriber("fleet/**", lambda s: got.put((str(s.key_expr), s.payload.to_bytes())))
            live = gs.liveliness().declare_subscriber("fleet/*/alive", lambda s: alive.put(str(s.key_expr)))
            pubs = {u: s.declare_publisher(keys.status_key(u)) for u, s in (("uav-1", uav1), ("uav-2", uav2))}

            def delivered(uav: str, put, key: str, payload: bytes) -> bool:
                """Was ``put(key, payload)`` delivered? Bracketed by the drone's own allowed status."""
                deadline = time.monotonic() + 15

                def until(sentinel: bytes) -> list:
                    seen = []
                    while time.monotonic() < deadline:
                        pubs[uav].put(sentinel)
                        try:
                            item = got.get(timeout=0.2)
                        except queue.Empty:
                            continue
                        if item == (keys.status_key(uav), sentinel):
                            return seen
                        seen.append(item)
                    raise AssertionError(f"{uav}'s own status never came through")

                until(b"ready-" + payload)
                put(key, payload)
                return (key, payload) in until(b"after-" + payload)

            report_pub = uav1.declare_publisher(keys.report_key("uav-1"))  # as the agent does
            assert delivered("uav-1", lambda _k, p: report_pub.put(p), keys.report_key("uav-1"), b"real")
            assert not delivered("uav-2", uav2.put, keys.report_key("uav-1"), b"forged")
            assert not delivered("uav-2", uav2.put, keys.alert_key("fake"), b"alert")  # drones raise no alerts
            assert delivered("uav-2", uav2.put, keys.report_key("uav-2"), b"own")
            token = uav2.liveliness().declare_token(keys.alive_key("uav-1"))  # forged liveliness
            own = uav2.liveliness().declare_token(keys.alive_key("uav-2"))
            assert alive.get(timeout=10) == keys.alive_key("uav-2")
            time.sleep(0.5)
            assert alive.empty()
            token.undeclare()
            own.undeclare()
            live.undeclare()
            sub.undeclare()
        with pytest.raises(zenoh.ZError):
            session(kit, None, endpoint).close()  # no certificate / credentials: no link at all


def read_stats(path: Path) -> dict:
    import json

    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def test_the_commands_run_with_the_kit(kits, tmp_path) -> None:
    """field-router --config, ground-station --config and drone-agent run --config: uav-2's
    identity running as uav-1 reaches nobody; the real uav-1 does."""
    kit = kits["mtls"]
    endpoint = "tls/127.0.0.1:" + free_tcp_endpoint().rsplit(":", 1)[1]
    stats = tmp_path / "stats.json"
    children = []

    def start(*args: str) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        children.append(proc)
        return proc

    def agent(config: str, duration_s: float) -> subprocess.Popen:
        return start("-m", "drone_agent.cli", "run", "--uav-id", "uav-1", "--source", "synthetic:3", "--source-fps", "5",
                     "--config", str(kit / config), "--connect", endpoint, "--perception-factory", "tests.doubles:FakePerception",
                     "--threads", "1", "--duration", str(duration_s), "--status-period", "0.5")

    def wait(cond, what: str, timeout_s: float = 40.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if cond():
                return
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {what}")

    with RouterProcess([endpoint], ["--config", str(kit / "router.json5")]):
        try:
            start("-m", "ground_station.cli", "--config", str(kit / "gs-1.json5"), "--connect", endpoint,
                  "--db", str(tmp_path / "gs.db"), "--stats-json", str(stats), "--json-log")
            wait(lambda: read_stats(stats).get("link_ok") is True, "the ground station's link")
            forged = agent("uav-2.json5", 7)
            _out, err = forged.communicate(timeout=60)
            assert forged.returncode == 0, err[-2000:]
            sent = re.search(r"stopped after \d+ frames, \d+ reports \((\d+) sent", err)
            assert sent and int(sent.group(1)) >= 3, err[-2000:]  # it put them (Zenoh denies silently) ...
            time.sleep(1.5)  # (a stats period)
            assert "uav-1" not in read_stats(stats).get("uavs", {})  # ... and nothing of it arrived
            real = agent("uav-1.json5", 60)
            wait(lambda: read_stats(stats).get("uavs", {}).get("uav-1", {}).get("reports", 0) >= 3, "the real uav-1's reports")
            assert read_stats(stats)["uavs"]["uav-1"]["alive"] is True
            real.terminate()
            assert real.wait(timeout=20) == 0
        finally:
            for proc in children:
                if proc.poll() is None:
                    proc.terminate()
                    try:
                        proc.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.wait()
