"""Flight-controller telemetry over MAVLink (pymavlink): the vehicle's pose at a frame's capture time.

``Telemetry(conn)`` opens a link users know from MAVProxy / QGroundControl:

- ``udpin:0.0.0.0:14550`` listen for a flight controller / router that sends to us
  (port 0 picks a free one, see ``status()["local_port"]``); ``udp:HOST:PORT`` is the same;
- ``udpout:HOST:PORT`` send to a listener (we send a heartbeat first so it learns our address);
- ``tcp:HOST:PORT`` connect to a TCP server (e.g. SITL on 5760), ``tcpin:HOST:PORT`` listen;
- ``/dev/ttyUSB0`` (serial, ``baud``; ``/dev/ttyUSB0,921600`` also accepted) and ``COM3``;
- a ``.tlog`` file, replayed at ``replay_speed`` times its recorded pace.

A reader thread locks onto the vehicle: the first HEARTBEAT from a flight controller (not a
GCS: MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, gimbals, companions are ignored; ``system_id`` pins
one). It then asks for GLOBAL_POSITION_INT, ATTITUDE and GPS_RAW_INT at ``rate_hz``
(MAV_CMD_SET_MESSAGE_INTERVAL, plus REQUEST_DATA_STREAM for older firmware), repeated until
acknowledged and again after a link loss. Only messages from the vehicle's system and
component feed the pose; others are counted as ignored; packets failing CRC or unparseable
bytes (pymavlink BAD_DATA) are counted as rejected, never raised.

Samples are stamped with ``clock()`` at receipt (the capture clock of the frames must be the
same clock) and kept in bounded rings; ``pose_at(stamp_s)`` interpolates position and attitude
(angles across the 0/360 wrap) and dead-reckons at most ``max_extrapolate_s`` past the newest
position with its velocity (not while the link is lost). It returns None when it cannot say (no
data yet, a stamp before the history or past its newest sample while the link is lost or by more
than ``max_extrapolate_s``, or inside a gap longer than ``max_gap_s`` in the data), and a pose with
``gps_fix=False`` while the GPS has no 3D fix (GPS_RAW_INT fix_type < 3,
or lat = lon = 0): callers then leave positions out of the report.
"""

from __future__ import annotations

import bisect
import collections
import logging
import math
import os
import socket
import threading
import time
from collections.abc import Callable

from common.errors import TelemetryError
from common.geo import VehiclePose

__all__ = ["Telemetry", "VehiclePose", "parse_connection"]

log = logging.getLogger(__name__)

MSG_GLOBAL_POSITION_INT = 33
MSG_ATTITUDE = 30
MSG_GPS_RAW_INT = 24
STREAMED_MSG_IDS = (MSG_GLOBAL_POSITION_INT, MSG_ATTITUDE, MSG_GPS_RAW_INT)
CMD_SET_MESSAGE_INTERVAL = 511
# REQUEST_DATA_STREAM groups carrying those messages on ArduPilot: POSITION, EXTRA1, EXTENDED_STATUS
DATA_STREAM_IDS = (6, 10, 2)
BATTERY_FRESH_S = 10.0  # a SYS_STATUS battery reading older than this is not reported

_EARTH_RADIUS_M = 6371008.8
_NET_PREFIXES = ("udpin:", "udpout:", "udp:", "tcp:", "tcpin:")
_LOG_SUFFIXES = (".tlog", ".mavlink")
_REQUEST_RETRY_S = 2.0
_REQUEST_TRIES = 5
_HEARTBEAT_PERIOD_S = 1.0
_RATE_SNAPSHOT_S = 0.25
_SELECT_WAIT_S = 0.05
_PERIODIC_S = 0.01  # heartbeat out, stream requests, link check, rate snapshot
_UDP_RCVBUF_BYTES = 1 << 20


def parse_connection(conn: str, baud: int) -> tuple[str, str, int]:
    """Validate a connection string -> (kind "net" | "file" | "serial", device, baud)."""
    if not isinstance(conn, str) or not conn.strip():
        raise TelemetryError("expected a MAVLink connection (udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, /dev/ttyUSB0, "
                             f"FILE.tlog), got {conn!r}")
    conn = conn.strip()
    if conn.startswith(_NET_PREFIXES):
        address = conn.split(":", 1)[1]
        host, _, port = address.rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise TelemetryError(f"expected {conn.split(':', 1)[0]}:HOST:PORT with a port 0-65535, got {conn!r}")
        return "net", conn, baud
    if conn.lower().endswith(_LOG_SUFFIXES):
        if not os.path.isfile(conn):
            raise TelemetryError(f"expected an existing telemetry log file, got {conn!r}")
        return "file", conn, baud
    if conn.startswith("/dev/") or conn.upper().startswith("COM"):
        device, sep, rate = conn.partition(",")
        if sep:
            if not rate.isdigit() or int(rate) <= 0:
                raise TelemetryError(f"expected DEVICE,BAUD with an integer baud rate, got {conn!r}")
            baud = int(rate)
        if baud <= 0:
            raise TelemetryError(f"expected a baud rate > 0, got {baud}")
        return "serial", device, baud
    raise TelemetryError("expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, a serial device or a .tlog "
                         f"file, got {conn!r}")


def _wrap180(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


def _lerp_angle(a_deg: float, b_deg: float, w: float) -> float:
    return a_deg + w * _wrap180(b_deg - a_deg)


class _Ring:
    """Bounded, time-ordered samples (tuples whose first item is the stamp)."""

    def __init__(self, maxlen: int) -> None:
        self.items: collections.deque[tuple] = collections.deque(maxlen=maxlen)

    def append(self, item: tuple) -> None:
        if self.items and item[0] < self.items[-1][0]:  # a clock step back: keep the ring ordered
            item = (self.items[-1][0],) + tuple(item[1:])
        self.items.append(item)

    def bracket(self, stamp_s: float, max_gap_s: float, max_after_s: float) -> tuple[tuple, tuple, float] | None:
        """(before, after, weight of after) around stamp_s; after = before past the newest."""
        items = self.items
        if not items or stamp_s < items[0][0] or stamp_s > items[-1][0] + max_after_s:
            return None
        i = bisect.bisect_right(items, stamp_s, key=lambda s: s[0])
        if i >= len(items):
            return items[-1], items[-1], 0.0
        a, b = items[i - 1], items[i]
        span = b[0] - a[0]
        if span > max_gap_s:
            return None
        return a, b, (stamp_s - a[0]) / span if span > 0 else 0.0


def _nearest(items, stamp_s: float, tolerance_s: float) -> tuple | None:
    """The sample of a time-ordered ring nearest to stamp_s, if within tolerance_s."""
    if not items:
        return None
    i = bisect.bisect_left(items, stamp_s, key=lambda s: s[0])
    best = min((items[j] for j in (i - 1, i) if 0 <= j < len(items)), key=lambda s: abs(s[0] - stamp_s))
    return best if abs(best[0] - stamp_s) <= tolerance_s else None


def _make_pose(stamp_s: float, position: tuple, att: tuple[tuple, tuple, float]) -> VehiclePose:
    """VehiclePose of (lat, lon, alt_agl, fix, sats) and an attitude bracket (before, after, weight)."""
    lat, lon, alt, fix, sats = position
    r0, r1, w = att
    return VehiclePose(stamp_s=stamp_s, lat_deg=lat, lon_deg=_wrap180(lon), alt_agl_m=alt,
                       roll_deg=_wrap180(_lerp_angle(r0[1], r1[1], w)), pitch_deg=_wrap180(_lerp_angle(r0[2], r1[2], w)),
                       yaw_deg=_lerp_angle(r0[3], r1[3], w) % 360.0, gps_fix=bool(fix), satellites=int(sats))


class Telemetry:
    """Owns the pymavlink connection and a reader thread; see the module docstring."""

    def __init__(self, conn: str, baud: int = 57600, link_timeout_s: float = 3.0, clock: Callable[[], float] = time.time,
                 *, rate_hz: float = 10.0, system_id: int | None = None, history_len: int = 600,
                 max_extrapolate_s: float = 1.0, max_gap_s: float = 2.0, replay_speed: float = 1.0,
                 source_system: int = 255, source_component: int = 191) -> None:
        self._kind, self._device, self._baud = parse_connection(conn, baud)
        if link_timeout_s <= 0 or rate_hz <= 0 or history_len < 2 or replay_speed <= 0:
            raise TelemetryError(f"expected link_timeout_s > 0, rate_hz > 0, history_len >= 2, replay_speed > 0, "
                                 f"got {link_timeout_s}, {rate_hz}, {history_len}, {replay_speed}")
        self.conn = conn
        self._link_timeout_s = float(link_timeout_s)
        self._clock = clock
        self._rate_hz = float(rate_hz)
        self._pinned_sysid = system_id
        self._max_extrapolate_s = float(max_extrapolate_s)
        self._max_gap_s = float(max_gap_s)
        self._replay_speed = float(replay_speed)
        self._source = (int(source_system), int(source_component))
        self._lock = threading.Lock()
        self._positions = _Ring(history_len)  # (stamp, lat, lon, alt_agl, v_north, v_east, fix, sats)
        self._attitudes = _Ring(history_len)  # (stamp, roll, pitch, yaw)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._mav = None
        # reader-thread state
        self._vehicle: tuple[int, int] | None = None  # (system, component) of the autopilot
        self._last_heartbeat_s: float | None = None
        self._link_was_ok = False
        self._gps: tuple[float, int, int] | None = None  # (stamp, fix_type, satellites)
        self._battery: tuple[float, int] | None = None  # (stamp, percent remaining) from SYS_STATUS
        self._acks = 0  # accepted SET_MESSAGE_INTERVAL acknowledgements since the last (re)start of requests
        self._request_tries = 0
        self._last_request_s = -math.inf
        self._last_own_heartbeat_s = -math.inf
        self._rate_snaps: collections.deque[tuple[float, int]] = collections.deque(maxlen=16)
        self._replay_t0: tuple[float, float] | None = None  # (log time, clock) of the first message
        self._counts = collections.Counter()  # messages, rejected, ignored, link_losses, errors
        self._eof = False

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Open the connection (TelemetryError if it cannot be opened) and start the reader."""
        if self._thread is not None:
            raise TelemetryError("expected start() once, got a second call")
        self._mav = self._open()
        self._thread = threading.Thread(target=self._run, name=f"telemetry[{self.conn}]", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the reader (bounded wait) and close the connection. Safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            if self._thread.is_alive():
                log.warning("telemetry reader did not stop within 2 s")
        if self._mav is not None:
            try:
                self._mav.close()
            except OSError as exc:
                log.debug("closing %s: %s", self.conn, exc)
            self._mav = None

    def __enter__(self) -> Telemetry:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _open(self):
        from pymavlink import mavutil

        src_sys, src_comp = self._source
        try:
            if self._kind == "serial":
                return mavutil.mavlink_connection(self._device, baud=self._baud, source_system=src_sys, source_component=src_comp)
            if self._kind == "file":
                return mavutil.mavlink_connection(self._device)
            mav = mavutil.mavlink_connection(self._device, source_system=src_sys, source_component=src_comp,
                                             retries=1, reconnect_delay=0.2)
            sock = getattr(mav, "port", None)
            if isinstance(sock, socket.socket) and sock.type == socket.SOCK_DGRAM:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _UDP_RCVBUF_BYTES)  # ride out bursts (capped by the kernel)
            return mav
        except ImportError as exc:  # pyserial missing
            raise TelemetryError(f"expected pyserial for serial links ({self._device}), got {exc}") from exc
        except (OSError, ValueError) as exc:  # bind/connect/open failures; pymavlink raises ValueError on bad host:port
            raise TelemetryError(f"expected to open MAVLink connection {self.conn!r}, got {exc}") from exc
        except Exception as exc:  # serial.SerialException and the like (pyserial's own classes)
            raise TelemetryError(f"expected to open MAVLink connection {self.conn!r}, got {type(exc).__name__}: {exc}") from exc

    # -- reader thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        mav = self._mav
        last_periodic = -math.inf
        while not self._stop.is_set():
            try:
                msg = mav.recv_msg()
            except Exception as exc:  # garbage must never stop the reader; pymavlink raises many kinds
                self._counts["rejected"] += 1
                self._counts["errors"] += 1
                log.debug("unparseable MAVLink input on %s: %s", self.conn, exc)
                if isinstance(exc, OSError):
                    self._stop.wait(0.5)  # a broken socket / serial port: do not spin
                continue
            now = self._clock()  # the receipt stamp of msg
            tick = time.monotonic()  # throttles the periodic work (whatever clock() is)
            if tick - last_periodic >= _PERIODIC_S:
                self._periodic(mav, now)
                last_periodic = tick
            if msg is None:
                if self._kind == "file":
                    self._eof = True
                    log.info("end of telemetry log %s", self.conn)
                    return
                mav.select(_SELECT_WAIT_S)
                continue
            if self._kind == "file":
                if not self._pace(msg):
                    return
                now = self._clock()
            try:
                self._handle(mav, msg, now)
            except (AttributeError, TypeError, ValueError) as exc:  # a message with unexpected field values
                self._counts["rejected"] += 1
                log.debug("bad %s from %s: %s", msg.get_type(), self.conn, exc)

    def _pace(self, msg) -> bool:
        """Wait until a log message is due at replay_speed; False if stopped meanwhile."""
        log_t = getattr(msg, "_timestamp", None)
        if log_t is None or msg.get_type() == "BAD_DATA":
            return True
        if self._replay_t0 is None:
            self._replay_t0 = (log_t, self._clock())
        due = self._replay_t0[1] + (log_t - self._replay_t0[0]) / self._replay_speed
        delay = due - self._clock()
        return not (delay > 0 and self._stop.wait(delay))

    def _periodic(self, mav, now: float) -> None:
        with self._lock:
            if not self._rate_snaps or now - self._rate_snaps[-1][0] >= _RATE_SNAPSHOT_S:
                self._rate_snaps.append((now, self._counts["messages"]))
        link_ok = self._link_ok(now)
        if self._link_was_ok and not link_ok:
            self._counts["link_losses"] += 1
            log.warning("MAVLink link lost: no vehicle heartbeat for %.1f s", self._link_timeout_s)
            self._acks = 0
            self._request_tries = 0
        self._link_was_ok = link_ok
        if self._kind == "file":
            return
        if now - self._last_own_heartbeat_s >= _HEARTBEAT_PERIOD_S:
            self._last_own_heartbeat_s = now
            self._send(mav, "heartbeat_send", 18, 8, 0, 0, 4)  # ONBOARD_CONTROLLER, AUTOPILOT_INVALID, ACTIVE
        if (self._vehicle is not None and link_ok and self._acks < len(STREAMED_MSG_IDS)
                and self._request_tries < _REQUEST_TRIES and now - self._last_request_s >= _REQUEST_RETRY_S):
            self._request_streams(mav, now)

    def _request_streams(self, mav, now: float) -> None:
        sysid, compid = self._vehicle
        interval_us = int(1e6 / self._rate_hz)
        for msg_id in STREAMED_MSG_IDS:
            self._send(mav, "command_long_send", sysid, compid, CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval_us, 0, 0, 0, 0, 0)
        for stream_id in DATA_STREAM_IDS:
            self._send(mav, "request_data_stream_send", sysid, compid, stream_id, max(1, round(self._rate_hz)), 1)
        self._request_tries += 1
        self._last_request_s = now
        self._counts["stream_requests"] += 1

    def _send(self, mav, method: str, *args) -> None:
        try:
            getattr(mav.mav, method)(*args)
        except (OSError, ValueError) as exc:
            self._counts["send_errors"] += 1
            log.debug("sending %s on %s failed: %s", method, self.conn, exc)

    def _link_ok(self, now: float) -> bool:
        return self._last_heartbeat_s is not None and now - self._last_heartbeat_s <= self._link_timeout_s

    def _handle(self, mav, msg, now: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._counts["rejected"] += 1
            return
        self._counts["messages"] += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mtype == "HEARTBEAT":
            if not mav.probably_vehicle_heartbeat(msg) or self._pinned_sysid not in (None, src[0]):
                self._counts["ignored"] += 1
                return
            if self._vehicle is None:
                self._vehicle = src
                self._last_own_heartbeat_s = -math.inf  # introduce ourselves to it at once
                log.info("MAVLink vehicle: system %d component %d (type %d, autopilot %d)", src[0], src[1], msg.type, msg.autopilot)
            if src != self._vehicle:
                self._counts["ignored"] += 1
                return
            self._last_heartbeat_s = now
            return
        if src != self._vehicle:
            self._counts["ignored"] += 1
            return
        if mtype == "GLOBAL_POSITION_INT":
            lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                self._counts["rejected"] += 1
                return
            fix, sats = self._gps_fix(now, msg.lat, msg.lon)
            with self._lock:
                self._positions.append((now, lat, lon, msg.relative_alt * 1e-3, msg.vx * 1e-2, msg.vy * 1e-2, fix, sats))
        elif mtype == "ATTITUDE":
            vals = (math.degrees(msg.roll), math.degrees(msg.pitch), math.degrees(msg.yaw))
            if not all(math.isfinite(v) for v in vals):
                self._counts["rejected"] += 1
                return
            with self._lock:
                self._attitudes.append((now, _wrap180(vals[0]), _wrap180(vals[1]), vals[2] % 360.0))
        elif mtype == "SYS_STATUS":  # battery_remaining: percent, -1 when the vehicle does not know
            if 0 <= msg.battery_remaining <= 100:
                self._battery = (now, int(msg.battery_remaining))
        elif mtype == "GPS_RAW_INT":
            sats = msg.satellites_visible if msg.satellites_visible != 255 else 0
            self._gps = (now, msg.fix_type, sats)
        elif mtype == "COMMAND_ACK" and msg.command == CMD_SET_MESSAGE_INTERVAL:
            if msg.result == 0:  # MAV_RESULT_ACCEPTED (the ack does not say for which message)
                self._acks += 1
            else:
                log.info("vehicle refused SET_MESSAGE_INTERVAL (result %d); relying on REQUEST_DATA_STREAM", msg.result)
                self._acks = len(STREAMED_MSG_IDS)

    def _gps_fix(self, now: float, lat_e7: int, lon_e7: int) -> tuple[bool, int]:
        """Fix state for a position sample: a 3D fix in a recent GPS_RAW_INT and a non-zero position.

        Without any GPS_RAW_INT from this vehicle the non-zero position alone counts as a fix.
        """
        if lat_e7 == 0 and lon_e7 == 0:
            return False, self._gps[2] if self._gps else 0
        if self._gps is None:
            return True, 0
        stamp, fix_type, sats = self._gps
        return fix_type >= 3 and now - stamp <= self._link_timeout_s, sats

    # -- queries -----------------------------------------------------------------------------
    def pose_at(self, stamp_s: float) -> VehiclePose | None:
        """The vehicle's pose at stamp_s (same clock as ``clock``), or None (see module docstring)."""
        with self._lock:
            pos = self._positions.bracket(stamp_s, self._max_gap_s, self._max_extrapolate_s)
            att = self._attitudes.bracket(stamp_s, self._max_gap_s, self._max_extrapolate_s)
        if pos is None or att is None:
            return None
        a, b, w = pos
        if a is b:  # past the newest sample: dead-reckon with its velocity, unless the link is lost
            if stamp_s > a[0] and not self._link_ok(self._clock()):
                return None
            dt = stamp_s - a[0]
            lat = a[1] + math.degrees(a[4] * dt / _EARTH_RADIUS_M)
            lon = a[2] + math.degrees(a[5] * dt / (_EARTH_RADIUS_M * max(1e-6, math.cos(math.radians(a[1])))))
            position = (lat, lon, a[3], a[6], a[7])
        else:
            position = (a[1] + w * (b[1] - a[1]), a[2] + w * _wrap180(b[2] - a[2]), a[3] + w * (b[3] - a[3]),
                        a[6] and b[6], (a if w < 0.5 else b)[7])
        return _make_pose(stamp_s, position, att)

    def pose_near(self, stamp_s: float, tolerance_s: float) -> VehiclePose | None:
        """``pose_at(stamp_s)``, else the nearest position and attitude samples if both lie within
        ``tolerance_s`` of stamp_s (a sparse log's GPS at a few Hz), else None: never a pose
        from anywhere but MAVLink."""
        pose = self.pose_at(stamp_s)
        if pose is not None or not tolerance_s > 0:
            return pose
        with self._lock:
            pos = _nearest(self._positions.items, stamp_s, tolerance_s)
            att = _nearest(self._attitudes.items, stamp_s, tolerance_s)
        if pos is None or att is None:
            return None
        return _make_pose(pos[0], (pos[1], pos[2], pos[3], pos[6], pos[7]), (att, att, 0.0))

    def latest(self) -> VehiclePose | None:
        """The pose at the newest position sample (None before the first one)."""
        with self._lock:
            newest = self._positions.items[-1][0] if self._positions.items else None
        return None if newest is None else self.pose_at(newest)

    def history(self) -> list[VehiclePose]:
        """One pose per position sample still in the ring, oldest first: the sample's own position
        and fix, the attitude interpolated to its stamp (samples without attitude are left out)."""
        with self._lock:
            samples = list(self._positions.items)
            atts = [self._attitudes.bracket(p[0], self._max_gap_s, self._max_extrapolate_s) for p in samples]
        return [_make_pose(p[0], (p[1], p[2], p[3], p[6], p[7]), att) for p, att in zip(samples, atts) if att is not None]

    def status(self) -> dict:
        """link_ok, gps_fix, satellites, msgs_per_s, messages, rejected, ignored, link_losses,
        vehicle_sysid, streams_acked, stream_requests, last_heartbeat_age_s, local_port, eof, battery_pct
        (percent from the last SYS_STATUS within BATTERY_FRESH_S, else None)."""
        now = self._clock()
        with self._lock:
            snaps = list(self._rate_snaps)
            newest = self._positions.items[-1] if self._positions.items else None
        total = self._counts["messages"]
        past = [s for s in snaps if now - s[0] >= 0.5]
        base = past[-1] if past else (snaps[0] if snaps else (now, total))
        rate = (total - base[1]) / (now - base[0]) if now - base[0] > 1e-6 else 0.0
        port = None
        sock = getattr(self._mav, "port", None)
        if hasattr(sock, "getsockname"):
            try:
                port = sock.getsockname()[1]
            except OSError:
                port = None
        return {
            "link_ok": self._link_ok(now),
            "gps_fix": bool(newest[6]) if newest else False,
            "battery_pct": self._battery[1] if self._battery and now - self._battery[0] <= BATTERY_FRESH_S else None,
            "satellites": self._gps[2] if self._gps else 0,
            "msgs_per_s": rate,
            "messages": total,
            "rejected": self._counts["rejected"],
            "ignored": self._counts["ignored"],
            "link_losses": self._counts["link_losses"],
            "vehicle_sysid": self._vehicle[0] if self._vehicle else None,
            "streams_acked": self._acks >= len(STREAMED_MSG_IDS),
            "stream_requests": self._counts["stream_requests"],
            "last_heartbeat_age_s": None if self._last_heartbeat_s is None else now - self._last_heartbeat_s,
            "local_port": port,
            "eof": self._eof,
        }
