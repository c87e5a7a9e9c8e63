"""Telemetry over real loopback UDP: the recorded flight, hand-made packets, garbage, link loss."""

from __future__ import annotations

import math
import os
import random
import threading
import time

import pytest
from pymavlink import mavutil

from common.errors import TelemetryError
from drone_agent.sim_fc import iter_tlog, replay_tlog
from drone_agent.telemetry import Telemetry, parse_connection
from tests.telemetry.doubles_mavlink import TLOG, FakeClock, VehicleSocket, processed, wait_for

# (connection, baud, expected (kind, device, baud)) ; None = TelemetryError
CONNECTIONS = [
    ("", 57600, None),
    ("udpin:0.0.0.0:14550", 57600, ("net", "udpin:0.0.0.0:14550", 57600)),
    ("udpout:10.0.0.2:14550", 57600, ("net", "udpout:10.0.0.2:14550", 57600)),
    ("udp:127.0.0.1:0", 57600, ("net", "udp:127.0.0.1:0", 57600)),
    ("tcp:127.0.0.1:5760", 57600, ("net", "tcp:127.0.0.1:5760", 57600)),
    ("/dev/ttyUSB0", 921600, ("serial", "/dev/ttyUSB0", 921600)),
    ("/dev/ttyACM0,115200", 57600, ("serial", "/dev/ttyACM0", 115200)),
    (TLOG, 57600, ("file", TLOG, 57600)),
    ("udpin:14550", 57600, None),
    ("udpin:0.0.0.0:99999", 57600, None),
    ("udpout:host:port", 57600, None),
    ("/dev/ttyUSB0,fast", 57600, None),
    ("/dev/ttyUSB0", 0, None),
    ("missing-flight.tlog", 57600, None),
    ("bluetooth", 57600, None),
]


@pytest.mark.parametrize("conn,baud,expected", CONNECTIONS)
def test_parse_connection(conn, baud, expected):
    if expected is None:
        with pytest.raises(TelemetryError, match="expected"):
            parse_connection(conn, baud)
    else:
        assert parse_connection(conn, baud) == expected


@pytest.fixture
def udp_telemetry():
    """Factory: a started Telemetry on udpin:127.0.0.1:<free port>; all closed at the end."""
    made = []

    def make(**kw):
        tel = Telemetry("udpin:127.0.0.1:0", **kw)
        tel.start()
        made.append(tel)
        return tel, tel.status()["local_port"]

    yield make
    for tel in made:
        tel.close()
        assert not tel._thread.is_alive()


def _file_truth():
    """Direct pymavlink read of the tlog: vehicle positions (lat, lon, alt, fix) in order once an
    attitude is known (history() leaves out earlier ones), and message counts."""
    m = mavutil.mavlink_connection(TLOG)
    positions, bad, valid, ignored = [], 0, 0, 0
    locked, fix_type, attitude = False, 0, False
    while (msg := m.recv_msg()) is not None:
        if msg.get_type() == "BAD_DATA":
            bad += 1
            continue
        valid += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (1, 1) and msg.get_type() == "HEARTBEAT":
            locked = True
        if src != (1, 1) or not locked:
            ignored += 1
            continue
        if msg.get_type() == "GPS_RAW_INT":
            fix_type = msg.fix_type
        elif msg.get_type() == "ATTITUDE":
            attitude = True
        elif msg.get_type() == "GLOBAL_POSITION_INT" and attitude:
            fix = fix_type >= 3 and not (msg.lat == 0 and msg.lon == 0)
            positions.append((msg.lat * 1e-7, msg.lon * 1e-7, msg.relative_alt * 1e-3, fix))
    m.close()
    return positions, bad, valid, ignored


def test_recorded_flight_replayed_over_udp_matches_the_log(udp_telemetry):
    truth, bad, valid, ignored = _file_truth()
    packets = [p for _, p in iter_tlog(TLOG)]
    assert len(packets) == bad + valid
    tel, port = udp_telemetry(history_len=4000)
    sent = replay_tlog(TLOG, "127.0.0.1", port, packets=packets, chunk=32,  # <= 64 in flight: no UDP loss
                       wait=lambda n: wait_for(lambda: processed(tel) >= n - 32, 20, f"{n} packets handled"))
    wait_for(lambda: processed(tel) >= sent, 10, "all packets handled")
    st = tel.status()
    assert st["rejected"] == bad == 1314          # the log's packets with a stale CRC
    assert st["messages"] == valid
    assert st["ignored"] == ignored                # GCS heartbeats, radio, GCS requests
    assert st["vehicle_sysid"] == 1
    got = [(p.lat_deg, p.lon_deg, p.alt_agl_m, p.gps_fix) for p in tel.history()]
    assert len(got) == len(truth) == 2832  # 2833 in the log, the first before any ATTITUDE
    for g, t in zip(got, truth):
        assert g[:3] == pytest.approx(t[:3], abs=1e-9)
        assert g[3] == t[3]
    assert not got[0][3] and got[0][:2] == (0.0, 0.0)        # the no-fix start
    first_fix = next(i for i, g in enumerate(got) if g[3])
    assert first_fix > 0 and abs(got[first_fix][0] + 35.36) < 0.01
    assert st["gps_fix"] is True


def test_tlog_file_replay_mode():
    tel = Telemetry(TLOG, replay_speed=5000.0)
    tel.start()
    try:
        wait_for(lambda: tel.status()["eof"], 20, "end of the log")
        st = tel.status()
        assert st["rejected"] == 1314 and st["vehicle_sysid"] == 1 and st["link_ok"]
        pose = tel.latest()
        assert pose.gps_fix and pose.lat_deg == pytest.approx(-35.3632, abs=0.01)
    finally:
        tel.close()


def test_corrupted_and_garbage_packets_are_rejected_and_counted(udp_telemetry):
    tel, port = udp_telemetry()
    veh = VehicleSocket(port)
    rng = random.Random(5)
    try:
        veh.heartbeat()
        veh.attitude(0.0, 0.0, 0.0)
        wait_for(lambda: processed(tel) == 2, what="heartbeat and attitude")
        n_good = n_bad = 0
        for i in range(60):
            pkt = bytearray(veh.packet("global_position_int", i, -353632000 + i, 1491652000, 500000, 30000, 0, 0, 0, 0))
            kind = i % 3
            if kind == 1:  # flip one payload byte: CRC fails
                pkt[6 + rng.randrange(len(pkt) - 8)] ^= 0x5A
                n_bad += 1
            elif kind == 2:  # a datagram of noise without a packet marker
                pkt = bytes(rng.choice([b for b in range(256) if b not in (0xFE, 0xFD)]) for _ in range(rng.randint(1, 40)))
                n_bad += 1
            else:
                n_good += 1
            veh.send_raw(bytes(pkt))
        wait_for(lambda: processed(tel) >= 2 + 60, what="all datagrams handled")
        st = tel.status()
        assert st["rejected"] == n_bad == 40 and st["messages"] == 2 + n_good
        assert [round(p.lat_deg * 1e7) for p in tel.history()] == [-353632000 + i for i in range(0, 60, 3)]
    finally:
        veh.close()


def test_never_crashes_on_garbage(udp_telemetry):
    tel, port = udp_telemetry()
    veh = VehicleSocket(port)
    rng = random.Random(9)
    try:
        good = veh.packet("heartbeat", 2, 3, 81, 0, 4, 3)
        for _ in range(300):  # random bytes, truncated and spliced packets, markers with silly lengths
            choice = rng.randrange(4)
            if choice == 0:
                data = bytes(rng.randrange(256) for _ in range(rng.randint(0, 300)))
            elif choice == 1:
                data = good[: rng.randint(1, len(good) - 1)]
            elif choice == 2:
                data = bytes([0xFE, 255]) + os.urandom(rng.randint(0, 60))
            else:
                data = bytes([0xFD, rng.randrange(256), rng.randrange(256)]) + os.urandom(rng.randint(0, 60))
            veh.send_raw(data)
        # after the storm, the reader is alive and a clean stream parses again
        for _ in range(3):
            veh.send_raw(bytes(300))  # zeros flush any half-parsed packet (rejected as bad prefix)
        wait_for(lambda: tel.status()["rejected"] > 0, what="rejections")
        veh.heartbeat()
        veh.attitude(0.1, 0.0, 1.0)
        veh.position(-35.0, 149.0, 20.0)
        wait_for(lambda: tel.latest() is not None and tel.latest().lat_deg == pytest.approx(-35.0), what="clean pose")
        assert tel._thread.is_alive()
    finally:
        veh.close()


def test_gcs_heartbeats_and_other_systems_are_ignored(udp_telemetry):
    tel, port = udp_telemetry()
    veh = VehicleSocket(port)
    try:
        veh.heartbeat(sysid=255, compid=190, mav_type=6, autopilot=8)   # a GCS
        veh.heartbeat(sysid=1, compid=154, mav_type=26, autopilot=8)    # a gimbal
        veh.position(10.0, 10.0, 5.0, sysid=255)                        # before any vehicle: ignored
        wait_for(lambda: tel.status()["ignored"] == 3, what="three ignored")
        assert tel.status()["vehicle_sysid"] is None and not tel.status()["link_ok"]
        veh.heartbeat(sysid=1)
        veh.attitude(0.0, 0.0, 0.0, sysid=2)
        veh.position(20.0, 20.0, 5.0, sysid=2)                          # another vehicle
        veh.heartbeat(sysid=2)
        veh.attitude(0.0, 0.0, 0.0)
        veh.position(-35.0, 149.0, 30.0)
        wait_for(lambda: len(tel.history()) == 1, what="one vehicle position")
        st = tel.status()
        assert st["vehicle_sysid"] == 1 and st["link_ok"] and st["ignored"] == 6
        assert tel.history()[0].lat_deg == pytest.approx(-35.0)
    finally:
        veh.close()


def test_stream_requests_link_loss_and_recovery(udp_telemetry):
    clock = FakeClock(1000.0)
    tel, port = udp_telemetry(clock=clock, link_timeout_s=3.0, rate_hz=5.0)
    veh = VehicleSocket(port)
    try:
        veh.heartbeat()
        wait_for(lambda: tel.status()["link_ok"], what="link up")
        sent, deadline = [], time.monotonic() + 5.0  # a loaded machine may take longer than one 0.3 s window
        while time.monotonic() < deadline:
            sent += veh.received(0.3)
            intervals = {int(m.param1): int(m.param2) for m in sent if m.get_type() == "COMMAND_LONG" and m.command == 511}
            if len(intervals) == 3 and len({m.req_stream_id for m in sent if m.get_type() == "REQUEST_DATA_STREAM"}) == 3:
                break
        assert intervals == {33: 200000, 30: 200000, 24: 200000}
        assert {m.req_stream_id for m in sent if m.get_type() == "REQUEST_DATA_STREAM"} == {6, 10, 2}
        assert any(m.get_type() == "HEARTBEAT" and m.type == 18 for m in sent)  # we announce ourselves
        assert all(m.target_system == 1 for m in sent if m.get_type() == "COMMAND_LONG")
        for _ in range(3):
            veh.send("command_ack", 511, 0)
        wait_for(lambda: tel.status()["streams_acked"], what="acks")
        veh.attitude(0.0, 0.0, 0.0)
        veh.position(-35.0, 149.0, 30.0)
        wait_for(lambda: tel.latest() is not None, what="a pose")
        clock.set(1002.9)
        assert tel.status()["link_ok"] and tel.pose_at(1000.5) is not None
        clock.set(1003.5)
        wait_for(lambda: tel.status()["link_losses"] == 1, what="link loss counted")
        st = tel.status()
        assert not st["link_ok"] and not st["streams_acked"] and st["last_heartbeat_age_s"] == pytest.approx(3.5)
        assert tel.pose_at(1003.5) is None          # nothing new since 1000: too far past the history
        requests = st["stream_requests"]
        veh.heartbeat()
        wait_for(lambda: tel.status()["link_ok"], what="link back")
        wait_for(lambda: tel.status()["stream_requests"] > requests, what="streams requested again")
    finally:
        veh.close()


def _feed(tel, veh, clock, t, fn, *args):
    clock.set(t)
    before = processed(tel)
    fn(*args)
    wait_for(lambda: processed(tel) > before, what=f"{fn.__name__} at {t}")


def test_interpolation_wrap_extrapolation_and_gaps(udp_telemetry):
    clock = FakeClock(100.0)
    tel, port = udp_telemetry(clock=clock, max_extrapolate_s=1.0, max_gap_s=2.0)
    veh = VehicleSocket(port)
    try:
        assert tel.pose_at(100.0) is None                        # no data at all
        _feed(tel, veh, clock, 100.0, veh.heartbeat)
        _feed(tel, veh, clock, 100.0, veh.gps, 3, 9)
        _feed(tel, veh, clock, 100.0, veh.attitude, math.radians(-179.0), 0.0, math.radians(350.0 - 360.0))
        _feed(tel, veh, clock, 100.0, veh.position, -35.0, 149.0, 20.0)
        assert tel.pose_at(100.05) is not None                   # extrapolation within 1 s
        _feed(tel, veh, clock, 100.2, veh.attitude, math.radians(179.0), math.radians(10.0), math.radians(10.0))
        _feed(tel, veh, clock, 100.2, veh.position, -35.00001, 149.00002, 22.0, 5.0, -2.0)
        mid = tel.pose_at(100.1)
        assert mid.lat_deg == pytest.approx(-35.000005, abs=1e-9) and mid.lon_deg == pytest.approx(149.00001, abs=1e-9)
        assert mid.alt_agl_m == pytest.approx(21.0) and mid.pitch_deg == pytest.approx(5.0)
        assert mid.yaw_deg == pytest.approx(0.0, abs=1e-4) or mid.yaw_deg == pytest.approx(360.0, abs=1e-4)
        assert abs(mid.roll_deg) == pytest.approx(180.0, abs=1e-4)   # -179 -> 179 goes through 180, not 0
        assert mid.gps_fix and mid.satellites == 9 and mid.stamp_s == 100.1
        assert tel.pose_at(99.9) is None                          # before the history
        ahead = tel.pose_at(100.7)                                # 0.5 s of dead reckoning at 5 m/s north, 2 m/s west
        assert (ahead.lat_deg - (-35.00001)) * math.pi / 180 * 6371008.8 == pytest.approx(2.5, rel=1e-3)
        assert (ahead.lon_deg - 149.00002) * math.pi / 180 * 6371008.8 * math.cos(math.radians(35.0)) == pytest.approx(-1.0, rel=1e-3)
        assert tel.pose_at(101.3) is None                         # > 1 s past the newest
        _feed(tel, veh, clock, 105.0, veh.attitude, 0.0, 0.0, 0.0)
        _feed(tel, veh, clock, 105.0, veh.position, -35.0, 149.0, 20.0)
        assert tel.pose_at(103.0) is None                         # inside a 4.8 s gap: unknown
        assert tel.pose_at(105.0) is not None
        # the nearest samples within a tolerance, else nothing (never a pose from elsewhere)
        assert tel.pose_near(103.0, 0.5) is None and tel.pose_near(103.0, 0.0) is None
        near = tel.pose_near(104.6, 0.5)
        assert (near.stamp_s, near.lat_deg, near.alt_agl_m) == (105.0, -35.0, 20.0)
        assert tel.pose_near(100.45, 0.3).stamp_s == 100.2 and tel.pose_near(100.45, 0.1) is None
        assert tel.pose_near(100.1, 0.0).stamp_s == 100.1         # interpolated when it can be
    finally:
        veh.close()


# (GPS_RAW_INT fix_type or None for none sent, lat, lon, expected gps_fix)
FIX_CASES = [
    (None, -35.0, 149.0, True),      # no GPS_RAW_INT at all: a non-zero position counts
    (None, 0.0, 0.0, False),
    (1, -35.0, 149.0, False),        # no fix
    (2, -35.0, 149.0, False),        # 2D fix is not enough
    (3, -35.0, 149.0, True),
    (6, -35.0, 149.0, True),         # RTK fixed
    (3, 0.0, 0.0, False),            # EKF without a position yet
]


@pytest.mark.parametrize("fix_type,lat,lon,expected", FIX_CASES)
def test_gps_fix_rules(udp_telemetry, fix_type, lat, lon, expected):
    tel, port = udp_telemetry()
    veh = VehicleSocket(port)
    try:
        veh.heartbeat()
        if fix_type is not None:
            veh.gps(fix_type, 7)
        veh.attitude(0.0, 0.0, 0.0)
        veh.position(lat, lon, 10.0)
        pose = wait_for(tel.latest, what="pose")
        assert pose.gps_fix is expected and tel.status()["gps_fix"] is expected
    finally:
        veh.close()


def test_serial_link_over_a_pty():
    master, slave = os.openpty()
    tel = Telemetry(os.ttyname(slave), baud=57600)
    tel.start()
    veh = VehicleSocket.__new__(VehicleSocket)  # only the encoders
    veh._encoders = {}
    try:
        for name, args in (("heartbeat", (2, 3, 81, 0, 4, 3)), ("attitude", (0, 0.1, 0.0, 0.5, 0, 0, 0)),
                           ("global_position_int", (0, -353000000, 1490000000, 600000, 25000, 0, 0, 0, 0))):
            os.write(master, veh.packet(name, *args))
        pose = wait_for(tel.latest, what="pose over serial")
        assert pose.lat_deg == pytest.approx(-35.3) and pose.alt_agl_m == pytest.approx(25.0)
        assert tel.status()["link_ok"]
    finally:
        tel.close()
        os.close(master)
        os.close(slave)


def test_open_failures_are_named_errors():
    with pytest.raises(TelemetryError):
        Telemetry("/dev/does-not-exist-tty").start()
    with pytest.raises(TelemetryError):  # nothing listens on port 1
        Telemetry("tcp:127.0.0.1:1").start()
    with pytest.raises(TelemetryError, match="expected"):
        Telemetry("udpin:127.0.0.1:0", link_timeout_s=0)


def test_close_stops_the_reader_quickly():
    tel = Telemetry("udpin:127.0.0.1:0")
    tel.start()
    done = threading.Event()
    threading.Thread(target=lambda: (tel.close(), done.set()), daemon=True).start()
    assert done.wait(1.5) and not tel._thread.is_alive()
    tel.close()  # twice is fine
