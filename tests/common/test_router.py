"""field-router as a real subprocess on a loopback port: ready line, pub/sub through it, SIGTERM."""

from __future__ import annotations

import queue
import subprocess
import sys
import time

import pytest
import zenoh

from common import __version__
from common.errors import ConfigError
from common.router import RouterProcess, free_tcp_endpoint, main
from common.zenoh_config import check_endpoint_ports, client_config, zenoh_message


def test_pub_sub_through_router_and_clean_sigterm() -> None:
    endpoint = free_tcp_endpoint()
    router = RouterProcess([endpoint])
    try:
        assert router.endpoints == [endpoint]
        received: queue.Queue = queue.Queue()
        with zenoh.open(client_config(endpoint)) as sub_session, zenoh.open(client_config(endpoint)) as pub_session:
            sub = sub_session.declare_subscriber("fleet/*/report", lambda s: received.put((str(s.key_expr), s.payload.to_bytes())))
            deadline = time.monotonic() + 10
            got = None
            while got is None and time.monotonic() < deadline:  # the subscription needs a moment to reach the router
                pub_session.put("fleet/u1/report", b"hello")
                try:
                    got = received.get(timeout=0.2)
                except queue.Empty:
                    pass
            sub.undeclare()
        assert got == ("fleet/u1/report", b"hello")
    finally:
        t0 = time.monotonic()
        rc, err = router.stop(timeout_s=10)
    assert rc == 0, err
    assert time.monotonic() - t0 < 5


def test_port_taken_exits_nonzero() -> None:
    endpoint = free_tcp_endpoint()
    with RouterProcess([endpoint]):
        proc = subprocess.run([sys.executable, "-m", "common.router", "--listen", endpoint],
                              capture_output=True, text=True, timeout=30)
    assert proc.returncode == 1 and "cannot open" in proc.stderr
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith(f"field-router: cannot open the router session on {endpoint}: ")
    assert ".rs:" not in proc.stderr  # no Rust source location


@pytest.mark.parametrize("argv, expected", [([], "expected --listen"), (["--listen", "bogus"], "like tcp/HOST:PORT")])
def test_bad_arguments(argv: list[str], expected: str, capsys) -> None:
    assert main(argv) == 2
    assert expected in capsys.readouterr().err


@pytest.mark.parametrize("argv, expected", [
    (["--listen", "tcp/127.0.0.1:99999"], "field-router: expected --listen ENDPOINT with a port in 0-65535 such as tcp/127.0.0.1:7447, got 'tcp/127.0.0.1:99999'"),
    (["--listen", "tcp/127.0.0.1:7447", "--connect", "tcp/127.0.0.1:0"], "field-router: expected --connect ENDPOINT with a port in 1-65535"),
    (["--config", "/nonexistent/router.json5"], "field-router: expected an existing zenoh json5 config file (--config), got /nonexistent/router.json5"),
    (["--listen", "tls/127.0.0.1:7447"], "field-router: expected a TLS cert and key to listen on tls/ or quic/, got none"),
    (["--listen", "tcp/127.0.0.1:7447", "--lease-ms", "10"], "field-router: expected lease_ms in [500, 600000], got 10"),
    (["--listen", "tcp/127.0.0.1:7447", "--auth-dictionary", "/nonexistent"], "field-router: expected auth dictionary file to be an existing file"),
    (["--lease-ms", "x"], "field-router: argument --lease-ms: invalid int value: 'x' (see field-router --help)"),
])
def test_faults_are_one_line(argv: list[str], expected: str, capsys) -> None:
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and err.startswith(expected), err


def test_bad_json5_config_is_one_readable_line(tmp_path, capsys) -> None:
    bad = tmp_path / "router.json5"
    bad.write_text('{mode: "router", listen: {endpoints: [')
    assert main(["--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err == f"field-router: expected a valid zenoh json5 config file, got {bad}: at 1:39: expected array, boolean, null, number, object, or string\n"
    unknown = tmp_path / "unknown.json5"
    unknown.write_text("{foo: 1}")
    assert main(["--config", str(unknown)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown field `foo`" in err and "(at 1:2)" in err and "Message {" not in err


def test_zenoh_message_and_ports() -> None:
    assert zenoh_message("invalid port value at /root/.cargo/git/x/io/lib.rs:62.") == "invalid port value"
    assert zenoh_message("a\n  b") == "a b"
    for ok in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tls/host.example:443", "udp/10.0.0.1:5000#iface=eth0", "unixsock-stream//tmp/s"):
        check_endpoint_ports([ok], "--connect")
    for bad in ("tcp/127.0.0.1:0", "tcp/127.0.0.1:65536", "tcp/127.0.0.1:", "tcp/[::1]:x"):
        with pytest.raises(ConfigError, match="expected --connect ENDPOINT with a port in 1-65535"):
            check_endpoint_ports([bad], "--connect")
    check_endpoint_ports(["tcp/127.0.0.1:0"], "--listen", allow_zero=True)


def test_help_and_version(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    out = capsys.readouterr().out
    assert exc.value.code == 0 and "(default: " in out and "examples:\n  field-router --listen tcp/127.0.0.1:7447" in out
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"field-router {__version__}"


def test_killed_client_liveliness_dropped_quickly() -> None:
    """A SIGKILLed agent's liveliness token goes within a few seconds (DELETE at the subscriber)."""
    endpoint = free_tcp_endpoint()
    events: queue.Queue = queue.Queue()
    child_code = (
        "import sys, time, zenoh\n"
        "from common.zenoh_config import client_config\n"
        f"s = zenoh.open(client_config({endpoint!r}))\n"
        "t = s.liveliness().declare_token('fleet/doomed/alive')\n"
        "print('up', flush=True)\n"
        "time.sleep(60)\n"
    )
    with RouterProcess([endpoint]):
        with zenoh.open(client_config(endpoint)) as s:
            sub = s.liveliness().declare_subscriber("fleet/*/alive", lambda smp: events.put((str(smp.key_expr), smp.kind)), history=True)
            child = subprocess.Popen([sys.executable, "-c", child_code], stdout=subprocess.PIPE, text=True)
            try:
                assert child.stdout.readline().strip() == "up"
                assert events.get(timeout=10) == ("fleet/doomed/alive", zenoh.SampleKind.PUT)
                t0 = time.monotonic()
                child.kill()
                assert events.get(timeout=10) == ("fleet/doomed/alive", zenoh.SampleKind.DELETE)
                assert time.monotonic() - t0 < 5
            finally:
                child.kill()
                child.wait(timeout=10)
            sub.undeclare()
