"""`field-router`: a router-mode Zenoh session (the same routing core as zenohd, no plugins).

    field-router --listen tcp/127.0.0.1:7447 [--config FILE.json5] [--tls-cert C --tls-key K ...]

Prints one line ``field-router listening on EP [EP ...]`` (flushed) once the session is open, so
scripts can wait for it; SIGTERM and Ctrl-C close the session and exit 0. Multicast scouting is
off unless ``--multicast-scouting``. ``run_router(config, stop_event)`` is the reusable part.
"""

from __future__ import annotations

import argparse
import logging
import os
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence

from common.cli import EXIT_RUNTIME, fail, make_parser
from common.errors import ConfigError
from common.zenoh_config import (
    add_zenoh_arguments,
    build_config,
    check_zenoh_args,
    listen_endpoints,
    settings_from_args,
    zenoh_message,
)

log = logging.getLogger("field-router")
READY_PREFIX = "field-router listening on "


def run_router(config, stop_event: threading.Event, on_ready: Callable[[], None] | None = None) -> None:
    """Open a router session with ``config``, call ``on_ready``, hold it until ``stop_event``."""
    import zenoh

    with zenoh.open(config) as session:
        log.info("router %s up", session.zid())
        if on_ready is not None:
            on_ready()
        while not stop_event.wait(0.25):
            pass
    log.info("router closed")


PROG = "field-router"
EXAMPLES = [
    "field-router --listen tcp/127.0.0.1:7447",
    "field-router --listen tcp/0.0.0.0:7447 --listen tls/0.0.0.0:7448 --tls-cert router.pem --tls-key router.key",
    "field-router --config router.json5",
]


def build_parser() -> argparse.ArgumentParser:
    parser = make_parser(PROG, __doc__.splitlines()[0], examples=EXAMPLES)
    add_zenoh_arguments(parser, router=True)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not args.listen and args.config is None:
        return fail(PROG, "expected --listen ENDPOINT or --config FILE, got neither")
    try:
        check_zenoh_args(args, router=True)
        config = build_config(settings_from_args(args, router=True))
        endpoints = listen_endpoints(config)
    except ConfigError as exc:
        return fail(PROG, zenoh_message(exc))
    stop = threading.Event()

    def _stop(signum, _frame):
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)

    def _ready():
        print(READY_PREFIX + " ".join(endpoints), flush=True)

    import zenoh

    try:
        run_router(config, stop, on_ready=_ready)
    except zenoh.ZError as exc:  # the port is taken, a certificate is bad, ...
        return fail(PROG, f"cannot open the router session on {' '.join(endpoints)}: {zenoh_message(exc)}", EXIT_RUNTIME)
    return 0


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/HOST:PORT`` with a port that was free a moment ago (for tests and the demo)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return f"tcp/{host}:{sock.getsockname()[1]}"


class RouterProcess:
    """A ``field-router`` child process; ``endpoints`` once it printed its ready line.

    Use as a context manager, or call ``stop()``: SIGTERM, then SIGKILL after ``timeout_s``.
    """

    def __init__(self, listen: Sequence[str], extra_args: Sequence[str] = (), ready_timeout_s: float = 15.0):
        argv = [sys.executable, "-m", "common.router"]
        for ep in listen:
            argv += ["--listen", ep]
        self.proc = subprocess.Popen([*argv, *extra_args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self._stderr: deque[str] = deque(maxlen=200)  # drained by a thread: a full pipe would block the router
        self._drain = threading.Thread(target=self._drain_stderr, name="router-stderr", daemon=True)
        self._drain.start()
        self.endpoints = self._wait_ready(ready_timeout_s)

    def _drain_stderr(self) -> None:
        for line in self.proc.stderr:
            self._stderr.append(line)

    def _wait_ready(self, timeout_s: float) -> list[str]:
        deadline = time.monotonic() + timeout_s
        with selectors.DefaultSelector() as sel:
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            while time.monotonic() < deadline:
                if not sel.select(timeout=max(0.0, deadline - time.monotonic())):
                    continue
                line = self.proc.stdout.readline()
                if line.startswith(READY_PREFIX):
                    return line[len(READY_PREFIX):].split()
                if not line:  # EOF: the router exited
                    break
        err = self.stop()
        raise RuntimeError(f"expected field-router to print its ready line within {timeout_s} s, got rc={err[0]}: {err[1][-2000:]}")

    def stop(self, timeout_s: float = 10.0) -> tuple[int | None, str]:
        """Terminate (SIGTERM, SIGKILL after ``timeout_s``); ``(returncode, stderr)``."""
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._drain.join(timeout=timeout_s)
        self.proc.stdout.close()
        return self.proc.returncode, "".join(self._stderr)

    def __enter__(self) -> RouterProcess:
        return self

    def __exit__(self, *_exc) -> None:
        self.stop()


if __name__ == "__main__":
    sys.exit(main())
