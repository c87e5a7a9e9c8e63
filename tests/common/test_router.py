"""field-router as a real subprocess on a loopback port: ready line, pub/sub through it, SIGTERM."""

from __future__ import annotations

import queue
import subprocess
import sys
import time

import pytest
import zenoh

from common.router import RouterProcess, free_tcp_endpoint, main
from common.zenoh_config import client_config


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


@pytest.mark.parametrize("argv, expected", [([], "expected --listen"), (["--listen", "bogus"], "like tcp/HOST:PORT")])
def test_bad_arguments(argv: list[str], expected: str, capsys) -> None:
    assert main(argv) == 2
    assert expected in capsys.readouterr().err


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
