"""The agent's store-and-forward queue: order, bounds (age, size) counted, a file kept through a restart."""

from __future__ import annotations

import pytest

from common.errors import ConfigError
from drone_agent.outbox import Outbox, OutboxConfig


class Clock:
    def __init__(self, t_ms: int = 1_000_000):
        self.t_ms = t_ms

    def __call__(self) -> int:
        return self.t_ms


def drain(box: Outbox) -> list[bytes]:
    out = []
    while (item := box.oldest()) is not None:
        handle, payload = item
        out.append(payload)
        box.done(handle)
    return out


@pytest.fixture(params=["memory", "file"])
def make(request, tmp_path):
    def _make(clock=None, **kw) -> Outbox:
        path = tmp_path / "q" / "outbox.db" if request.param == "file" else None
        return Outbox(OutboxConfig(path=path, **kw), clock_ms=clock or Clock())
    return _make


def test_empty_and_oldest_first(make) -> None:
    box = make()
    assert len(box) == 0 and box.oldest() is None and drain(box) == []
    for i in range(5):
        box.put(1_000_000, bytes([i]) * 10)
    assert (len(box), box.bytes) == (5, 50)
    assert drain(box) == [bytes([i]) * 10 for i in range(5)]
    assert (box.queued, box.sent, box.dropped, len(box), box.bytes) == (5, 5, 0, 0, 0)


def test_age_bound_drops_the_oldest_and_counts(make) -> None:
    clock = Clock()
    box = make(clock, max_age_s=10)
    for i in range(10):
        box.put(clock.t_ms + 1000 * i, bytes([i]))
    clock.t_ms += 14_500  # reports stamped before t - 10 s fall off: 0..4
    assert drain(box) == [bytes([i]) for i in range(5, 10)] and box.dropped == 5


def test_size_bound_drops_the_oldest_and_counts(make) -> None:
    box = make(max_mb=1000 / 1024 / 1024)  # 1000 bytes
    for i in range(30):
        box.put(1_000_000, bytes([i]) * 100)
    assert len(box) == 10 and box.bytes == 1000 and box.dropped == 20
    assert drain(box)[0] == bytes([20]) * 100


def test_a_file_outlives_the_process(tmp_path) -> None:
    path = tmp_path / "outbox.db"
    box = Outbox(OutboxConfig(path=path), clock_ms=Clock())
    for i in range(3):
        box.put(1_000_000, bytes([i]))
    box.close()
    again = Outbox(OutboxConfig(path=path), clock_ms=Clock())
    assert (len(again), again.bytes) == (3, 3) and drain(again) == [b"\x00", b"\x01", b"\x02"]


@pytest.mark.parametrize("kw", [dict(max_age_s=0), dict(max_mb=-1), dict(catchup_hz=float("nan")), dict(catchup_hz=True)])
def test_bad_bounds(kw) -> None:
    with pytest.raises(ConfigError, match="expected outbox"):
        OutboxConfig(**kw)


def test_unwritable_file(tmp_path) -> None:
    (tmp_path / "f").write_text("x")
    with pytest.raises(ConfigError, match="expected a writable outbox file"):
        Outbox(OutboxConfig(path=tmp_path / "f" / "outbox.db"))
