"""Geolocation additions of common/geo.py: hand-computed cases, round trips, mount conventions."""

import json
import math

import numpy as np
import pytest
from geographiclib.geodesic import Geodesic

from common.errors import GeoError
from common.geo import (
    CameraMount,
    CameraPose,
    Intrinsics,
    VehiclePose,
    camera_axes,
    camera_pose_from_vehicle,
    camera_rotation,
    en_to_latlon,
    feet_pixels,
    geolocate_pixels,
    ground_points,
    ground_to_pixel,
    intrinsics_to_pose_pixels,
    latlon_to_en,
    load_intrinsics,
    pixel_to_ground,
    pose_angles_from_axes,
    vehicle_attitude_for_camera,
)

W, H = 960, 544
LAT0, LON0 = -35.3632, 149.1652


def inverse(lat, lon):
    g = Geodesic.WGS84.Inverse(LAT0, LON0, float(lat), float(lon))
    return g["s12"], g["azi1"] % 360.0


def vehicle(roll=0.0, pitch=0.0, yaw=0.0, alt=100.0):
    return VehiclePose(0.0, LAT0, LON0, alt, roll, pitch, yaw, True, 10)


# (what, pose, pixel, expected distance m, expected azimuth deg)
HAND_CASES = [
    ("nadir, right edge: 100 tan 30", CameraPose(0, 0, 100, 0, 90, 60, W, H), (W, H / 2), 100 * math.tan(math.radians(30)), 90.0),
    ("nadir, left edge", CameraPose(0, 0, 100, 0, 90, 60, W, H), (0, H / 2), 57.735, 270.0),
    ("nadir, heading 90, right edge points south", CameraPose(0, 0, 100, 90, 90, 60, W, H), (W, H / 2), 57.735, 180.0),
    ("45 deg pitch, centre: 100 m ahead (north)", CameraPose(0, 0, 100, 0, 45, 60, W, H), (W / 2, H / 2), 100.0, 0.0),
    ("45 deg pitch, heading 90: 100 m east", CameraPose(0, 0, 100, 90, 45, 60, W, H), (W / 2, H / 2), 100.0, 90.0),
    ("30 deg pitch, heading 225", CameraPose(0, 0, 10, 225, 30, 60, W, H), (W / 2, H / 2), 10 / math.tan(math.radians(30)), 225.0),
]


@pytest.mark.parametrize("what,pose,uv,dist_m,azi_deg", HAND_CASES, ids=[c[0] for c in HAND_CASES])
def test_hand_computed_ground_positions(what, pose, uv, dist_m, azi_deg):
    lat, lon, err = geolocate_pixels(pose, LAT0, LON0, np.array([uv]))
    s12, azi1 = inverse(lat[0], lon[0])
    assert s12 == pytest.approx(dist_m, abs=2e-3)
    assert (azi1 - azi_deg + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-4)
    assert np.isfinite(err[0]) and err[0] > 0


def test_empty_input_gives_empty_outputs():
    lat, lon, err = geolocate_pixels(CameraPose(0, 0, 30, 0, 60, 60, W, H), LAT0, LON0, np.zeros((0, 2)))
    assert lat.shape == lon.shape == err.shape == (0,)


def test_rays_above_horizon_are_nan_not_an_exception():
    pose = CameraPose(0, 0, 30, 0, 10, 60, W, H)  # 10 deg down: the top of the image sees sky
    uv = np.array([[W / 2, 0], [W / 2, H], [np.nan, 5.0], [W / 2, H / 2 - pose.focal_px * math.tan(math.radians(10))]])
    lat, lon, err = geolocate_pixels(pose, LAT0, LON0, uv)
    assert np.isnan(lat[0]) and np.isnan(lon[0]) and np.isnan(err[0])
    assert np.isfinite(lat[1]) and np.isfinite(err[1])
    assert np.isnan(lat[2])
    assert np.isnan(lat[3])  # exactly on the horizon
    with pytest.raises(GeoError):  # the strict one keeps raising
        pixel_to_ground(pose, uv[:1])


def test_max_range_cuts_grazing_rays():
    pose = CameraPose(0, 0, 30, 0, 10, 60, W, H)
    lat, _, _ = geolocate_pixels(pose, LAT0, LON0, np.array([[W / 2, H / 2]]), max_range_m=100.0)  # 170 m away
    assert np.isnan(lat[0])


@pytest.mark.parametrize("alt", [0.0, -5.0, float("nan")])
def test_altitude_must_be_above_ground(alt):
    with pytest.raises(GeoError, match="altitude"):
        geolocate_pixels(CameraPose(0, 0, alt, 0, 90, 60, W, H), LAT0, LON0, np.array([[1.0, 1.0]]))


def test_round_trip_ground_to_pixel_to_ground_and_latlon():
    rng = np.random.default_rng(3)
    for _ in range(25):
        pose = CameraPose(*rng.uniform([-50, -50, 10, 0, 40], [50, 50, 45, 360, 90]), 60.0, W, H, rng.uniform(-10, 10))
        en = np.array([pose.east_m, pose.north_m]) + rng.uniform(-20, 20, (8, 2))
        uv, depth = ground_to_pixel(pose, en)
        keep = depth > 0
        back = pixel_to_ground(pose, uv[keep])
        np.testing.assert_allclose(back, en[keep], atol=1e-6)
        np.testing.assert_allclose(ground_points(pose, uv[keep]), en[keep], atol=1e-6)
        lat, lon, _ = geolocate_pixels(pose, LAT0, LON0, uv[keep])
        np.testing.assert_allclose(latlon_to_en(LAT0, LON0, lat, lon), en[keep], atol=1e-6)


def test_en_latlon_round_trip_and_nan_rows():
    en = np.array([[0.0, 0.0], [1000.0, -250.0], [np.nan, 1.0]])
    lat, lon = en_to_latlon(LAT0, LON0, en)
    assert lat[0] == pytest.approx(LAT0) and lon[0] == pytest.approx(LON0)
    assert np.isnan(lat[2])
    back = latlon_to_en(LAT0, LON0, lat, lon)
    np.testing.assert_allclose(back[:2], en[:2], atol=1e-6)
    assert np.isnan(back[2]).all()
    assert latlon_to_en(LAT0, LON0, [], []).shape == (0, 2)


def test_error_grows_with_obliqueness_and_with_sigmas():
    errs = [geolocate_pixels(CameraPose(0, 0, 30, 0, p, 60, W, H), LAT0, LON0, np.array([[W / 2, H / 2]]))[2][0]
            for p in (90, 75, 60, 45, 30, 15)]
    assert all(b > a for a, b in zip(errs, errs[1:])), errs
    # nadir, centre: only the tilt terms count, alt * tan(sigma) each along and across the track
    nadir = CameraPose(0, 0, 100, 0, 90, 60, W, H)
    e = geolocate_pixels(nadir, LAT0, LON0, np.array([[W / 2, H / 2]]), alt_sigma_m=1.0, att_sigma_deg=1.0)[2][0]
    assert e == pytest.approx(math.sqrt(2) * 100 * math.radians(1.0), rel=1e-3)
    # the right edge at nadir also moves with altitude: 0.577 m per metre, and with heading
    e_alt = geolocate_pixels(nadir, LAT0, LON0, np.array([[W, H / 2]]), alt_sigma_m=2.0, att_sigma_deg=0.0)[2][0]
    assert e_alt == pytest.approx(2.0 * math.tan(math.radians(30)), rel=1e-4)
    e_gps = geolocate_pixels(nadir, LAT0, LON0, np.array([[W / 2, H / 2]]), alt_sigma_m=0, att_sigma_deg=0, pos_sigma_m=3.0)[2][0]
    assert e_gps == pytest.approx(3.0)
    e_hdg = geolocate_pixels(nadir, LAT0, LON0, np.array([[W, H / 2]]), alt_sigma_m=0, att_sigma_deg=0, heading_sigma_deg=2.0)[2][0]
    assert e_hdg == pytest.approx(57.735 * math.radians(2.0), rel=1e-3)


def test_error_is_inf_or_huge_when_perturbation_reaches_horizon():
    pose = CameraPose(0, 0, 30, 0, 10, 60, W, H)
    v = H / 2 - pose.focal_px * math.tan(math.radians(9.995))  # 0.005 deg below the horizon
    lat, _, err = geolocate_pixels(pose, LAT0, LON0, np.array([[W / 2, v]]))
    assert np.isfinite(lat[0])
    assert err[0] == np.inf or err[0] > 1e4


def test_feet_pixels():
    assert feet_pixels(np.array([[10, 20, 30, 60], [0, 0, 1, 1]])).tolist() == [[20, 60], [0.5, 1]]
    assert feet_pixels(np.zeros((0, 4))).shape == (0, 2)


# -- vehicle attitude + mount -> CameraPose ----------------------------------------------------

# (what, vehicle, mount, expected heading, pitch, roll)
MOUNT_CASES = [
    ("level, nadir gimbal", vehicle(), CameraMount(pitch_deg=90), 0.0, 90.0, 0.0),
    ("gimbal cancels roll and pitch", vehicle(roll=20, pitch=-15, yaw=30), CameraMount(pitch_deg=45), 30.0, 45.0, 0.0),
    ("gimbal yaw offset", vehicle(yaw=350), CameraMount(pitch_deg=60, yaw_offset_deg=20), 10.0, 60.0, 0.0),
    ("fixed mount: nose up raises the camera", vehicle(pitch=10, yaw=90), CameraMount(pitch_deg=45, stabilised=False), 90.0, 35.0, 0.0),
    ("fixed mount: nose down lowers it", vehicle(pitch=-10), CameraMount(pitch_deg=45, stabilised=False), 0.0, 55.0, 0.0),
    ("fixed forward camera, vehicle roll = image roll", vehicle(roll=12), CameraMount(pitch_deg=0, stabilised=False), 0.0, 0.0, 12.0),
    ("fixed camera, mount roll", vehicle(), CameraMount(pitch_deg=30, roll_deg=-5, stabilised=False), 0.0, 30.0, -5.0),
]


@pytest.mark.parametrize("what,veh,mount,heading,pitch,roll", MOUNT_CASES, ids=[c[0] for c in MOUNT_CASES])
def test_camera_pose_from_vehicle_cases(what, veh, mount, heading, pitch, roll):
    pose = camera_pose_from_vehicle(veh, mount, W, H)
    assert (pose.east_m, pose.north_m, pose.alt_m, pose.width, pose.height) == (0.0, 0.0, veh.alt_agl_m, W, H)
    assert (pose.heading_deg - heading + 180) % 360 - 180 == pytest.approx(0, abs=1e-9)
    assert pose.pitch_deg == pytest.approx(pitch, abs=1e-9)
    assert pose.roll_deg == pytest.approx(roll, abs=1e-9)


def test_fixed_nadir_camera_with_vehicle_roll_looks_sideways():
    # a nadir camera on a vehicle rolled 10 deg right (right wing down) looks 10 deg to the left
    pose = camera_pose_from_vehicle(vehicle(roll=10, alt=50), CameraMount(pitch_deg=90, stabilised=False), W, H)
    en = pixel_to_ground(pose, np.array([[W / 2, H / 2]]))[0]
    assert en[0] == pytest.approx(-50 * math.tan(math.radians(10)), abs=1e-9)
    assert en[1] == pytest.approx(0.0, abs=1e-9)


def test_camera_pose_axes_match_rotation_for_random_attitudes():
    rng = np.random.default_rng(7)
    for stabilised in (True, False):
        for _ in range(100):
            veh = vehicle(*rng.uniform([-45, -45, 0], [45, 45, 360]), alt=30)
            mount = CameraMount(pitch_deg=rng.uniform(0, 120), yaw_offset_deg=rng.uniform(-180, 180),
                                roll_deg=rng.uniform(-30, 30), stabilised=stabilised)
            r = camera_rotation(veh, mount)  # NED columns: optical axis, image right, image down
            fwd, right, up = camera_axes(camera_pose_from_vehicle(veh, mount, W, H))
            np.testing.assert_allclose(fwd, [r[1, 0], r[0, 0], -r[2, 0]], atol=1e-9)
            np.testing.assert_allclose(right, [r[1, 1], r[0, 1], -r[2, 1]], atol=1e-9)
            np.testing.assert_allclose(up, [-r[1, 2], -r[0, 2], r[2, 2]], atol=1e-9)


def test_vehicle_attitude_for_camera_reproduces_the_pose():
    rng = np.random.default_rng(11)
    mount = CameraMount(pitch_deg=60, hfov_deg=70, stabilised=False)
    for _ in range(50):
        pose = CameraPose(0, 0, 25, rng.uniform(0, 360), rng.uniform(45, 90), 70, W, H, rng.uniform(-5, 5))
        roll, pitch, yaw = vehicle_attitude_for_camera(pose, mount)
        back = camera_pose_from_vehicle(vehicle(roll, pitch, yaw, alt=25), mount, W, H)
        for a, b in zip(camera_axes(back), camera_axes(pose)):
            np.testing.assert_allclose(a, b, atol=1e-9)
    gimbal = CameraMount(pitch_deg=60)
    assert vehicle_attitude_for_camera(CameraPose(0, 0, 25, 123, 60, 60, W, H), gimbal)[2] == pytest.approx(123)
    with pytest.raises(GeoError, match="stabilised"):
        vehicle_attitude_for_camera(CameraPose(0, 0, 25, 123, 70, 60, W, H), gimbal)


def test_pose_angles_at_nadir_follow_image_up():
    pose = CameraPose(0, 0, 10, 200, 90, 60, W, H)
    h, p, r = pose_angles_from_axes(*camera_axes(pose))
    assert (h, p, r) == (pytest.approx(200), pytest.approx(90), 0.0)


# -- calibrated intrinsics ----------------------------------------------------------------------

def test_intrinsics_map_to_the_same_rays(tmp_path):
    k = Intrinsics(fx=800.0, fy=820.0, cx=470.0, cy=280.0, width=W, height=H)
    mount = CameraMount(pitch_deg=70, intrinsics=k)
    pose = camera_pose_from_vehicle(vehicle(alt=40), mount, W, H)
    assert pose.hfov_deg == pytest.approx(k.hfov_deg) and pose.focal_px == pytest.approx(800.0)
    # a pixel at the principal point looks along the optical axis
    lat, lon, _ = geolocate_pixels(pose, LAT0, LON0, np.array([[470.0, 280.0]]), intrinsics=k)
    s12, _ = inverse(lat[0], lon[0])
    assert s12 == pytest.approx(40 / math.tan(math.radians(70)), abs=1e-3)
    # fy != fx: 82 px below the principal point is 0.1 rad down in the camera
    uv = intrinsics_to_pose_pixels(k, pose, np.array([[470.0, 280.0 + 82.0]]))
    assert uv[0, 1] - H / 2 == pytest.approx(0.1 * pose.focal_px)
    # a frame at half size sees the same
    half = camera_pose_from_vehicle(vehicle(alt=40), mount, W // 2, H // 2)
    lat2, lon2, _ = geolocate_pixels(half, LAT0, LON0, np.array([[235.0, 140.0]]), intrinsics=k)
    assert (lat2[0], lon2[0]) == (pytest.approx(lat[0], abs=1e-9), pytest.approx(lon[0], abs=1e-9))
    # files: plain and OpenCV style; bad ones raise GeoError
    plain = tmp_path / "cam.json"
    plain.write_text(json.dumps({"fx": 800, "fy": 820, "cx": 470, "cy": 280, "width": W, "height": H}))
    assert load_intrinsics(plain) == k
    cv = tmp_path / "cv.json"
    cv.write_text(json.dumps({"camera_matrix": [[800, 0, 470], [0, 820, 280], [0, 0, 1]], "image_width": W, "image_height": H}))
    assert load_intrinsics(cv) == k
    for bad in ("{}", "not json", json.dumps({"fx": -1, "fy": 1, "cx": 0, "cy": 0, "width": 1, "height": 1})):
        (tmp_path / "bad.json").write_text(bad)
        with pytest.raises(GeoError):
            load_intrinsics(tmp_path / "bad.json")
    with pytest.raises(GeoError):
        load_intrinsics(tmp_path / "missing.json")


# (what, perturbation, pose, expected ground point of the centre pixel east, north)
PERTURB_CASES = [
    ("none", {}, CameraPose(0, 0, 100, 0, 90, 60, W, H), (0.0, 0.0)),
    ("pitch +5 at 45: nearer", {"d_pitch_deg": 5}, CameraPose(0, 0, 100, 0, 45, 60, W, H), (0.0, 100 / math.tan(math.radians(50)))),
    ("heading +90 at 45: east", {"d_heading_deg": 90}, CameraPose(0, 0, 100, 0, 45, 60, W, H), (100.0, 0.0)),
    ("roll +5 at nadir: left", {"d_roll_deg": 5}, CameraPose(0, 0, 100, 0, 90, 60, W, H), (-100 * math.tan(math.radians(5)), 0.0)),
    ("alt and shift", {"d_alt_m": 100, "d_east_m": 3, "d_north_m": -4}, CameraPose(0, 0, 100, 0, 45, 60, W, H), (3.0, 196.0)),
]


@pytest.mark.parametrize("what,kw,pose,expected", PERTURB_CASES, ids=[c[0] for c in PERTURB_CASES])
def test_perturbed_pose(what, kw, pose, expected):
    from common.geo import perturbed_pose

    got = pixel_to_ground(perturbed_pose(pose, **kw), np.array([[W / 2, H / 2]]))[0]
    np.testing.assert_allclose(got, expected, atol=1e-6)
