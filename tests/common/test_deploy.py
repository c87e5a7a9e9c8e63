"""deploy/: the json5 configs load in zenoh 1.10; the ACL example enforces what it says."""

from __future__ import annotations

import queue
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from common import keys
from common.router import RouterProcess, free_tcp_endpoint
from common.zenoh_config import TlsFiles, ZenohSettings, build_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


@pytest.mark.parametrize("name", ["field-router.json5", "zenohd.json5", "acl.json5"])
def test_configs_load(name: str) -> None:
    conf = zenoh.Config.from_file(str(DEPLOY / name))
    assert conf.get_json("mode") == '"router"'
    assert conf.get_json("scouting/multicast/enabled") == "false"


def client(endpoint: str, tmp_path: Path, user: str | None):
    cred = None
    if user is not None:
        cred = tmp_path / f"{user}.cred"
        cred.write_text(f"{user}:pw-{user}\n")
    return zenoh.open(build_config(ZenohSettings(connect=(endpoint,), user_password_file=cred, connect_timeout_ms=1000)))


def test_acl_example_enforces_roles(tmp_path: Path) -> None:
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:pw-{u}\n" for u in ("uav-01", "uav-02", "ground")))
    endpoint = free_tcp_endpoint()
    got: queue.Queue = queue.Queue()
    with RouterProcess([endpoint], ["--config", str(DEPLOY / "acl.json5"), "--auth-dictionary", str(users)]):
        with client(endpoint, tmp_path, "ground") as gs, client(endpoint, tmp_path, "uav-01") as uav1, \
                client(endpoint, tmp_path, "uav-02") as uav2:
            sub = gs.declare_subscriber("fleet/**", lambda s: got.put((str(s.key_expr), s.payload.to_bytes())))

            def delivered(session, key: str, payload: bytes, timeout_s: float = 10) -> bool:
                """Was a put on ``key`` delivered? Sentinels on an allowed key bracket it.

                The first sentinel waits until the route to the subscriber exists (a put sent before
                the router's declaration reaches the client is dropped, and would read as denied);
                the second marks the point by which the put must have arrived.
                """
                deadline = time.monotonic() + timeout_s
                status = keys.status_key(session_uav[id(session)])

                def until_seen(sentinel: tuple[str, bytes]) -> list:
                    before = []
                    while time.monotonic() < deadline:
                        session.put(*sentinel)
                        try:
                            item = got.get(timeout=0.2)
                        except queue.Empty:
                            continue
                        if item == sentinel:
                            return before
                        before.append(item)
                    raise AssertionError("no sentinel came through: the allowed path is broken")

                until_seen((status, b"ready-" + payload))
                session.put(key, payload)
                return (key, payload) in until_seen((status, b"sentinel-" + payload))

            session_uav = {id(uav1): "uav-01", id(uav2): "uav-02"}
            assert delivered(uav1, keys.report_key("uav-01"), b"r1")
            assert not delivered(uav1, keys.report_key("uav-02"), b"spoof")  # uav-01 is bound to its own keys
            assert delivered(uav2, keys.report_key("uav-02"), b"r2")
            assert not delivered(uav2, keys.report_key("uav-01"), b"spoof")  # nor uav-02 to its own
            assert not delivered(uav2, keys.alert_key("fake"), b"alert")  # drones cannot raise alerts
            sub.undeclare()
        with pytest.raises(zenoh.ZError):
            client(endpoint, tmp_path, None).close()  # no credentials: the router refuses the link
        with pytest.raises(zenoh.ZError):
            client(endpoint, tmp_path, "stranger").close()


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_make_certs(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    subprocess.run(["bash", str(DEPLOY / "make_certs.sh"), str(out), "localhost", "uav-01", "ground"],
                   check=True, capture_output=True, timeout=60)
    for name in ("ca.pem", "router.pem", "router.key", "uav-01.pem", "uav-01.key", "ground.pem", "ground.key"):
        assert (out / name).stat().st_size > 0
    verify = subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.pem"), str(out / "router.pem"), str(out / "uav-01.pem")],
                            capture_output=True, text=True, timeout=30)
    assert verify.returncode == 0, verify.stderr
    subject = subprocess.run(["openssl", "x509", "-in", str(out / "uav-01.pem"), "-noout", "-subject"],
                             capture_output=True, text=True, timeout=30).stdout
    assert "CN = uav-01" in subject or "CN=uav-01" in subject


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_mtls_pub_sub_through_router(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    subprocess.run(["bash", str(DEPLOY / "make_certs.sh"), str(out), "localhost", "uav-01", "ground"],
                   check=True, capture_output=True, timeout=60)
    port = free_tcp_endpoint().rsplit(":", 1)[1]
    listen = f"tls/127.0.0.1:{port}"
    tls_router = ["--tls-root-ca", str(out / "ca.pem"), "--tls-cert", str(out / "router.pem"), "--tls-key", str(out / "router.key"), "--mtls"]

    def tls_client(name: str | None):
        tls = TlsFiles(root_ca=out / "ca.pem", cert=out / f"{name}.pem" if name else None,
                       key=out / f"{name}.key" if name else None, mtls=name is not None)
        return zenoh.open(build_config(ZenohSettings(connect=(f"tls/localhost:{port}",), tls=tls, connect_timeout_ms=2000)))

    got: queue.Queue = queue.Queue()
    with RouterProcess([listen], tls_router):
        with tls_client("ground") as gs, tls_client("uav-01") as uav:
            sub = gs.declare_subscriber(keys.ALL_REPORTS, lambda s: got.put(s.payload.to_bytes()))
            deadline = time.monotonic() + 10
            item = None
            while item is None and time.monotonic() < deadline:
                uav.put(keys.report_key("uav-01"), b"over-tls")
                try:
                    item = got.get(timeout=0.2)
                except queue.Empty:
                    pass
            sub.undeclare()
        assert item == b"over-tls"
        with pytest.raises(zenoh.ZError):
            tls_client(None).close()  # no client certificate: mTLS refuses it
