"""`drone-agent run`: the on-board agent.

    drone-agent run --uav-id ID --source SRC --connect ENDPOINT [--weights W] [--max-rate HZ]
                    [--input-size WxH] [--tiles COLSxROWS [--tile-overlap F]]
                    [--lat DEG --lon DEG --alt-agl M] [--heading DEG --pitch DEG --hfov DEG]
                    [--mavlink CONN --baud B] [--duration S]

Perception runs on the newest frame of the source; each frame that the rate limit lets through
becomes one Report (common/report.py) on ``fleet/<uav>/report``, with every person's ground
position (box bottom-centre through common.geo.geolocate_pixels) when a pose is known. The pose,
with ``--mavlink`` from MAVLink only (``Telemetry.pose_near``: interpolated at the frame's capture
stamp, or the nearest samples within ``--mavlink-tolerance``, with a GPS fix; otherwise the
report has no positions and the status line says how many), without it the synthetic scene's
own camera pose, then the static ``--lat/--lon/--alt-agl`` pose. Reports carry the run's
``boot`` id; those the router does not take wait in the outbox (drone_agent/outbox.py). A Status
goes out every ``--status-period`` seconds (and one summary line to the log). SIGTERM / Ctrl-C
stop it cleanly (exit 0); ``--duration`` bounds the run.

The flags' defaults are AgentConfig's (drone_agent/config.py). Exit codes: 0 done, 1 runtime
failure, 2 bad configuration, 3 weights missing or invalid; an error is one line on stderr.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import math
import os
import secrets
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from types import ModuleType

import numpy as np

from common.cli import (
    EXIT_RUNTIME,
    EXIT_USAGE,
    EXIT_WEIGHTS,
    ensure_file,
    fail,
    finite_float,
    non_negative_float,
    number_in,
    positive_float,
    positive_int,
    set_examples,
    unit_interval,
)
from common.errors import ConfigError, FleetError, GeoError, SourceError, TelemetryError, WeightsError
from common.geo import (
    CameraMount,
    CameraPose,
    camera_pose_from_vehicle,
    en_to_latlon,
    feet_pixels,
    footprint_offsets,
    geolocate_pixels,
)
from common.report import MAX_TRACK, PersonReport, Report, Status, clip_xyxy, encode_report, encode_status
from common.zenoh_config import add_zenoh_arguments, settings_from_args
from drone_agent import inference
from drone_agent.config import AgentConfig, field_defaults
from drone_agent.crops import FrameRing
from drone_agent.perception.types import Detections
from drone_agent.sources import CaptureReader, Frame, FrameSource, make_reader

log = logging.getLogger("drone-agent")

PROG = "drone-agent run"

NO_TRACK = MAX_TRACK  # wire track id of a person the tracker has not confirmed (Detections.track -1)
MAX_REPORT_PEOPLE = 64  # the most confident ones; ~25 bytes each on the wire
FRAME_WAIT_S = 0.2  # the loop wakes at least this often (status, stop, duration)


# --------------------------------------------------------------------------- pure parts


@dataclass(frozen=True, slots=True)
class PoseFix:
    """Where the camera was at a frame's capture: its pose in the local ENU frame of an origin,
    and the drone's own position for the report."""

    camera: CameraPose
    origin_lat_deg: float
    origin_lon_deg: float
    lat_deg: float
    lon_deg: float
    alt_m: float  # above the ground
    heading_deg: float
    source: str  # "mavlink" | "scene" | "static"


def resolve_pose(frame: Frame, config: AgentConfig, mount: CameraMount, telemetry=None) -> PoseFix | None:
    """The pose of a frame. With MAVLink, from MAVLink only: interpolated at the capture stamp,
    or its nearest samples within ``config.mavlink_tolerance_s``, with a GPS fix; else None (no
    positions in the report, rather than another source's). Without: the scene's, then the static one."""
    w, h = frame.frame_wh
    if telemetry is not None:
        near = getattr(telemetry, "pose_near", None)
        vehicle = near(frame.stamp_s, config.mavlink_tolerance_s) if near else telemetry.pose_at(frame.stamp_s)
        if vehicle is not None and vehicle.gps_fix:
            camera = camera_pose_from_vehicle(vehicle, mount, w, h)
            return PoseFix(camera, vehicle.lat_deg, vehicle.lon_deg, vehicle.lat_deg, vehicle.lon_deg,
                           vehicle.alt_agl_m, vehicle.yaw_deg % 360.0, "mavlink")
        return None
    if frame.pose is not None:
        g = frame.pose
        lat, lon = en_to_latlon(g.origin_lat_deg, g.origin_lon_deg, np.array([[g.camera.east_m, g.camera.north_m]]))
        return PoseFix(g.camera, g.origin_lat_deg, g.origin_lon_deg, float(lat[0]), float(lon[0]),
                       g.camera.alt_m, g.camera.heading_deg % 360.0, "scene")
    camera = config.static_camera_pose((w, h))
    if camera is not None:
        return PoseFix(camera, config.lat_deg, config.lon_deg, config.lat_deg, config.lon_deg,
                       camera.alt_m, camera.heading_deg, "static")
    return None


def _footprint(fix: PoseFix | None) -> tuple[tuple[float, float], ...] | None:
    """The camera's ground footprint for the status: 4 (forward, right) corners in metres from
    below the camera, in the frame of the report's heading (clipped to +-3.2 km); None without a pose."""
    if fix is None:
        return None
    fr = footprint_offsets(fix.camera, fix.heading_deg)
    if fr is None:
        return None
    return tuple((max(-3276.0, min(3276.0, float(f))), max(-3276.0, min(3276.0, float(r)))) for f, r in fr)


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def build_report(uav: str, seq: int, stamp_s: float, frame_wh: tuple[int, int], dets: Detections,
                 fix: PoseFix | None, max_people: int = MAX_REPORT_PEOPLE, boot: int | None = None) -> Report:
    """A Report of one frame's detections (the most confident ``max_people``), each person
    located on the ground by the bottom-centre of its box when ``fix`` is given."""
    order = np.argsort(-dets.conf, kind="stable")[:max_people]
    dets = dets.select(order)
    n = len(dets)
    lat = lon = err = np.full(n, np.nan)
    if fix is not None and n:
        try:
            lat, lon, err = geolocate_pixels(fix.camera, fix.origin_lat_deg, fix.origin_lon_deg, feet_pixels(dets.xyxy))
        except GeoError as exc:  # e.g. altitude 0 on the ground: positions stay unknown
            log.debug("no ground positions: %s", exc)
    people = []
    for i in range(n):
        track = int(dets.track[i])
        known = math.isfinite(lat[i]) and math.isfinite(lon[i])
        people.append(PersonReport(
            track=track if 0 <= track < NO_TRACK else NO_TRACK,
            xyxy=clip_xyxy(dets.xyxy[i], frame_wh),
            primary=None if dets.primary_p is None else int(np.argmax(dets.primary_p[i])),
            secondary=None if dets.secondary_p is None else int(np.argmax(dets.secondary_p[i])),
            conf=min(max(float(dets.conf[i]), 0.0), 1.0),
            lat_deg=float(lat[i]) if known else None,
            lon_deg=float(lon[i]) if known else None,
            pos_err_m=_finite_or_none(err[i]) if known else None,
        ))
    return Report(
        uav=uav,
        seq=seq,
        stamp_ms=int(round(stamp_s * 1000.0)),
        frame_wh=(int(frame_wh[0]), int(frame_wh[1])),
        lat_deg=None if fix is None else fix.lat_deg,
        lon_deg=None if fix is None else fix.lon_deg,
        alt_m=None if fix is None else fix.alt_m,
        heading_deg=None if fix is None else fix.heading_deg,
        gps_fix=fix is not None,
        people=tuple(people),
        boot=boot,
    )


class RateLimiter:
    """Token bucket: on average at most ``rate_hz`` allowed per second, bursts of ``burst``."""

    def __init__(self, rate_hz: float, burst: float = 2.0):
        if not rate_hz > 0 or not burst >= 1:
            raise ConfigError(f"expected rate_hz > 0 and burst >= 1, got {rate_hz} and {burst}")
        self.rate_hz = rate_hz
        self.burst = burst
        self._tokens = 1.0
        self._last_s: float | None = None

    def allow(self, now_s: float) -> bool:
        if self._last_s is not None:
            self._tokens = min(self.burst, self._tokens + max(0.0, now_s - self._last_s) * self.rate_hz)
        self._last_s = now_s
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False


def load_perception_factory(spec: str | None) -> Callable:
    """The callable that makes the perception: ``onboard.loader.load`` (the on-board model file on
    onnxruntime by default; a torch checkpoint where --weights names one), or ``module:name``.

    ``module:name`` is a test hook (``--perception-factory``, hidden from the help): NAME from
    MODULE, e.g. ``tests.doubles:FakePerception``, called like ``Perception.load(weights,
    threads=...)`` instead of loading the real model. MODULE is looked up in the current folder
    too, so the hook works from the repository root under the ``drone-agent`` console script.
    """
    if spec is None:
        from drone_agent.onboard.loader import load

        return load
    module_name, _, name = spec.partition(":")
    try:
        factory = getattr(_import_here_too(module_name), name)
    except (ImportError, AttributeError, ValueError) as exc:
        raise ConfigError(f"expected an importable perception factory module:name (also looked in {os.getcwd()}), "
                          f"got {spec!r} ({exc})") from None
    if not callable(factory):
        raise ConfigError(f"expected a callable perception factory, got {spec!r} of type {type(factory).__name__}")
    return factory


def check_video_file(path: str) -> None:
    """SourceError unless OpenCV opens the video file ``path`` (the grabber would retry it for ever)."""
    import cv2

    cap = cv2.VideoCapture(path)
    try:
        if not cap.isOpened():
            raise SourceError(f"expected a video file OpenCV can open, got {path!r}")
    finally:
        cap.release()


def _import_here_too(module_name: str) -> ModuleType:
    """``importlib.import_module``, with the current folder on sys.path for this import only."""
    cwd = os.getcwd()
    if "" in sys.path or cwd in sys.path:
        return importlib.import_module(module_name)
    sys.path.insert(0, cwd)
    try:
        return importlib.import_module(module_name)
    finally:
        if cwd in sys.path:
            sys.path.remove(cwd)


# --------------------------------------------------------------------------- the agent loop


@dataclass(slots=True)
class _Counters:
    frames: int = 0
    reports: int = 0  # built and handed to the node
    limited: int = 0  # frames processed without a report (rate limit)
    people: int = 0  # in the last processed frame
    infer_ms_sum: float = 0.0
    frames_since_status: int = 0
    no_mavlink_pose: int = 0  # reports without positions: no MAVLink pose with a fix near the capture


def run_agent(config: AgentConfig, stop: threading.Event, *, node=None, clock: Callable[[], float] = time.time) -> int:
    """Run until ``stop`` is set, ``config.duration_s`` passes or a finite source ends.

    ``node`` (tests): an object with AgentNode's put_report / put_status / set_latest / link_ok /
    counters / close; by default an AgentNode opened here. Returns the exit code.
    """
    # the cheap checks (source, MAVLink connection string, zenoh config, factory) before the model loads
    reader = make_reader(config.source, fps=config.source_fps, epoch_s=config.scene_epoch_s, clock=clock)
    if isinstance(reader, CaptureReader) and os.path.isfile(config.source):
        check_video_file(config.source)
    if node is None:
        from common.zenoh_config import build_config

        if config.zenoh.config_file is not None:
            ensure_file(config.zenoh.config_file, "zenoh json5 config file")
        build_config(config.zenoh)  # the json5 file and every value zenoh would refuse at open
    source = FrameSource(reader, loop=config.loop)
    telemetry = None
    if config.mavlink is not None:
        from drone_agent.telemetry import Telemetry

        telemetry = Telemetry(config.mavlink, baud=config.baud, clock=clock)
    factory = load_perception_factory(config.perception_factory)
    perception = factory(config.weights, threads=config.threads, **({"int8": False} if config.float_network else {}),
                         **inference.load_options(config.input_wh, config.tiles, config.tile_overlap, config.provider,
                                                  config.yolo, config.person_class))
    model_id = str(getattr(perception, "model_id", "unknown"))[:64]
    mount = config.camera_mount()
    if node is None:
        from drone_agent.node import AgentNode
        from drone_agent.outbox import Outbox

        node = AgentNode(config.uav_id, config.zenoh, outbox=Outbox(config.outbox))
    boot = secrets.randbits(32)  # this run's id: seq counts within it (common/report.py)
    limiter = RateLimiter(config.max_rate_hz)
    ring = FrameRing()  # recent frames for fleet/<uav>/crop (a person's picture, only when asked)
    if hasattr(node, "set_crop_source"):
        node.set_crop_source(ring.answer)
    c = _Counters()
    seq = 0
    status_seq = 0
    last_fix: PoseFix | None = None
    start = time.monotonic()
    deadline = math.inf if config.duration_s is None else start + config.duration_s
    next_status = start + config.status_period_s
    last_status = start
    log.info("%s: model %s, source %s, connect %s, max %.1f reports/s", config.uav_id, model_id, config.source,
             list(config.connect), config.max_rate_hz)
    try:
        node.open()
        if telemetry is not None:
            telemetry.start()
        source.open()
        while not stop.is_set() and time.monotonic() < deadline:
            frame = source.latest(FRAME_WAIT_S)
            if frame is not None:
                t0 = time.perf_counter()
                dets = perception(frame.image)
                dets = dets.select(dets.conf >= config.min_conf)
                c.infer_ms_sum += (time.perf_counter() - t0) * 1000.0
                c.frames += 1
                c.frames_since_status += 1
                c.people = len(dets)
                ring.add(frame.image, dets.xyxy, dets.track, round(frame.stamp_s * 1000))
                if limiter.allow(time.monotonic()):
                    last_fix = resolve_pose(frame, config, mount, telemetry)
                    c.no_mavlink_pose += telemetry is not None and last_fix is None
                    report = build_report(config.uav_id, seq, frame.stamp_s, frame.frame_wh, dets, last_fix, boot=boot)
                    payload = encode_report(report)
                    seq += 1
                    c.reports += 1
                    node.set_latest(payload)
                    node.put_report(payload, report.stamp_ms)
                else:
                    c.limited += 1
            elif source.ended:
                log.info("%s: source ended", config.uav_id)
                break
            now = time.monotonic()
            if now >= next_status:
                _status(config, node, source, telemetry, c, last_fix, model_id, status_seq, now - last_status, clock, boot)
                status_seq += 1
                last_status = now
                next_status = max(next_status + config.status_period_s, now)
    finally:
        source.close()
        if telemetry is not None:
            telemetry.close()
        node.close()
    counters = node.counters()
    log.info("%s: stopped after %d frames, %d reports (%d sent, %d dropped offline, %d rate-limited)",
             config.uav_id, c.frames, c.reports, counters.reports_sent, counters.dropped_offline, c.limited)
    return 0


def _status(config, node, source: FrameSource, telemetry, c: _Counters, fix: PoseFix | None, model_id: str,
            seq: int, period_s: float, clock, boot: int | None = None) -> None:
    src = source.status()
    fps = c.frames_since_status / period_s if period_s > 0 else 0.0
    infer_ms = c.infer_ms_sum / c.frames_since_status if c.frames_since_status else 0.0
    c.frames_since_status = 0
    c.infer_ms_sum = 0.0
    gps_fix = fix is not None
    mav = ""
    battery_pct = None
    if telemetry is not None:
        t = telemetry.status()
        battery_pct = t.get("battery_pct")
        mav = f", mavlink {'ok' if t.get('link_ok') else 'LOST'} fix {bool(t.get('gps_fix'))}"
        if c.no_mavlink_pose:
            mav += (f", {c.no_mavlink_pose} report(s) without positions (no MAVLink pose with a fix within "
                    f"{config.mavlink_tolerance_s:g} s of the capture)")
    link_ok = node.link_ok()
    k = node.counters()
    status = Status(uav=config.uav_id, seq=seq, stamp_ms=int(clock() * 1000), fps=min(fps, 10_000.0),
                    frames_dropped=src.frames_dropped, camera_ok=src.ok, gps_fix=gps_fix, link_ok=link_ok,
                    model_id=model_id, queue_depth=source.queue_depth, boot=boot, backlog=k.backlog,
                    matched=k.matched, battery_pct=battery_pct, footprint_m=_footprint(fix))
    node.put_status(encode_status(status))
    log.info("%s: %.1f fps, %.0f ms/frame, %d people, reports %d (sent %d, offline-dropped %d, limited %d), "
             "frames dropped %d, camera %s, pose %s, link %s%s, outbox %d (forwarded %d, fell off %d)%s", config.uav_id,
             fps, infer_ms, c.people, c.reports, k.reports_sent, k.dropped_offline, c.limited, src.frames_dropped,
             "ok" if src.ok else "LOST", fix.source if fix else "none", "ok" if link_ok else "DOWN", mav, k.backlog,
             k.forwarded, k.outbox_dropped, "" if k.matched or not link_ok else ", NO SUBSCRIBER MATCHES the reports")


# --------------------------------------------------------------------------- command line


EXAMPLES = (
    "drone-agent run --uav-id d1 --source 0 --connect tcp/192.168.1.10:7447 --mavlink /dev/ttyACM0",
    "drone-agent run --uav-id d2 --source flight.mp4 --connect tcp/127.0.0.1:7447 --lat 35.0 --lon 139.0 --alt-agl 40",
    "drone-agent run --uav-id d3 --source synthetic:7 --connect tcp/127.0.0.1:7447 --duration 60",
)


def add_arguments(parser) -> None:
    """The flags, one per AgentConfig field (dest = the field's name, default = its default)."""
    d = field_defaults()
    set_examples(parser, EXAMPLES)
    parser.add_argument("--uav-id", dest="uav_id", required=True, help="this drone's id: [a-z0-9_-], 1-32 characters")
    parser.add_argument("--source", required=True,
                        help="camera index (0), stream URL, video file, image folder, synthetic:SEED, or "
                             "synthetic:SEED:VIEW (view VIEW of a world shared by several drones)")
    add_zenoh_arguments(parser)
    parser.add_argument("--weights", default=d["weights"],
                        help="model: an on-board model file (drone-agent export) or a torch checkpoint (.pt, needs the "
                             "training install); none given: the shipped drone_agent/weights/default.onnx.zip")
    parser.add_argument("--threads", type=positive_int, default=d["threads"], help="perception threads")
    parser.add_argument("--float", dest="float_network", action="store_true", default=d["float_network"],
                        help="run the float detector network of weights that also hold an int8 one (the shipped ones do)")
    parser.add_argument("--max-rate", dest="max_rate_hz", type=positive_float, default=d["max_rate_hz"], metavar="HZ",
                        help="reports per second at most")
    parser.add_argument("--min-conf", dest="min_conf", type=unit_interval, default=d["min_conf"], metavar="P",
                        help="people below this confidence are left out")
    inference.add_arguments(parser, overlap=d["tile_overlap"])
    pose = parser.add_argument_group("fallback pose and camera mount",
                                     "used when neither MAVLink nor the source give a pose")
    pose.add_argument("--lat", dest="lat_deg", type=number_in(-90, 90), default=d["lat_deg"], metavar="DEG",
                      help="latitude (with --lon and --alt-agl)")
    pose.add_argument("--lon", dest="lon_deg", type=number_in(-180, 180), default=d["lon_deg"], metavar="DEG",
                      help="longitude")
    pose.add_argument("--alt-agl", dest="alt_agl_m", type=positive_float, default=d["alt_agl_m"], metavar="M",
                      help="height above the ground, metres")
    pose.add_argument("--heading", dest="heading_deg", type=number_in(-360, 360), default=d["heading_deg"],
                      metavar="DEG", help="camera heading, degrees clockwise from north")
    pose.add_argument("--pitch", dest="pitch_deg", type=number_in(0, 90, open_lo=True), default=d["pitch_deg"],
                      metavar="DEG", help="camera depression below the horizon (90 = nadir)")
    pose.add_argument("--hfov", dest="hfov_deg", type=number_in(0, 180, open_lo=True, open_hi=True),
                      default=d["hfov_deg"], metavar="DEG", help="horizontal field of view, degrees")
    pose.add_argument("--fixed-mount", dest="fixed_mount", action="store_true", default=d["fixed_mount"],
                      help="with --mavlink: the camera is fixed to the airframe (else a gimbal that cancels roll/pitch)")
    parser.add_argument("--mavlink", default=d["mavlink"], metavar="CONN",
                        help="flight controller, e.g. /dev/ttyACM0 or udpin:127.0.0.1:14550")
    parser.add_argument("--baud", type=positive_int, default=d["baud"], help="serial baud rate")
    parser.add_argument("--mavlink-tolerance", dest="mavlink_tolerance_s", type=non_negative_float,
                        default=d["mavlink_tolerance_s"], metavar="S",
                        help="with --mavlink: a frame that cannot be interpolated takes the nearest MAVLink samples "
                             "within S seconds; else its report has no positions (positions come from MAVLink only)")
    parser.add_argument("--duration", dest="duration_s", type=positive_float, default=d["duration_s"], metavar="S",
                        help="stop after S seconds; none given: run until stopped")
    parser.add_argument("--loop", action="store_true", default=d["loop"],
                        help="start a video file / folder over at its end")
    parser.add_argument("--source-fps", dest="source_fps", type=positive_float, default=d["source_fps"], metavar="FPS",
                        help="pace a video file, folder or synthetic scene at FPS; none given: its own / 10")
    parser.add_argument("--scene-epoch", dest="scene_epoch_s", type=finite_float, default=d["scene_epoch_s"],
                        metavar="UNIX_S",
                        help="synthetic: wall time of the scene's t = 0, shared with a simulated FC; none given: start")
    parser.add_argument("--status-period", dest="status_period_s", type=positive_float, default=d["status_period_s"],
                        metavar="S", help="seconds between status messages")
    from drone_agent.outbox import add_arguments as add_outbox_arguments

    add_outbox_arguments(parser)
    parser.add_argument("--perception-factory", dest="perception_factory", default=d["perception_factory"],
                        help=argparse.SUPPRESS)  # test hook, see load_perception_factory


def config_from_args(args) -> AgentConfig:
    values = {f.name: getattr(args, f.name) for f in fields(AgentConfig) if f.name not in ("zenoh", "outbox")}
    from drone_agent.outbox import config_from_args as outbox_config

    return AgentConfig(zenoh=settings_from_args(args), outbox=outbox_config(args), **values)


def main(args) -> int:
    try:
        config = config_from_args(args)
    except ConfigError as exc:
        return fail(PROG, exc, EXIT_USAGE)
    stop = threading.Event()

    def _stop(signum, _frame):
        log.info("signal %d: stopping", signum)
        stop.set()

    previous = {s: signal.signal(s, _stop) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        return run_agent(config, stop)
    except WeightsError as exc:
        return fail(PROG, f"no usable model weights: {exc}", EXIT_WEIGHTS)
    except (ConfigError, SourceError, TelemetryError) as exc:
        return fail(PROG, exc, EXIT_USAGE)
    except FleetError as exc:
        return fail(PROG, exc, EXIT_RUNTIME)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
