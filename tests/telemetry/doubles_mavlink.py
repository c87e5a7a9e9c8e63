"""Test doubles for telemetry tests: a settable clock, a vehicle on a UDP socket, waiting helpers."""

from __future__ import annotations

import socket
import threading
import time

from pymavlink import mavutil

TLOG = "/work/shared/data/mavlink/cmac-copter-flight.tlog"


class FakeClock:
    """A clock the test moves by hand (thread-safe)."""

    def __init__(self, t: float = 1000.0) -> None:
        self._t = t
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            return self._t

    def set(self, t: float) -> None:
        with self._lock:
            self._t = t


def wait_for(cond, timeout_s: float = 5.0, what: str = "condition"):
    """Poll cond() until it is truthy or the deadline passes (then AssertionError)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.002)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def processed(tel) -> int:
    s = tel.status()
    return s["messages"] + s["rejected"]


class VehicleSocket:
    """Sends hand-made MAVLink packets to a Telemetry's udpin port and reads what it sends back."""

    def __init__(self, port: int) -> None:
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self._encoders: dict[tuple[int, int], object] = {}
        self._parser = mavutil.mavlink.MAVLink(None)
        self._parser.robust_parsing = True

    def encoder(self, sysid: int, compid: int):
        key = (sysid, compid)
        if key not in self._encoders:
            self._encoders[key] = mavutil.mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        return self._encoders[key]

    def packet(self, name: str, *args, sysid: int = 1, compid: int = 1) -> bytes:
        mav = self.encoder(sysid, compid)
        return getattr(mav, f"{name}_encode")(*args).pack(mav)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def send(self, name: str, *args, sysid: int = 1, compid: int = 1) -> None:
        self.send_raw(self.packet(name, *args, sysid=sysid, compid=compid))

    def heartbeat(self, sysid: int = 1, compid: int = 1, mav_type: int = 2, autopilot: int = 3) -> None:
        self.send("heartbeat", mav_type, autopilot, 81, 0, 4, 3, sysid=sysid, compid=compid)

    def position(self, lat_deg: float, lon_deg: float, alt_m: float, v_n: float = 0.0, v_e: float = 0.0, sysid: int = 1) -> None:
        self.send("global_position_int", 0, round(lat_deg * 1e7), round(lon_deg * 1e7), round((alt_m + 500) * 1000),
                  round(alt_m * 1000), round(v_n * 100), round(v_e * 100), 0, 0, sysid=sysid)

    def attitude(self, roll_rad: float, pitch_rad: float, yaw_rad: float, sysid: int = 1) -> None:
        self.send("attitude", 0, roll_rad, pitch_rad, yaw_rad, 0.0, 0.0, 0.0, sysid=sysid)

    def gps(self, fix_type: int, sats: int = 10, sysid: int = 1) -> None:
        self.send("gps_raw_int", 0, fix_type, 0, 0, 0, 100, 100, 0, 0, sats, sysid=sysid)

    def received(self, duration_s: float = 0.3) -> list:
        """Messages Telemetry sent to us within duration_s."""
        out, deadline = [], time.monotonic() + duration_s
        while time.monotonic() < deadline:
            try:
                data, _ = self.sock.recvfrom(4096)
            except TimeoutError:
                continue
            msgs = self._parser.parse_buffer(data) or []
            out.extend(m for m in msgs if m.get_type() != "BAD_DATA")
        return out

    def close(self) -> None:
        self.sock.close()
