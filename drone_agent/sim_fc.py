"""A simulated flight controller speaking MAVLink (pymavlink), and a raw .tlog replayer.

``SimFlightController`` flies a path (a callable ``t_s -> (lat_deg, lon_deg, alt_agl_m, roll_deg,
pitch_deg, yaw_deg)``) and streams HEARTBEAT (``heartbeat_hz``, 1 by default), GLOBAL_POSITION_INT, ATTITUDE and
GPS_RAW_INT (``rate_hz``, 10 by default) as system 1 / component 1, an ArduPilot quadcopter.
It honours MAV_CMD_SET_MESSAGE_INTERVAL (answered with COMMAND_ACK) and REQUEST_DATA_STREAM
loosely: a requested interval is kept to whole ticks of its loop. ``no_fix_s`` starts it
without a GPS fix (fix_type 1, lat = lon = 0 as ArduPilot sends before its EKF has a position);
``link_drops`` are (start_s, duration_s) windows in which nothing is sent or answered.

Paths: ``circle_path``, ``lawnmower_path``, and ``scene_flight`` which turns a synthetic
scene's camera path (``SceneStream.camera_pose(t)``: CameraPose in the ENU frame of an origin)
into vehicle lat/lon/alt/attitude for a camera mount, so that ``Telemetry`` +
``camera_pose_from_vehicle`` reproduce the scene's CameraPose.

``iter_tlog`` / ``replay_tlog`` send the raw bytes of each packet of a .tlog (bad ones too)
to a UDP listener, paced or as fast as a back-pressure callback allows.

    python -m drone_agent.sim_fc --port 14550 --duration 60 [--lat --lon --alt] [--path lawnmower]
    python -m drone_agent.sim_fc --port 14550 --replay flight.tlog --speed 10
"""

from __future__ import annotations

import argparse
import logging
import math
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from common.errors import TelemetryError
from common.geo import CameraMount, CameraPose, en_to_latlon, vehicle_attitude_for_camera

log = logging.getLogger(__name__)

FlightPath = Callable[[float], tuple[float, float, float, float, float, float]]

MSG_GLOBAL_POSITION_INT = 33
MSG_ATTITUDE = 30
MSG_GPS_RAW_INT = 24
MSG_SYS_STATUS = 1  # sent once a second with the heartbeat: the battery
MSG_HEARTBEAT = 0
CMD_SET_MESSAGE_INTERVAL = 511
# REQUEST_DATA_STREAM group -> messages of it that this simulator sends (ArduPilot's grouping)
_STREAM_GROUPS = {0: (MSG_GLOBAL_POSITION_INT, MSG_ATTITUDE, MSG_GPS_RAW_INT), 2: (MSG_GPS_RAW_INT,),
                  6: (MSG_GLOBAL_POSITION_INT,), 10: (MSG_ATTITUDE,)}
_GRAVITY = 9.80665
_HOME_MSL_M = 584.0


def _offset(origin_lat_deg: float, origin_lon_deg: float, east_m: float, north_m: float) -> tuple[float, float]:
    lat, lon = en_to_latlon(origin_lat_deg, origin_lon_deg, np.array([[east_m, north_m]]))
    return float(lat[0]), float(lon[0])


def circle_path(origin_lat_deg: float, origin_lon_deg: float, alt_agl_m: float = 30.0,
                radius_m: float = 40.0, speed_mps: float = 5.0) -> FlightPath:
    """Clockwise circle around the origin (seen from above), nose along the track, banked."""
    omega = speed_mps / radius_m
    bank_deg = math.degrees(math.atan(speed_mps * speed_mps / (_GRAVITY * radius_m)))

    def path(t_s: float):
        a = omega * t_s  # angle clockwise from north
        lat, lon = _offset(origin_lat_deg, origin_lon_deg, radius_m * math.sin(a), radius_m * math.cos(a))
        return lat, lon, alt_agl_m, bank_deg, 0.0, (math.degrees(a) + 90.0) % 360.0

    return path


def lawnmower_path(origin_lat_deg: float, origin_lon_deg: float, alt_agl_m: float = 30.0,
                   width_m: float = 120.0, spacing_m: float = 20.0, legs: int = 6, speed_mps: float = 5.0) -> FlightPath:
    """Survey pattern starting at the origin: legs north/south of width_m, stepping east by spacing_m,
    then back (a closed loop, endless)."""
    segments: list[tuple[float, float, float, float]] = []  # (e0, n0, e1, n1)
    for i in range(legs):
        e = i * spacing_m
        n0, n1 = (0.0, width_m) if i % 2 == 0 else (width_m, 0.0)
        segments.append((e, n0, e, n1))
        if i + 1 < legs:
            segments.append((e, n1, e + spacing_m, n1))
    last_e, last_n = segments[-1][2], segments[-1][3]
    segments.append((last_e, last_n, 0.0, 0.0))
    lengths = [math.hypot(s[2] - s[0], s[3] - s[1]) for s in segments]
    total = sum(lengths)

    def path(t_s: float):
        d = (speed_mps * t_s) % total
        for (e0, n0, e1, n1), length in zip(segments, lengths):
            if d <= length:
                w = d / length if length else 0.0
                lat, lon = _offset(origin_lat_deg, origin_lon_deg, e0 + w * (e1 - e0), n0 + w * (n1 - n0))
                return lat, lon, alt_agl_m, 0.0, 0.0, math.degrees(math.atan2(e1 - e0, n1 - n0)) % 360.0
            d -= length
        raise AssertionError("unreachable: d < total")

    return path


def scene_flight(camera_pose: Callable[[float], CameraPose], origin_lat_deg: float, origin_lon_deg: float,
                 mount: CameraMount | None = None) -> tuple[FlightPath, CameraMount]:
    """(path, mount) for a synthetic scene's camera path.

    The default mount is fixed (not stabilised), looks along the nose with the camera's pitch
    and field of view at t = 0, so a camera path with a varying pitch or roll becomes a vehicle
    attitude; camera_pose_from_vehicle(telemetry pose, mount, W, H) then gives back the scene's
    CameraPose (east = north = 0 at the vehicle's lat/lon) up to MAVLink's quantisation.
    """
    if mount is None:
        p0 = camera_pose(0.0)
        mount = CameraMount(pitch_deg=p0.pitch_deg, hfov_deg=p0.hfov_deg, stabilised=False)

    def path(t_s: float):
        pose = camera_pose(t_s)
        lat, lon = _offset(origin_lat_deg, origin_lon_deg, pose.east_m, pose.north_m)
        roll, pitch, yaw = vehicle_attitude_for_camera(pose, mount)
        return lat, lon, pose.alt_m, roll, pitch, yaw

    return path, mount


class SimFlightController:
    """A flight controller on a MAVLink connection, run by a thread (start/stop or ``with``)."""

    def __init__(self, conn: str = "udpout:127.0.0.1:14550", path: FlightPath | None = None, *,
                 origin_lat_deg: float = -35.3632, origin_lon_deg: float = 149.1652, alt_agl_m: float = 30.0,
                 rate_hz: float = 10.0, heartbeat_hz: float = 1.0, system_id: int = 1, component_id: int = 1, no_fix_s: float = 0.0,
                 link_drops: tuple[tuple[float, float], ...] = (), satellites: int = 12,
                 battery_drain_pct_per_min: float = 1.0, clock: Callable[[], float] = time.time) -> None:
        if rate_hz <= 0 or heartbeat_hz <= 0:
            raise TelemetryError(f"expected rate_hz > 0 and heartbeat_hz > 0, got {rate_hz}, {heartbeat_hz}")
        self._heartbeat_s = 1.0 / heartbeat_hz
        self.conn = conn
        self.path = path or circle_path(origin_lat_deg, origin_lon_deg, alt_agl_m)
        self._tick_s = 1.0 / rate_hz
        self._default_interval_s = self._tick_s
        self._ids = (system_id, component_id)
        self._no_fix_s = no_fix_s
        self._link_drops = tuple(link_drops)
        self._satellites = satellites
        self._battery_drain = battery_drain_pct_per_min  # from 100 % at t = 0, down to 0
        self._clock = clock
        # msg id -> interval in s (None = off); HEARTBEAT keeps heartbeat_hz
        self._intervals: dict[int, float | None] = {m: self._tick_s for m in (MSG_GLOBAL_POSITION_INT, MSG_ATTITUDE, MSG_GPS_RAW_INT)}
        self._last_sent: dict[int, float] = {}
        self.requested_intervals_us: dict[int, int] = {}  # what the client asked for, as asked
        self.sent: dict[str, int] = {}
        self.acks_sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._mav = None
        self._t0 = 0.0

    def start(self) -> None:
        from pymavlink import mavutil

        if self._thread is not None:
            raise TelemetryError("expected start() once, got a second call")
        try:
            self._mav = mavutil.mavlink_connection(self.conn, source_system=self._ids[0], source_component=self._ids[1])
        except (OSError, ValueError) as exc:
            raise TelemetryError(f"expected to open {self.conn!r}, got {exc}") from exc
        self._t0 = self._clock()
        self._thread = threading.Thread(target=self._run, name=f"sim-fc[{self.conn}]", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._mav is not None:
            self._mav.close()
            self._mav = None

    def __enter__(self) -> SimFlightController:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def state_at(self, t_s: float) -> tuple[float, float, float, float, float, float]:
        """What the path says at t_s after start (lat, lon, alt_agl, roll, pitch, yaw)."""
        return self.path(t_s)

    def _link_up(self, t_s: float) -> bool:
        return not any(start <= t_s < start + dur for start, dur in self._link_drops)

    def _run(self) -> None:
        next_tick = self._clock()
        try:
            while not self._stop.is_set():
                now = self._clock()
                t_s = now - self._t0
                up = self._link_up(t_s)
                self._drain(up)
                if up:
                    self._send_due(now, t_s)
                next_tick += self._tick_s
                if next_tick < now:  # fell behind (a slow CPU): do not try to catch up in a burst
                    next_tick = now + self._tick_s
                self._stop.wait(max(0.0, next_tick - self._clock()))
        except Exception:  # a path that raises ends the flight, loudly
            log.exception("simulated flight controller stopped")

    def _due(self, msg_id: int, now: float, interval_s: float | None) -> bool:
        if interval_s is None:
            return False
        last = self._last_sent.get(msg_id)
        if last is not None and now - last < interval_s - 0.5 * self._tick_s:
            return False
        self._last_sent[msg_id] = now
        return True

    def _count(self, name: str) -> None:
        self.sent[name] = self.sent.get(name, 0) + 1

    def _send_due(self, now: float, t_s: float) -> None:
        mav = self._mav.mav
        boot_ms = int(t_s * 1000) & 0xFFFFFFFF
        if self._due(MSG_HEARTBEAT, now, self._heartbeat_s):
            mav.heartbeat_send(2, 3, 1 | 128 | 16, 4, 4)  # QUADROTOR, ARDUPILOTMEGA, custom+armed+guided, GUIDED, ACTIVE
            self._count("HEARTBEAT")
        if self._due(MSG_SYS_STATUS, now, self._heartbeat_s):
            remaining = max(0, min(100, round(100 - self._battery_drain * t_s / 60)))
            mav.sys_status_send(0, 0, 0, 200, round(11100 + 16 * remaining), 1500, remaining, 0, 0, 0, 0, 0, 0)
            self._count("SYS_STATUS")
        send_pos = self._due(MSG_GLOBAL_POSITION_INT, now, self._intervals[MSG_GLOBAL_POSITION_INT])
        send_att = self._due(MSG_ATTITUDE, now, self._intervals[MSG_ATTITUDE])
        send_gps = self._due(MSG_GPS_RAW_INT, now, self._intervals[MSG_GPS_RAW_INT])
        if not (send_pos or send_att or send_gps):
            return
        lat, lon, alt, roll, pitch, yaw = self.path(t_s)
        fix = t_s >= self._no_fix_s
        if send_pos:
            lat2, lon2 = self.path(t_s + 0.1)[:2]
            v_n = (lat2 - lat) * math.pi / 180.0 * 6371008.8 / 0.1
            v_e = (lon2 - lon) * math.pi / 180.0 * 6371008.8 * math.cos(math.radians(lat)) / 0.1
            lat_e7, lon_e7 = (round(lat * 1e7), round(lon * 1e7)) if fix else (0, 0)
            mav.global_position_int_send(boot_ms, lat_e7, lon_e7, round((_HOME_MSL_M + alt) * 1000), round(alt * 1000),
                                         round(v_n * 100), round(v_e * 100), 0, round((yaw % 360.0) * 100) % 36000)
            self._count("GLOBAL_POSITION_INT")
        if send_att:
            yaw_rad = math.radians((yaw + 180.0) % 360.0 - 180.0)
            mav.attitude_send(boot_ms, math.radians(roll), math.radians(pitch), yaw_rad, 0.0, 0.0, 0.0)
            self._count("ATTITUDE")
        if send_gps:
            fix_type, sats = (3, self._satellites) if fix else (1, 3)
            mav.gps_raw_int_send(int(t_s * 1e6), fix_type, round(lat * 1e7), round(lon * 1e7), round((_HOME_MSL_M + alt) * 1000),
                                 80 if fix else 9999, 65535, 0, 0, sats)
            self._count("GPS_RAW_INT")

    def _drain(self, link_up: bool) -> None:
        """Read what the client sent (bounded); answer only while the link is up."""
        for _ in range(100):
            try:
                msg = self._mav.recv_msg()
            except Exception as exc:  # garbage from the client must not stop the simulator
                log.debug("sim-fc: unparseable input: %s", exc)
                continue
            if msg is None:
                return
            if link_up:
                self._handle(msg)

    def _handle(self, msg) -> None:
        mtype = msg.get_type()
        if mtype == "COMMAND_LONG" and msg.target_system in (0, self._ids[0]):
            if msg.command == CMD_SET_MESSAGE_INTERVAL:
                msg_id, interval_us = int(msg.param1), int(msg.param2)
                self.requested_intervals_us[msg_id] = interval_us
                ok = msg_id in self._intervals
                if ok:
                    self._intervals[msg_id] = None if interval_us < 0 else (
                        self._default_interval_s if interval_us == 0 else max(self._tick_s, interval_us * 1e-6))
                self._mav.mav.command_ack_send(CMD_SET_MESSAGE_INTERVAL, 0 if ok else 3)  # ACCEPTED / UNSUPPORTED
            else:
                self._mav.mav.command_ack_send(msg.command, 3)
            self.acks_sent += 1
        elif mtype == "REQUEST_DATA_STREAM" and msg.target_system in (0, self._ids[0]):
            for msg_id in _STREAM_GROUPS.get(msg.req_stream_id, ()):
                if msg.start_stop and msg.req_message_rate > 0:
                    self._intervals[msg_id] = max(self._tick_s, 1.0 / msg.req_message_rate)
                elif not msg.start_stop:
                    self._intervals[msg_id] = None


# -- raw .tlog replay -------------------------------------------------------------------------

def iter_tlog(path: str | Path) -> Iterator[tuple[float, bytes]]:
    """(log time in s, raw packet bytes) of every packet in a .tlog (8-byte big-endian usec stamp
    before each MAVLink 1 or 2 packet). Bytes that are not a packet start are skipped."""
    data = Path(path).read_bytes()
    ofs, n = 0, len(data)
    while ofs + 8 + 2 <= n:
        marker, length = data[ofs + 8], data[ofs + 9]
        if marker == 0xFE:
            size = length + 8
        elif marker == 0xFD and ofs + 10 < n:
            size = length + 12 + (13 if data[ofs + 10] & 0x01 else 0)
        else:
            ofs += 1
            continue
        if ofs + 8 + size > n:
            return
        (usec,) = struct.unpack_from(">Q", data, ofs)
        yield usec * 1e-6, data[ofs + 8: ofs + 8 + size]
        ofs += 8 + size


def replay_tlog(path: str | Path, host: str, port: int, *, speed: float = math.inf,
                packets: list[bytes] | None = None, chunk: int = 64,
                wait: Callable[[int], None] | None = None,
                stop: threading.Event | None = None) -> int:
    """Send each packet of a .tlog as one UDP datagram to host:port; returns the number sent.

    speed: times the recorded pace (inf = no pacing). wait(sent) is called after every ``chunk``
    packets and at the end, for back-pressure (e.g. wait until the receiver has counted them).
    packets: pre-read packets (from iter_tlog) to replay instead of reading path.
    """
    items = packets if packets is not None else [p for _, p in iter_tlog(path)]
    stamps = None if packets is not None or not math.isfinite(speed) else [t for t, _ in iter_tlog(path)]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0
    try:
        t_start = time.monotonic()
        for i, pkt in enumerate(items):
            if stop is not None and stop.is_set():
                break
            if stamps is not None:
                delay = t_start + (stamps[i] - stamps[0]) / speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            sock.sendto(pkt, (host, port))
            sent += 1
            if wait is not None and sent % chunk == 0:
                wait(sent)
        if wait is not None:
            wait(sent)
    finally:
        sock.close()
    return sent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m drone_agent.sim_fc", description=__doc__.split("\n\n")[0])
    parser.add_argument("--port", type=int, required=True, help="UDP port of the agent (udpin on its side)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--listen", action="store_true", help="listen (udpin) instead of sending to host:port")
    parser.add_argument("--duration", type=float, default=60.0, help="seconds to fly (default 60)")
    parser.add_argument("--lat", type=float, default=-35.3632)
    parser.add_argument("--lon", type=float, default=149.1652)
    parser.add_argument("--alt", type=float, default=30.0, help="altitude above ground in m")
    parser.add_argument("--path", choices=("circle", "lawnmower"), default="circle")
    parser.add_argument("--rate-hz", type=float, default=10.0)
    parser.add_argument("--no-fix-s", type=float, default=0.0, help="seconds without GPS fix at the start")
    parser.add_argument("--drop", action="append", default=[], metavar="START:DUR", help="link drop window (repeatable)")
    parser.add_argument("--replay", metavar="TLOG", help="send the raw packets of a .tlog instead of flying")
    parser.add_argument("--speed", type=float, default=1.0, help="replay pace (times recorded)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.replay:
        n = replay_tlog(args.replay, args.host, args.port, speed=args.speed)
        print(f"replayed {n} packets to {args.host}:{args.port}")
        return 0
    try:
        drops = tuple((float(a), float(b)) for a, b in (d.split(":") for d in args.drop))
    except ValueError:
        parser.error(f"expected --drop START:DUR in seconds, got {args.drop}")
    make = circle_path if args.path == "circle" else lawnmower_path
    conn = f"udpin:{args.host}:{args.port}" if args.listen else f"udpout:{args.host}:{args.port}"
    sim = SimFlightController(conn, make(args.lat, args.lon, args.alt), rate_hz=args.rate_hz,
                              no_fix_s=args.no_fix_s, link_drops=drops)
    stop = threading.Event()
    try:
        import signal

        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    except ValueError:  # not the main thread
        pass
    with sim:
        try:
            stop.wait(args.duration)
        except KeyboardInterrupt:
            pass
    print(f"sent {sim.sent}, acks {sim.acks_sent}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
