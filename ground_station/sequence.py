"""Bounded trust in a UAV's sequence numbers and stamps (pure, no clocks, no network).

A UAV's reports form streams, one per agent run (``boot``, see common/report.py); a report
without a boot id (an older agent) belongs to an inferred stream that starts again whenever seq
goes back while the capture stamp goes on. Within a stream:

- ``received`` counts distinct seqs; ``lost = max_seq - first_seq + 1 - received`` is what
  never arrived (a report that arrives late, or replayed from the agent's queue, takes itself
  back out of it). ``first_seq`` moves down when older reports arrive.
- A seq already seen is a duplicate: the last ``SEEN_WINDOW`` seqs below the highest are
  remembered, older ones are asked of ``known`` (the store) when one is given.
- Values are trusted only within bounds. A capture stamp more than ``skew_ms`` ahead of the
  receive time is refused ("future"). A seq further from the stream's range than its stamp can
  explain (``slack + max_report_hz`` per second of stamp difference) is refused ("jump"), so
  one forged report (seq 2^32-1) can neither push ``lost`` to billions nor make the real
  reports look like duplicates. Should the stream's own anchor be the odd one out (the forged
  report was the first one heard), ``REANCHOR_RUN`` refused reports that agree among themselves
  start the stream afresh from them.

A new boot whose stamp is newer than the current boot's newest becomes the current one (a
restart); a boot with older stamps is history of an earlier run (its reports are "late").
Streams kept per UAV are bounded (``MAX_STREAMS``, the least recent forgotten).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

SEEN_WINDOW = 4096  # seqs below the highest remembered per stream for duplicate checks
MAX_STREAMS = 8  # boots remembered per UAV
REANCHOR_RUN = 3  # refused, mutually consistent reports that start a stream afresh
DEFAULT_SKEW_MS = 10_000
DEFAULT_MAX_REPORT_HZ = 100.0
DEFAULT_JUMP_SLACK = 100


@dataclass(slots=True)
class Stream:
    key: int  # the boot id, or a negative inferred key for reports without one
    first_seq: int
    max_seq: int
    first_stamp_ms: int  # stamp of the report at first_seq
    max_stamp_ms: int  # stamp of the report at max_seq
    newest_stamp_ms: int  # the newest stamp of any accepted report
    received: int = 0
    seen: set[int] = field(default_factory=set)
    refused_run: list[tuple[int, int]] = field(default_factory=list)  # (seq, stamp) of consecutive refusals

    @property
    def lost(self) -> int:
        return max(0, self.max_seq - self.first_seq + 1 - self.received)


@dataclass(frozen=True, slots=True)
class Verdict:
    kind: str  # "new", "restart", "late", "duplicate", "future", "jump"
    boot: int  # the stream key it was judged in
    gap: int = 0  # seqs newly missing because of it

    @property
    def accepted(self) -> bool:
        return self.kind in ("new", "restart", "late")


class Sequencer:
    """The streams of one UAV."""

    def __init__(self, *, skew_ms: int = DEFAULT_SKEW_MS, max_report_hz: float = DEFAULT_MAX_REPORT_HZ,
                 jump_slack: int = DEFAULT_JUMP_SLACK):
        self.skew_ms = int(skew_ms)
        self.max_report_hz = float(max_report_hz)
        self.jump_slack = int(jump_slack)
        self.streams: dict[int, Stream] = {}  # insertion order = least recently used first
        self.current: int | None = None  # key of the current boot
        self._inferred = 0  # inferred keys: -1, -2, ...
        self._lost_forgotten = 0  # lost of streams no longer kept

    # -- the bounds -------------------------------------------------------------------------

    def _allowance(self, stamp_a: int, stamp_b: int) -> int:
        return self.jump_slack + int(abs(stamp_a - stamp_b) * self.max_report_hz / 1000.0)

    def _plausible(self, s: Stream, seq: int, stamp_ms: int) -> bool:
        if seq > s.max_seq:
            return seq - s.max_seq <= self._allowance(stamp_ms, s.max_stamp_ms)
        if seq < s.first_seq:
            return s.first_seq - seq <= self._allowance(stamp_ms, s.first_stamp_ms)
        return True

    # -- one report -------------------------------------------------------------------------

    def judge(self, seq: int, stamp_ms: int, boot: int | None, rx_ms: int,
              known: Callable[[int, int], bool] | None = None) -> Verdict:
        """Classify a report and, when accepted, count it in its stream."""
        if stamp_ms > rx_ms + self.skew_ms:
            return Verdict("future", boot if boot is not None else (self.current or 0))
        key = boot if boot is not None else self._bootless_key(seq, stamp_ms)
        s = self.streams.get(key)
        if s is None:
            return self._new_stream(key, seq, stamp_ms)
        self.streams[key] = self.streams.pop(key)  # most recently used last
        if seq in s.seen or (seq <= s.max_seq - SEEN_WINDOW and known is not None and known(key, seq)):
            return Verdict("duplicate", key)
        if not self._plausible(s, seq, stamp_ms):
            return self._refused(s, seq, stamp_ms)
        s.refused_run.clear()
        gap = 0
        fresh = seq > s.max_seq
        if fresh:
            gap = seq - s.max_seq - 1
            s.max_seq, s.max_stamp_ms = seq, stamp_ms
        elif seq < s.first_seq:
            gap = s.first_seq - seq - 1
            s.first_seq, s.first_stamp_ms = seq, stamp_ms
        s.received += 1
        s.seen.add(seq)
        if len(s.seen) > SEEN_WINDOW + SEEN_WINDOW // 4:
            floor = s.max_seq - SEEN_WINDOW
            s.seen = {q for q in s.seen if q > floor}
        newest = stamp_ms >= s.newest_stamp_ms
        s.newest_stamp_ms = max(s.newest_stamp_ms, stamp_ms)
        if key != self.current:
            cur = self.streams.get(self.current) if self.current is not None else None
            if cur is None or stamp_ms > cur.newest_stamp_ms:
                self.current = key
                return Verdict("restart", key, gap)
            return Verdict("late", key, gap)
        return Verdict("new" if fresh and newest else "late", key, gap)

    def _bootless_key(self, seq: int, stamp_ms: int) -> int:
        """The inferred stream of a report without a boot id: the current inferred one, unless seq
        went back (not a seq seen) while the stamp went past the stream's newest (a restart)."""
        cur = self.streams.get(self.current) if self.current is not None and self.current < 0 else None
        if cur is None:
            latest = next((k for k in reversed(self.streams) if k < 0), None)
            if latest is None:
                self._inferred -= 1
                return self._inferred
            cur = self.streams[latest]
        # an agent starts again at seq 0: what it sent since must fit in the stamp difference
        if seq <= cur.max_seq and stamp_ms > cur.newest_stamp_ms and seq <= self._allowance(stamp_ms, cur.newest_stamp_ms):
            self._inferred -= 1
            return self._inferred
        return cur.key

    def _new_stream(self, key: int, seq: int, stamp_ms: int) -> Verdict:
        s = Stream(key=key, first_seq=seq, max_seq=seq, first_stamp_ms=stamp_ms, max_stamp_ms=stamp_ms,
                   newest_stamp_ms=stamp_ms, received=1, seen={seq})
        self.streams[key] = s
        while len(self.streams) > MAX_STREAMS:
            oldest = next(iter(self.streams))
            if oldest == self.current:  # keep the current one: forget the next least recent
                oldest = list(self.streams)[1]
            self._lost_forgotten += self.streams.pop(oldest).lost
        cur = self.streams.get(self.current) if self.current is not None else None
        if cur is None or stamp_ms > cur.newest_stamp_ms:
            first = self.current is None
            self.current = key
            return Verdict("new" if first else "restart", key)
        return Verdict("late", key)

    def _refused(self, s: Stream, seq: int, stamp_ms: int) -> Verdict:
        run = s.refused_run
        if run and not (seq > run[-1][0] and seq - run[-1][0] <= self._allowance(stamp_ms, run[-1][1])):
            run.clear()
        run.append((seq, stamp_ms))
        if len(run) < REANCHOR_RUN:
            return Verdict("jump", s.key)
        # the stream's anchor was the odd one out: start it afresh from the consistent run
        first_seq, first_stamp = run[0]
        s.first_seq, s.first_stamp_ms = first_seq, first_stamp
        s.max_seq, s.max_stamp_ms = seq, stamp_ms
        s.newest_stamp_ms = max(st for _, st in run)
        s.seen = {q for q, _ in run}
        s.received = len(s.seen)
        run.clear()
        return Verdict("new" if s.key == self.current else "late", s.key, s.lost)

    def seed(self, key: int, first_seq: int, max_seq: int, first_stamp_ms: int, max_stamp_ms: int, received: int,
             seen: set[int]) -> None:
        """A stream as the store remembers it (after a ground-station restart): its lost count
        goes on from there, and what it already holds counts as duplicates."""
        self.streams[key] = Stream(key=key, first_seq=first_seq, max_seq=max_seq, first_stamp_ms=first_stamp_ms,
                                   max_stamp_ms=max_stamp_ms, newest_stamp_ms=max_stamp_ms, received=received,
                                   seen=set(seen))
        cur = self.streams.get(self.current) if self.current is not None else None
        if cur is None or max_stamp_ms > cur.newest_stamp_ms:
            self.current = key

    @property
    def lost(self) -> int:
        return self._lost_forgotten + sum(s.lost for s in self.streams.values())

    @property
    def max_seq(self) -> int | None:
        s = self.streams.get(self.current) if self.current is not None else None
        return None if s is None else s.max_seq
