"""Store-and-forward of the agent's reports: a bounded queue of the reports the router did not take.

While no router is connected, or no subscriber matches the drone's reports (the ground station
is restarting, or an access rule keeps its subscription from the drone), each report goes to
the ``Outbox`` instead of the wire. Once the link is back, the node sends the queue oldest first
at a bounded catch-up rate (``catchup_hz``) beside the live reports, which go out at once: the
ground station stores each report by (uav, boot, seq) exactly once and marks the replayed ones
late.

The queue is bounded by age (``max_age_s`` of capture time) and by size (``max_bytes``); what
falls off (the oldest first) is counted (``dropped``) and said in the log, at most every
``DROP_LOG_S``. With a ``path`` it is a SQLite file (WAL), so the queue outlives a crash or a
restart of the agent (a restarted agent sends its earlier run's reports with that run's boot);
without one it lives in memory with the same bounds.
"""

from __future__ import annotations

import logging
import sqlite3
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from common.errors import ConfigError

log = logging.getLogger(__name__)

DEFAULT_MAX_AGE_S = 600.0
DEFAULT_MAX_MB = 64.0
DEFAULT_CATCHUP_HZ = 20.0
DROP_LOG_S = 10.0


@dataclass(frozen=True, slots=True)
class OutboxConfig:
    path: Path | None = None  # None: in memory
    max_age_s: float = DEFAULT_MAX_AGE_S
    max_mb: float = DEFAULT_MAX_MB
    catchup_hz: float = DEFAULT_CATCHUP_HZ

    def __post_init__(self) -> None:
        for name in ("max_age_s", "max_mb", "catchup_hz"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 or value != value:
                raise ConfigError(f"expected outbox {name} > 0, got {value!r}")


class Outbox:
    """Thread-safe bounded FIFO of (stamp_ms, payload)."""

    def __init__(self, config: OutboxConfig = OutboxConfig(), clock_ms=lambda: time.time_ns() // 1_000_000):
        self.config = config
        self.max_bytes = int(config.max_mb * 1024 * 1024)
        self.max_age_ms = int(config.max_age_s * 1000)
        self._clock_ms = clock_ms
        self._lock = threading.Lock()
        self.queued = 0  # reports put in
        self.sent = 0  # taken out and sent
        self.dropped = 0  # fell off (age or size bound)
        self._last_drop_log = -1e18
        self._mem: deque[tuple[int, bytes]] | None = None
        self._db: sqlite3.Connection | None = None
        self._bytes = 0
        self._count = 0
        if config.path is None:
            self._mem = deque()
        else:
            try:
                Path(config.path).parent.mkdir(parents=True, exist_ok=True)
                self._db = sqlite3.connect(str(config.path), check_same_thread=False, isolation_level=None)
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.execute("PRAGMA synchronous=NORMAL")
                self._db.execute("CREATE TABLE IF NOT EXISTS outbox (id INTEGER PRIMARY KEY, stamp_ms INTEGER NOT NULL,"
                                 " payload BLOB NOT NULL)")
                self._count, self._bytes = self._db.execute(
                    "SELECT COUNT(*), COALESCE(SUM(LENGTH(payload)), 0) FROM outbox").fetchone()
            except (sqlite3.Error, OSError) as exc:
                raise ConfigError(f"expected a writable outbox file (--outbox), got {str(config.path)!r}: {exc}") from None
            if self._count:
                log.info("outbox %s holds %d report(s) of an earlier run: they are sent once the link is up",
                         config.path, self._count)

    def __len__(self) -> int:
        with self._lock:
            return self._count

    @property
    def bytes(self) -> int:
        with self._lock:
            return self._bytes

    def put(self, stamp_ms: int, payload: bytes) -> None:
        with self._lock:
            if self._mem is not None:
                self._mem.append((int(stamp_ms), bytes(payload)))
            else:
                self._db.execute("INSERT INTO outbox (stamp_ms, payload) VALUES (?, ?)", (int(stamp_ms), bytes(payload)))
            self._count += 1
            self._bytes += len(payload)
            self.queued += 1
            self._bound()

    def _bound(self) -> None:
        """Drop the oldest while over the size bound or older than the age bound (lock held)."""
        cutoff = self._clock_ms() - self.max_age_ms
        dropped = 0
        while self._count:
            stamp, size, row = self._peek()
            if stamp >= cutoff and self._bytes <= self.max_bytes:
                break
            self._remove(row, size)
            dropped += 1
        if dropped:
            self.dropped += dropped
            now = time.monotonic()
            if now - self._last_drop_log >= DROP_LOG_S:
                self._last_drop_log = now
                log.warning("outbox bound (%g s, %g MB) reached: %d oldest report(s) dropped, %d so far",
                            self.config.max_age_s, self.config.max_mb, dropped, self.dropped)

    def _peek(self):
        if self._mem is not None:
            stamp, payload = self._mem[0]
            return stamp, len(payload), None
        row = self._db.execute("SELECT id, stamp_ms, LENGTH(payload) FROM outbox ORDER BY id LIMIT 1").fetchone()
        return row[1], row[2], row[0]

    def _remove(self, row, size: int) -> None:
        if self._mem is not None:
            self._mem.popleft()
        else:
            self._db.execute("DELETE FROM outbox WHERE id = ?", (row,))
        self._count -= 1
        self._bytes -= size

    def oldest(self) -> tuple[object, bytes] | None:
        """(handle, payload) of the oldest report (after the bounds), or None; ``done(handle)``
        once it was sent."""
        with self._lock:
            self._bound()
            if not self._count:
                return None
            if self._mem is not None:
                return self._mem[0], self._mem[0][1]
            row = self._db.execute("SELECT id, payload FROM outbox ORDER BY id LIMIT 1").fetchone()
            return row[0], bytes(row[1])

    def done(self, handle) -> None:
        with self._lock:
            if self._mem is not None:
                if self._mem and self._mem[0] is handle:
                    self._mem.popleft()
                    self._count -= 1
                    self._bytes -= len(handle[1])
                    self.sent += 1
            else:
                size = self._db.execute("SELECT LENGTH(payload) FROM outbox WHERE id = ?", (handle,)).fetchone()
                if size is not None:
                    self._db.execute("DELETE FROM outbox WHERE id = ?", (handle,))
                    self._count -= 1
                    self._bytes -= size[0]
                    self.sent += 1

    def close(self) -> None:
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None
                self._mem = deque()  # closed: further puts stay in memory (the process is ending)
                self._count = self._bytes = 0


def add_arguments(parser) -> None:
    """The store-and-forward flags of ``drone-agent run``."""
    g = parser.add_argument_group("store-and-forward", "reports the router did not take wait here, and are sent once it is back")
    g.add_argument("--outbox", type=Path, default=None, metavar="FILE",
                   help="the queue as a SQLite file, kept through a restart (none given: in memory)")
    g.add_argument("--outbox-max-s", type=float, default=DEFAULT_MAX_AGE_S, metavar="S",
                   help=f"reports older than S (capture time) fall off, counted (default {DEFAULT_MAX_AGE_S:g})")
    g.add_argument("--outbox-max-mb", type=float, default=DEFAULT_MAX_MB, metavar="MB",
                   help=f"the queue's size bound; the oldest fall off beyond it, counted (default {DEFAULT_MAX_MB:g})")
    g.add_argument("--catchup-rate", type=float, default=DEFAULT_CATCHUP_HZ, metavar="HZ",
                   help=f"queued reports sent per second once the link is back, oldest first (default {DEFAULT_CATCHUP_HZ:g})")


def config_from_args(args) -> OutboxConfig:
    return OutboxConfig(path=args.outbox, max_age_s=args.outbox_max_s, max_mb=args.outbox_max_mb,
                        catchup_hz=args.catchup_rate)
