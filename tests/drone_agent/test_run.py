"""The agent's pure parts (report building, pose choice, rate limit, config) and its loop with
test doubles (no network)."""

from __future__ import annotations

import argparse
import sys
import threading

import cv2
import numpy as np
import pytest

from common.errors import ConfigError
from common.geo import CameraMount, CameraPose, VehiclePose, en_to_latlon, ground_to_pixel, latlon_to_en
from common.report import decode_report, decode_status, encode_report
from common.zenoh_config import ZenohSettings
from drone_agent.config import AgentConfig
from drone_agent.perception.types import Detections
from drone_agent.run import (
    NO_TRACK,
    PoseFix,
    RateLimiter,
    add_arguments,
    build_report,
    config_from_args,
    load_perception_factory,
    resolve_pose,
    run_agent,
)
from drone_agent.sources import Frame, GeoPose
from tests.doubles import FakeNode, FakePerception, FakeTelemetry

ZS = ZenohSettings(connect=("tcp/127.0.0.1:7447",))
ORIGIN = (35.0, 139.0)
WH = (960, 544)


def cfg(**kw) -> AgentConfig:
    base = dict(uav_id="d1", source="synthetic:1", zenoh=ZS)
    base.update(kw)
    return AgentConfig(**base)


def nadir_fix(alt_m: float = 40.0) -> PoseFix:
    cam = CameraPose(0.0, 0.0, alt_m, 0.0, 90.0, 70.0, WH[0], WH[1])
    return PoseFix(cam, *ORIGIN, *ORIGIN, alt_m, 0.0, "static")


def dets_from(boxes, conf=None, track=None, with_actions=True) -> Detections:
    xyxy = np.asarray(boxes, np.float32).reshape(-1, 4)
    n = len(xyxy)
    conf = np.full(n, 0.8, np.float32) if conf is None else np.asarray(conf, np.float32)
    track = None if track is None else np.asarray(track, np.int64)
    pp = sp = None
    if with_actions:
        pp = np.tile(np.eye(5, dtype=np.float32)[1], (n, 1))  # Walking
        sp = np.tile(np.eye(8, dtype=np.float32)[7], (n, 1))  # none
    return Detections(xyxy, conf, track, pp, sp)


# ----------------------------------------------------------------------------- report building


@pytest.mark.parametrize(
    "boxes, fix, expect_people, expect_located",
    [
        ([], None, 0, 0),  # empty
        ([], "nadir", 0, 0),
        ([[100, 100, 120, 150]], None, 1, 0),  # no pose: no positions
        ([[100, 100, 120, 150], [400, 300, 420, 340]], "nadir", 2, 2),
    ],
)
def test_build_report_table(boxes, fix, expect_people, expect_located):
    fix = nadir_fix() if fix == "nadir" else None
    r = build_report("d1", 7, 1700000000.1234, WH, dets_from(boxes), fix)
    assert (r.uav, r.seq, r.stamp_ms, r.frame_wh) == ("d1", 7, 1700000000123, WH)
    assert len(r.people) == expect_people
    assert sum(p.lat_deg is not None for p in r.people) == expect_located
    assert r.gps_fix == (fix is not None)
    assert (r.lat_deg is None) == (fix is None)
    assert decode_report(encode_report(r)) is not None  # valid on the wire


def test_build_report_locates_feet_on_the_ground():
    fix = nadir_fix(50.0)
    feet_en = np.array([[6.0, -4.0], [-10.0, 8.0]])
    uv, _ = ground_to_pixel(fix.camera, feet_en)
    boxes = [[u - 8, v - 30, u + 8, v] for u, v in uv]  # bottom-centre = the feet
    r = build_report("d1", 0, 1.0, WH, dets_from(boxes), fix)
    lat, lon = en_to_latlon(*ORIGIN, feet_en)
    for p, la, lo in zip(r.people, lat, lon):
        got_en = latlon_to_en(*ORIGIN, np.array([p.lat_deg]), np.array([p.lon_deg]))[0]
        want_en = latlon_to_en(*ORIGIN, np.array([la]), np.array([lo]))[0]
        assert np.hypot(*(got_en - want_en)) < 0.5  # box rounded to whole pixels
        assert p.pos_err_m is not None and p.pos_err_m > 0


def test_build_report_fields_and_cap():
    boxes = [[10 * i, 10, 10 * i + 8, 30] for i in range(5)]
    d = dets_from(boxes, conf=[0.1, 0.9, 0.5, 0.7, 0.3], track=[-1, 4, 5, 6, 7])
    r = build_report("d1", 0, 1.0, WH, d, None, max_people=3)
    assert [round(p.conf, 2) for p in r.people] == [0.9, 0.7, 0.5]  # most confident first, capped
    assert [p.track for p in r.people] == [4, 6, 5]
    assert all(p.primary == 1 and p.secondary == 7 for p in r.people)
    unconfirmed = build_report("d1", 0, 1.0, WH, d.select(np.array([0])), None)
    assert unconfirmed.people[0].track == NO_TRACK
    no_actions = build_report("d1", 0, 1.0, WH, dets_from(boxes[:1], with_actions=False), None)
    assert no_actions.people[0].primary is None and no_actions.people[0].secondary is None


def test_build_report_clips_boxes_and_sky_pixels():
    # a forward-looking camera: the top of the frame sees the sky, no ground position there
    cam = CameraPose(0.0, 0.0, 30.0, 0.0, 10.0, 70.0, WH[0], WH[1])
    fix = PoseFix(cam, *ORIGIN, *ORIGIN, 30.0, 0.0, "static")
    d = dets_from([[-5, -20, 20, 10], [400, 500, 420, 600]])
    r = build_report("d1", 0, 1.0, WH, d, fix)
    assert r.people[0].xyxy == (0, 0, 20, 10) and r.people[0].lat_deg is None  # above the horizon
    assert r.people[1].xyxy == (400, 500, 420, 544) and r.people[1].lat_deg is not None


def test_report_budget_16_people():
    boxes = [[50 * i, 100, 50 * i + 20, 160] for i in range(16)]
    r = build_report("uav-0001", 123456, 1.7e9, WH, dets_from(boxes, track=list(range(16))), nadir_fix())
    assert len(encode_report(r)) <= 500


# ----------------------------------------------------------------------------- pose choice


def frame(pose: GeoPose | None = None) -> Frame:
    return Frame(np.zeros((WH[1], WH[0], 3), np.uint8), 100.0, 0, pose)


SCENE = GeoPose(CameraPose(30.0, -40.0, 25.0, 45.0, 60.0, 70.0, WH[0], WH[1]), *ORIGIN)
VEHICLE = VehiclePose(100.0, 35.001, 139.002, 33.0, 0.0, 0.0, 270.0, True, 12)
NO_FIX = VehiclePose(100.0, 0.0, 0.0, 33.0, 0.0, 0.0, 270.0, False, 0)


@pytest.mark.parametrize(
    "telemetry, scene, static, expect",
    [
        (None, None, False, None),  # nothing known
        (None, None, True, "static"),
        (None, SCENE, True, "scene"),
        (FakeTelemetry(None), SCENE, False, None),  # no MAVLink pose: no position, not the scene's
        (FakeTelemetry(NO_FIX), None, True, None),  # MAVLink without GPS fix: not the static one either
        (FakeTelemetry(VEHICLE), SCENE, True, "mavlink"),
    ],
)
def test_resolve_pose_precedence(telemetry, scene, static, expect):
    config = cfg(lat_deg=1.0, lon_deg=2.0, alt_agl_m=20.0) if static else cfg()
    fix = resolve_pose(frame(scene), config, CameraMount(pitch_deg=90.0, hfov_deg=70.0), telemetry)
    assert (fix.source if fix else None) == expect
    if telemetry is not None:
        assert telemetry.asked == [100.0]  # asked at the frame's capture stamp
    if expect == "mavlink":
        assert (fix.lat_deg, fix.lon_deg, fix.alt_m, fix.heading_deg) == (35.001, 139.002, 33.0, 270.0)
        assert fix.camera.alt_m == 33.0 and fix.camera.width == WH[0]
    if expect == "scene":
        want_lat, want_lon = en_to_latlon(*ORIGIN, np.array([[30.0, -40.0]]))
        assert fix.lat_deg == pytest.approx(want_lat[0]) and fix.lon_deg == pytest.approx(want_lon[0])
        assert fix.camera is SCENE.camera and fix.alt_m == 25.0
    if expect == "static":
        assert (fix.lat_deg, fix.lon_deg, fix.alt_m) == (1.0, 2.0, 20.0)


# ----------------------------------------------------------------------------- rate limit


@pytest.mark.parametrize(
    "rate_hz, times, expect_allowed",
    [
        (10.0, [], 0),  # empty
        (10.0, [0.0], 1),
        (5.0, [i * 0.1 for i in range(50)], 25),  # 10 fps in, 5 Hz out: 4.9 s x 5 + 1 initial token
        (5.0, [i * 0.143 for i in range(35)], 25),  # 7 fps in: still 5 Hz (a min-interval rule gives 17)
        (100.0, [i * 0.1 for i in range(10)], 10),  # slower input than the limit: all pass
        (1.0, [0.0, 0.0, 0.0, 0.0], 1),  # same instant: one
    ],
)
def test_rate_limiter(rate_hz, times, expect_allowed):
    limiter = RateLimiter(rate_hz)
    assert sum(limiter.allow(t) for t in times) == expect_allowed


def test_rate_limiter_rejects_bad_rate():
    with pytest.raises(ConfigError):
        RateLimiter(0.0)


# ----------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "overrides, ok",
    [
        ({}, True),
        ({"uav_id": ""}, False),
        ({"uav_id": "D1"}, False),
        ({"uav_id": "a/b"}, False),
        ({"uav_id": "alerts"}, False),
        ({"zenoh": ZenohSettings(connect=())}, False),  # a client needs a router
        ({"zenoh": ZenohSettings(mode="router", listen=("tcp/127.0.0.1:1",))}, False),
        ({"lat_deg": 1.0}, False),  # position all or none
        ({"lat_deg": 91.0, "lon_deg": 0.0, "alt_agl_m": 10.0}, False),
        ({"lat_deg": 1.0, "lon_deg": 2.0, "alt_agl_m": 10.0}, True),
        ({"lat_deg": 1.0, "lon_deg": 2.0, "alt_agl_m": 0.0}, False),
        ({"pitch_deg": 0.0}, False),
        ({"hfov_deg": 180.0}, False),
        ({"max_rate_hz": 0.0}, False),
        ({"max_rate_hz": float("nan")}, False),
        ({"duration_s": -1.0}, False),
        ({"threads": 0}, False),
        ({"min_conf": 0.0}, True),
        ({"min_conf": 1.5}, False),
        ({"min_conf": float("nan")}, False),
        ({"perception_factory": "tests.doubles:FakePerception"}, True),
        ({"perception_factory": "no-colon"}, False),
    ],
)
def test_agent_config_validation(overrides, ok):
    if ok:
        cfg(**overrides)
    else:
        with pytest.raises(ConfigError):
            cfg(**overrides)


def test_config_from_args():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--uav-id", "d7", "--source", "0", "--connect", "tcp/10.0.0.1:7447", "--max-rate", "4",
                              "--lat", "1", "--lon", "2", "--alt-agl", "30", "--pitch", "60", "--duration", "5"])
    c = config_from_args(args)
    assert (c.uav_id, c.source, c.connect, c.max_rate_hz, c.pitch_deg, c.duration_s) == (
        "d7", "0", ("tcp/10.0.0.1:7447",), 4.0, 60.0, 5.0)
    assert not c.float_network and config_from_args(parser.parse_args(["--uav-id", "d7", "--source", "0", "--connect", "tcp/10.0.0.1:7447", "--float"])).float_network
    assert c.zenoh.mode == "client" and not c.zenoh.multicast_scouting
    assert c.static_camera_pose((100, 50)) == CameraPose(0.0, 0.0, 30.0, 0.0, 60.0, 70.0, 100, 50)


def test_flag_defaults_are_the_config_defaults():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    c = config_from_args(parser.parse_args(["--uav-id", "d7", "--source", "0", "--connect", "tcp/10.0.0.1:7447"]))
    assert c == AgentConfig(uav_id="d7", source="0", zenoh=c.zenoh)


def test_perception_factory_is_found_in_the_current_folder(tmp_path, monkeypatch):
    (tmp_path / "cwd_factory_mod_x.py").write_text("def make(weights=None, threads=2):\n    return 'made'\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "cwd_factory_mod_x", raising=False)
    try:
        assert load_perception_factory("cwd_factory_mod_x:make")() == "made"
        assert str(tmp_path) not in sys.path  # on the path for that import only
    finally:
        sys.modules.pop("cwd_factory_mod_x", None)


@pytest.mark.parametrize("spec, ok", [("tests.doubles:FakePerception", True), ("tests.doubles:Nope", False),
                                      ("no_such_module_x:F", False), ("tests.doubles:_BOX_WH", False)])
def test_load_perception_factory(spec, ok):
    if ok:
        assert load_perception_factory(spec) is FakePerception
    else:
        with pytest.raises(ConfigError):
            load_perception_factory(spec)


# ----------------------------------------------------------------------------- the loop


@pytest.mark.parametrize("link_ok, min_conf, people", [(True, 0.3, 3), (False, 0.3, 3), (True, 0.75, 2), (True, 0.95, 0)])
def test_run_agent_on_a_folder_with_doubles(tmp_path, link_ok, min_conf, people):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(12):
        cv2.imwrite(str(folder / f"{i:03d}.png"), np.full((120, 160, 3), i * 10, np.uint8))
    node = FakeNode(link_ok=link_ok)
    config = cfg(source=str(folder), source_fps=40.0, max_rate_hz=20.0, status_period_s=0.1,
                 lat_deg=35.0, lon_deg=139.0, alt_agl_m=30.0, perception_factory="tests.doubles:FakePerception",
                 duration_s=20.0, min_conf=min_conf)
    assert run_agent(config, threading.Event(), node=node) == 0  # ends with the folder
    assert node.opened and node.closed
    if not link_ok:
        assert node.reports == [] and node.dropped_offline > 0 and node.latest is not None
        return
    reports = [decode_report(p) for p in node.reports]
    assert 1 <= len(reports) <= 12
    assert [r.seq for r in reports] == list(range(len(reports)))
    assert all(r.frame_wh == (160, 120) and r.gps_fix and len(r.people) == people for r in reports)
    assert all(p.lat_deg is not None for r in reports for p in r.people)
    assert node.latest == node.reports[-1]
    statuses = [decode_status(p) for p in node.statuses]
    assert statuses and all(s.model_id == "fake-perception" and s.uav == "d1" for s in statuses)


_FACTORY_CALLS: list[dict] = []


def recording_factory(weights=None, **kw):
    """Test double: records how run_agent calls the perception factory, then acts as FakePerception."""
    _FACTORY_CALLS.append(kw)
    return FakePerception(weights)


@pytest.mark.parametrize("float_network, expect", [(False, {"threads": 2}), (True, {"threads": 2, "int8": False})])
def test_run_agent_asks_for_the_float_network_only_when_told(float_network, expect):
    stop = threading.Event()
    stop.set()
    _FACTORY_CALLS.clear()
    config = cfg(source="synthetic:1", perception_factory=f"{__name__}:recording_factory", float_network=float_network)
    assert run_agent(config, stop, node=FakeNode()) == 0
    assert _FACTORY_CALLS == [expect]


def test_run_agent_stops_on_event():
    stop = threading.Event()
    stop.set()
    node = FakeNode()
    assert run_agent(cfg(source="synthetic:1", perception_factory="tests.doubles:FakePerception"), stop, node=node) == 0
    assert node.closed and node.reports == []


@pytest.mark.parametrize(
    "argv, expect_code",
    [
        (["--uav-id", "Bad!", "--source", "synthetic:1", "--connect", "tcp/127.0.0.1:7447"], 2),  # bad uav id
        (["--uav-id", "d1", "--source", "synthetic:1"], 2),  # a client without a router endpoint
        (["--uav-id", "d1", "--source", "/no/such/video.mp4", "--connect", "tcp/127.0.0.1:7447",
          "--perception-factory", "tests.doubles:FakePerception"], 2),  # unknown source
        (["--uav-id", "d1", "--source", "synthetic:1", "--connect", "tcp/127.0.0.1:7447",
          "--perception-factory", "tests.doubles:NoWeightsPerception"], 3),  # no weights
    ],
)
def test_main_exit_codes(argv, expect_code):
    from drone_agent.run import main

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert main(parser.parse_args(argv)) == expect_code
