"""The simulated flight controller: paths, scene adapter, MAVLink behaviour, and sim -> Telemetry."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink import mavutil

from common.geo import CameraPose, VehiclePose, camera_pose_from_vehicle, geolocate_pixels, latlon_to_en
from drone_agent.sim_fc import SimFlightController, circle_path, lawnmower_path, scene_flight
from drone_agent.telemetry import Telemetry
from tests.telemetry.doubles_mavlink import wait_for

LAT0, LON0 = -35.3632, 149.1652
W, H = 960, 544
PIXELS = np.array([[0.0, H], [W / 2, H / 2], [W, H], [100.0, 400.0], [W / 2, H * 0.9]])


def en_of(lat, lon):
    return latlon_to_en(LAT0, LON0, [lat], [lon])[0]


# (path, t_s, expected east, north, yaw)
PATH_CASES = [
    ("circle start", circle_path(LAT0, LON0, 30, radius_m=40, speed_mps=5), 0.0, 0.0, 40.0, 90.0),
    ("circle quarter", circle_path(LAT0, LON0, 30, radius_m=40, speed_mps=5), 40 * math.pi / 2 / 5, 40.0, 0.0, 180.0),
    ("lawnmower start", lawnmower_path(LAT0, LON0, 30, width_m=100, spacing_m=20, legs=4, speed_mps=5), 0.0, 0.0, 0.0, 0.0),
    ("lawnmower end of leg 1", lawnmower_path(LAT0, LON0, 30, width_m=100, spacing_m=20, legs=4, speed_mps=5), 19.9, 0.0, 99.5, 0.0),
    ("lawnmower on the step", lawnmower_path(LAT0, LON0, 30, width_m=100, spacing_m=20, legs=4, speed_mps=5), 22.0, 10.0, 100.0, 90.0),
    ("lawnmower leg 2 southwards", lawnmower_path(LAT0, LON0, 30, width_m=100, spacing_m=20, legs=4, speed_mps=5), 34.0, 20.0, 50.0, 180.0),
]


@pytest.mark.parametrize("what,path,t,east,north,yaw", PATH_CASES, ids=[c[0] for c in PATH_CASES])
def test_paths(what, path, t, east, north, yaw):
    lat, lon, alt, roll, pitch, heading = path(t)
    np.testing.assert_allclose(en_of(lat, lon), [east, north], atol=1e-6)
    assert alt == 30 and pitch == 0.0
    assert (heading - yaw + 180) % 360 - 180 == pytest.approx(0, abs=1e-6)


def test_lawnmower_is_a_closed_loop():
    path = lawnmower_path(LAT0, LON0, 30, width_m=100, spacing_m=20, legs=4, speed_mps=5)
    total = (4 * 100 + 3 * 20 + 60) / 5  # legs, steps, straight back home from (60, 0)
    np.testing.assert_allclose(en_of(*path(total)[:2]), [0, 0], atol=1e-6)


def scene_camera(t_s: float) -> CameraPose:
    """A test double of SceneStream.camera_pose: moving, turning, pitch and roll drifting."""
    return CameraPose(east_m=20 + 3 * t_s, north_m=-10 + 1.5 * t_s, alt_m=25 + 0.5 * math.sin(t_s),
                      heading_deg=(300 + 7 * t_s) % 360, pitch_deg=60 + 10 * math.sin(0.3 * t_s),
                      hfov_deg=70.0, width=W, height=H, roll_deg=2 * math.sin(t_s))


def test_scene_flight_reproduces_the_scene_camera_exactly():
    path, mount = scene_flight(scene_camera, LAT0, LON0)
    assert not mount.stabilised and mount.pitch_deg == pytest.approx(60) and mount.hfov_deg == 70
    for t in np.linspace(0, 20, 9):
        lat, lon, alt, roll, pitch, yaw = path(t)
        veh = VehiclePose(t, lat, lon, alt, roll, pitch, yaw, True, 10)
        pose = camera_pose_from_vehicle(veh, mount, W, H)
        got = geolocate_pixels(pose, lat, lon, PIXELS)
        want = geolocate_pixels(scene_camera(t), LAT0, LON0, PIXELS)
        got_en = latlon_to_en(LAT0, LON0, got[0], got[1])
        want_en = latlon_to_en(LAT0, LON0, want[0], want[1])
        np.testing.assert_allclose(got_en, want_en, atol=1e-3)  # geodesics from two origins vs one plane: < 0.1 mm


def test_sim_to_telemetry_no_fix_start_rates_link_drop():
    tel = Telemetry("udpin:127.0.0.1:0", link_timeout_s=0.4, rate_hz=5.0)
    tel.start()
    port = tel.status()["local_port"]
    sim = SimFlightController(f"udpout:127.0.0.1:{port}", circle_path(LAT0, LON0, 30, radius_m=40), rate_hz=20,
                              heartbeat_hz=10, no_fix_s=0.4, link_drops=((1.2, 0.8),))
    sim.start()
    try:
        first = wait_for(tel.latest, 3, "first pose")
        assert not first.gps_fix and (first.lat_deg, first.lon_deg) == (0.0, 0.0)
        wait_for(lambda: tel.latest().gps_fix, 3, "GPS fix")
        wait_for(lambda: tel.status()["streams_acked"], 3, "stream acks")
        wait_for(lambda: tel.status()["battery_pct"] == 100, 3, "the battery from SYS_STATUS")  # drains 1 %/min
        assert sim.requested_intervals_us == {33: 200000, 30: 200000, 24: 200000}
        wait_for(lambda: tel.status()["link_losses"] == 1, 4, "link drop")
        assert tel.pose_at(time.time()) is None        # the drop: nothing recent to say
        stamps = [p.stamp_s for p in tel.history()]
        dt = np.median(np.diff(stamps[-5:]))            # the last positions before the drop
        assert 0.15 < dt < 0.3, dt                      # asked for 5 Hz of a 20 Hz capable sim
        wait_for(lambda: tel.status()["link_ok"], 3, "link back")
        wait_for(lambda: tel.pose_at(time.time() - 0.05) is not None, 3, "poses again")
        for p in tel.history():
            if p.gps_fix:
                assert np.hypot(*en_of(p.lat_deg, p.lon_deg)) == pytest.approx(40.0, abs=0.05)
                assert p.alt_agl_m == pytest.approx(30.0, abs=1e-3)
                assert p.roll_deg == pytest.approx(math.degrees(math.atan(25 / (9.80665 * 40))), abs=1e-4)
    finally:
        sim.stop()
        tel.close()
    assert not sim.running


def test_scene_flight_through_mavlink_keeps_ground_points_within_centimetres():
    still = CameraPose(12.0, -7.0, 30.0, 123.0, 65.0, 70.0, W, H, 1.5)
    path, mount = scene_flight(lambda t: still, LAT0, LON0)
    with Telemetry("udpin:127.0.0.1:0") as tel:
        with SimFlightController(f"udpout:127.0.0.1:{tel.status()['local_port']}", path, rate_hz=20):
            veh = wait_for(lambda: (p := tel.latest()) is not None and p.gps_fix and p, 3, "pose")
    got = geolocate_pixels(camera_pose_from_vehicle(veh, mount, W, H), veh.lat_deg, veh.lon_deg, PIXELS)
    want = geolocate_pixels(still, LAT0, LON0, PIXELS)
    diff = latlon_to_en(LAT0, LON0, got[0], got[1]) - latlon_to_en(LAT0, LON0, want[0], want[1])
    assert np.abs(diff).max() < 0.05


def test_sim_answers_message_interval_commands():
    client = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255)
    port = client.port.getsockname()[1]
    sim = SimFlightController(f"udpout:127.0.0.1:{port}", rate_hz=20)
    sim.start()
    try:
        def recv(types, duration_s):
            out, deadline = [], time.monotonic() + duration_s
            while time.monotonic() < deadline:
                m = client.recv_match(type=types, blocking=True, timeout=0.05)
                if m is not None:
                    out.append(m)
            return out

        assert recv(["ATTITUDE"], 0.3)
        client.mav.command_long_send(1, 1, 511, 0, 30, -1, 0, 0, 0, 0, 0)      # ATTITUDE off
        client.mav.command_long_send(1, 1, 511, 0, 147, 100000, 0, 0, 0, 0, 0)  # not simulated
        client.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)         # arm: not supported
        acks = wait_for(lambda: [m for m in recv(["COMMAND_ACK"], 0.2)], 3, "acks")
        acks += recv(["COMMAND_ACK"], 0.2)
        assert sorted((a.command, a.result) for a in acks) == [(400, 3), (511, 0), (511, 3)]
        recv(["ATTITUDE"], 0.15)  # drain what was in flight
        assert recv(["ATTITUDE"], 0.3) == [] and recv(["GLOBAL_POSITION_INT"], 0.3)
        client.mav.request_data_stream_send(1, 1, 6, 0, 0)  # POSITION stream off
        recv(["GLOBAL_POSITION_INT"], 0.15)
        assert recv(["GLOBAL_POSITION_INT"], 0.3) == [] and recv(["GPS_RAW_INT"], 0.3)
        assert sim.requested_intervals_us == {30: -1, 147: 100000}
    finally:
        sim.stop()
        client.close()


def test_command_line_flies_and_exits():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    with Telemetry(f"udpin:127.0.0.1:{port}") as tel:
        proc = subprocess.run([sys.executable, "-m", "drone_agent.sim_fc", "--port", str(port), "--duration", "1.0",
                               "--lat", "10.0", "--lon", "20.0", "--alt", "15", "--path", "lawnmower"],
                              capture_output=True, text=True, timeout=30)
        assert proc.returncode == 0, proc.stderr
        pose = tel.latest()
    assert pose is not None and pose.lat_deg == pytest.approx(10.0, abs=0.001) and pose.alt_agl_m == pytest.approx(15.0)
    assert "GLOBAL_POSITION_INT" in proc.stdout
