"""Frame sources: folder, video, synthetic, lost camera, the latest slot."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.errors import SourceError
from drone_agent.sources import (
    CaptureReader,
    FolderReader,
    Frame,
    FrameSource,
    LatestSlot,
    SyntheticReader,
    make_reader,
    parse_synthetic_seed,
)


def wait_for(cond, timeout_s: float = 5.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)


def solid(value: int, wh=(32, 24)) -> np.ndarray:
    return np.full((wh[1], wh[0], 3), value, np.uint8)


# ----------------------------------------------------------------------------- latest slot


@pytest.mark.parametrize(
    "puts, expect_item, expect_dropped",
    [
        ([], None, 0),  # empty: get times out
        ([1], 1, 0),
        ([1, 2, 3], 3, 2),  # only the newest survives, two overwritten unread
    ],
)
def test_latest_slot_keeps_only_newest(puts, expect_item, expect_dropped):
    slot = LatestSlot()
    for p in puts:
        slot.put(p)
    assert slot.get(timeout_s=0.01) == expect_item
    assert slot.dropped == expect_dropped
    assert slot.get(timeout_s=0.01) is None  # consumed
    assert slot.depth == 0


def test_latest_slot_close_wakes_waiter():
    slot = LatestSlot()
    got = []
    t = threading.Thread(target=lambda: got.append(slot.get(timeout_s=10.0)))
    t.start()
    slot.close()
    t.join(2.0)
    assert not t.is_alive() and got == [None]


# ----------------------------------------------------------------------------- specs


@pytest.mark.parametrize(
    "spec, kind",
    [
        ("0", CaptureReader),
        ("3", CaptureReader),
        ("rtsp://127.0.0.1/cam", CaptureReader),
        ("synthetic:0", SyntheticReader),
        ("synthetic:42", SyntheticReader),
        ("", SourceError),
        ("synthetic:", SourceError),
        ("synthetic:-1", SourceError),
        ("synthetic:x", SourceError),
        ("/no/such/path.mp4", SourceError),
    ],
)
def test_make_reader(spec, kind):
    if kind is SourceError:
        with pytest.raises(SourceError):
            make_reader(spec)
    else:
        assert isinstance(make_reader(spec), kind)


def test_parse_synthetic_seed():
    assert parse_synthetic_seed("0") is None
    assert parse_synthetic_seed("synthetic:7") == 7


def test_make_reader_paths(tmp_path):
    (tmp_path / "v.avi").write_bytes(b"")
    assert isinstance(make_reader(str(tmp_path)), FolderReader)
    assert isinstance(make_reader(str(tmp_path / "v.avi")), CaptureReader)


# ----------------------------------------------------------------------------- folder


def write_folder(folder: Path, names_values: list[tuple[str, int | None]]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, value in names_values:
        if value is None:
            (folder / name).write_bytes(b"not an image")
        else:
            cv2.imwrite(str(folder / name), solid(value))


@pytest.mark.parametrize(
    "files, expect_values, expect_rejected",
    [
        ([], SourceError, 0),  # empty folder
        ([("notes.txt", None)], SourceError, 0),  # no image files
        ([("b.png", 20), ("a.png", 10), ("c.png", 30)], [10, 20, 30], 0),  # sorted by name
        ([("a.png", 10), ("b.png", None), ("c.png", 30)], [10, 30], 1),  # unreadable: skipped, counted
    ],
)
def test_folder_reader(tmp_path, files, expect_values, expect_rejected):
    write_folder(tmp_path / "imgs", files)
    reader = FolderReader(tmp_path / "imgs")
    if expect_values is SourceError:
        with pytest.raises(SourceError):
            reader.open()
        return
    reader.open()
    values = []
    while (frame := reader.read()) is not None:
        values.append(int(frame.image[0, 0, 0]))
    assert values == expect_values
    assert reader.rejected == expect_rejected


def test_frame_source_folder_ends_without_loop(tmp_path):
    write_folder(tmp_path / "imgs", [(f"{i:02d}.png", i * 10) for i in range(4)])
    src = FrameSource(FolderReader(tmp_path / "imgs", fps=200.0)).open()
    try:
        seen = []
        deadline = time.monotonic() + 5.0
        while not src.ended and time.monotonic() < deadline:
            frame = src.latest(0.05)
            if frame is not None:
                seen.append(frame.index)
        st = src.status()
        assert st.ended and st.frames_read == 4
        assert st.frames_read == len(seen) + st.frames_dropped + src.queue_depth
    finally:
        src.close()


# ----------------------------------------------------------------------------- video


def write_video(path: Path, n: int, wh=(64, 48)) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, wh)
    assert writer.isOpened()
    for i in range(n):
        writer.write(solid(min(255, 20 + 40 * i), wh))
    writer.release()


def test_video_reader_reads_all_frames_then_ends(tmp_path):
    write_video(tmp_path / "v.avi", 5)
    reader = CaptureReader(str(tmp_path / "v.avi"), live=False)
    reader.open()
    try:
        assert reader.period_s == pytest.approx(1 / 25.0)  # paced to the file's rate
        frames = []
        while (frame := reader.read()) is not None:
            frames.append(frame)
        assert [f.index for f in frames] == [0, 1, 2, 3, 4]
        assert frames[0].frame_wh == (64, 48)
        assert all(b.stamp_s >= a.stamp_s for a, b in zip(frames, frames[1:]))
    finally:
        reader.close()


@pytest.mark.parametrize("loop", [False, True])
def test_frame_source_video_loop_or_stop(tmp_path, loop):
    write_video(tmp_path / "v.avi", 3)
    src = FrameSource(CaptureReader(str(tmp_path / "v.avi"), live=False, fps=300.0), loop=loop).open()
    try:
        if loop:
            wait_for(lambda: src.status().frames_read > 6, what="a looped video to pass its end twice")
            assert not src.ended
        else:
            wait_for(lambda: src.ended, what="the video to end")
            assert src.status().frames_read == 3
    finally:
        src.close()


# ----------------------------------------------------------------------------- lost camera


def test_missing_camera_is_not_ok_and_counted():
    src = FrameSource(CaptureReader(99, live=True), retry_init_s=0.02, retry_max_s=0.05).open()
    try:
        wait_for(lambda: src.status().read_failures >= 3, what="retried opens of a missing camera")
        st = src.status()
        assert not st.ok and not st.ended and st.frames_read == 0
        assert "cannot be opened" in st.last_error
        assert src.latest(0.01) is None
    finally:
        src.close()


class FlakyReader:
    """A live device that fails its reads ``fail_reads`` times after every ``good`` frames."""

    name = "flaky"
    period_s = 0.002
    rejected = 0
    on_demand = False

    def __init__(self, good: int, fail_reads: int):
        self.good, self.fail_reads = good, fail_reads
        self.opens = 0
        self._n = 0
        self._fails_left = 0

    def open(self):
        self.opens += 1

    def read(self):
        if self._fails_left:
            self._fails_left -= 1
            raise SourceError("expected a frame, got a failed read")
        self._n += 1
        if self._n % self.good == 0:
            self._fails_left = self.fail_reads
        return Frame(solid(self._n % 255), time.time(), self._n)

    def close(self):
        pass


def test_lost_camera_reopens_and_recovers():
    reader = FlakyReader(good=3, fail_reads=1)
    src = FrameSource(reader, retry_init_s=0.01, retry_max_s=0.02).open()
    try:
        wait_for(lambda: src.status().read_failures >= 2 and src.status().frames_read >= 6, what="fail and recover")
        wait_for(lambda: src.ok, what="ok again after a reopen")
        assert reader.opens >= 3  # first open + one reopen per failure
    finally:
        src.close()
    assert not src.ok


# ----------------------------------------------------------------------------- synthetic


def test_synthetic_reader_renders_scene_at_wall_time():
    pytest.importorskip("drone_agent.data.synth", reason="SceneStream (drone_agent/data/synth.py) not landed yet")
    now = [1000.0]
    reader = SyntheticReader(3, epoch_s=998.0, clock=lambda: now[0])
    reader.open()
    try:
        a = reader.read()
        now[0] = 1000.5
        b = reader.read()
    finally:
        reader.close()
    assert a.pose is not None and b.pose is not None
    assert a.stamp_s == pytest.approx(1000.0) and b.stamp_s == pytest.approx(1000.5)
    assert a.image.dtype == np.uint8 and a.image.ndim == 3
    assert a.frame_wh == (a.pose.camera.width, a.pose.camera.height)
    assert -90 <= a.pose.origin_lat_deg <= 90 and -180 <= a.pose.origin_lon_deg <= 180
    from drone_agent.data.synth import SceneStream

    expect = SceneStream(3).camera_pose(2.5)  # scene time = stamp - epoch
    assert b.pose.camera == expect


def test_synthetic_source_renders_on_demand_without_drops():
    pytest.importorskip("drone_agent.data.synth", reason="SceneStream (drone_agent/data/synth.py) not landed yet")
    src = FrameSource(SyntheticReader(5, fps=100.0)).open()
    try:
        frames = []
        deadline = time.monotonic() + 20.0
        while len(frames) < 3 and time.monotonic() < deadline:
            frame = src.latest(0.5)
            if frame is not None:
                frames.append(frame)
                time.sleep(0.15)  # slow processing: a camera would drop frames meanwhile
        assert len(frames) == 3
        assert [f.index for f in frames] == [0, 1, 2]  # nothing rendered in vain
        assert src.status().frames_dropped == 0 and src.ok
        assert all(f.pose is not None for f in frames)
        assert frames[0].stamp_s < frames[1].stamp_s < frames[2].stamp_s
    finally:
        src.close()
