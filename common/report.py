"""Wire messages of the fleet: Report, Status, Alert (the only module that touches msgpack).

Every message is a msgpack array, version first, positional fields, integers where possible.
Encoding validates (ReportEncodeError, a ValueError); decoding returns a fully valid message or
raises ReportDecodeError saying what was wrong ("expected X, got Y"). Nothing else is raised by
a ``decode_*`` for any input bytes.

Report v1 (12 fields)::

    [1, uav: str, seq: uint32, stamp_ms: uint, frame_w: uint16, frame_h: uint16,
     lat_e7: int32 | nil, lon_e7: int32 | nil, alt_dm: int16 | nil, heading_cdeg: uint16 | nil,
     gps_fix: bool, people: bin]

An optional 13th field ``boot: uint32`` names the agent's run (a random number drawn when the
agent starts): ``seq`` counts within one boot, so a restarted drone's seq starts afresh without
looking like a duplicate, and reports of an earlier run sent late (store-and-forward) are told
apart. A report without it (12 fields, as sent by older agents) is as valid as before; the
ground station then infers restarts from the stamps. The field costs 5 bytes.

``people`` is a msgpack bin of fixed-size 25-byte little-endian records (``PERSON_RECORD``), one
per person, so a person costs 25 bytes whatever its values (msgpack ints above 127 would cost
2-5 bytes each, and an array per person another byte or two):

    track uint32 | x0 y0 x1 y1 uint16 (pixels of frame_wh, x0 <= x1 <= W, y0 <= y1 <= H)
    | primary uint8 | secondary uint8 (255 = unknown) | conf uint8 (round(conf * 255))
    | lat_e7 int32 | lon_e7 int32 (both INT32_MIN = unknown) | pos_err_dm uint16 (65535 = unknown,
    saturates at 6553.4 m)

Units: positions int32 degrees x 1e7 (~1 cm), altitude (above ground) in decimetres, heading in
centidegrees [0, 36000), times in ms since the epoch. Sizes (worst case over all valid values, a
32-character uav id): empty report 75 bytes, 1 person 100 bytes, 16 people 476 bytes; a typical
1-person report is about 70 bytes.

Status v1 (11 fields)::

    [1, uav, seq, stamp_ms, fps_cHz: uint (fps x 100), frames_dropped: uint, camera_ok: bool,
     gps_fix: bool, link_ok: bool, model_id: str, queue_depth: uint]

optionally followed by three more (14 fields): ``boot: uint32 | nil`` (as in the report),
``backlog: uint | nil`` (reports waiting in the agent's store-and-forward queue) and
``matched: bool | nil`` (whether any subscriber matched the agent's reports when it was sent;
False: the reports go to the queue, not to the router), and after those optionally a 15th,
``battery_pct: uint 0-100 | nil`` (the flight controller's battery remaining, from MAVLink
SYS_STATUS) and a 16th, ``footprint_dm: [8 x int16] | nil``: the camera's ground footprint,
corners top-left, top-right, bottom-right, bottom-left of the frame, each (forward, right) in
decimetres from the point below the camera in the frame of the report's heading.

Alert v1 (10 fields)::

    [1, id: str (a key chunk), type: str ([a-z_]), uav: str | nil, stamp_ms, message: str,
     lat_e7 | nil, lon_e7 | nil, track: uint32 | nil, extra: map str -> nil|bool|int|float|str]
"""

from __future__ import annotations

import math
import numbers
import operator
import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import msgpack

from common.actions import PRIMARY, SECONDARY_WITH_NONE
from common.errors import FleetError, KeyExprError, ReportDecodeError
from common.keys import validate_alert_id, validate_uav_id

REPORT_VERSION = 1
STATUS_VERSION = 1
ALERT_VERSION = 1
ACK_VERSION = 1
MAX_ACK_BY_LEN = 32

PERSON_RECORD = struct.Struct("<I4HBBBiiH")  # 25 bytes, layout in the module docstring
UNKNOWN_ACTION = 255
UNKNOWN_POS = -(2**31)  # INT32_MIN
UNKNOWN_ERR = 0xFFFF
MAX_ERR_DM = 0xFFFE
MAX_PEOPLE = 1024
MAX_PAYLOAD_BYTES = 64 * 1024
MAX_UINT = 2**63 - 1  # stamp_ms, counters
MAX_SEQ = 2**32 - 1  # a report's seq: 4.5 years at 30 fps; it restarts at 0 with the agent
MAX_BOOT = 2**32 - 1  # a run's random boot id
MAX_TRACK = 2**32 - 1
MAX_FRAME_SIDE = 0xFFFF
ALT_DM_RANGE = (-32768, 32767)  # +-3.2 km above ground (int16 dm): anything else is a broken sensor
MAX_MODEL_ID_LEN = 64
MAX_MESSAGE_LEN = 500
MAX_EXTRA_ITEMS = 16
MAX_EXTRA_KEY_LEN = 32
MAX_EXTRA_STR_LEN = 200
_ALERT_TYPE_RE = re.compile(r"[a-z_]{1,32}")


class ReportEncodeError(FleetError, ValueError):
    """A message cannot be encoded: a field is out of range or of the wrong type."""


@dataclass(frozen=True, slots=True)
class PersonReport:
    track: int
    xyxy: tuple[int, int, int, int]  # pixels of Report.frame_wh
    primary: int | None  # index in PRIMARY
    secondary: int | None  # index in SECONDARY_WITH_NONE
    conf: float  # 0..1 (uint8 on the wire)
    lat_deg: float | None  # ground position, None if unknown
    lon_deg: float | None
    pos_err_m: float | None = None  # 1-sigma ground position uncertainty


@dataclass(frozen=True, slots=True)
class Report:
    uav: str
    seq: int
    stamp_ms: int  # capture time, ms since the epoch
    frame_wh: tuple[int, int]
    lat_deg: float | None
    lon_deg: float | None
    alt_m: float | None  # altitude above ground
    heading_deg: float | None
    gps_fix: bool
    people: tuple[PersonReport, ...]
    boot: int | None = None  # the agent run's id (seq counts within one boot); None: not sent


@dataclass(frozen=True, slots=True)
class Status:
    uav: str
    seq: int
    stamp_ms: int
    fps: float
    frames_dropped: int
    camera_ok: bool
    gps_fix: bool
    link_ok: bool
    model_id: str
    queue_depth: int
    boot: int | None = None  # the three optional fields: all None -> the 11-field form
    backlog: int | None = None  # reports waiting in the store-and-forward queue
    matched: bool | None = None  # a subscriber matched the reports when this was sent
    battery_pct: int | None = None  # MAVLink's battery remaining, 0-100 (a 15th field; None: not sent)
    footprint_m: tuple[tuple[float, float], ...] | None = None  # 4 (forward, right) corners, 0.1 m (a 16th field)


@dataclass(frozen=True, slots=True)
class Alert:
    id: str  # a key chunk: fleet/alerts/<id>
    type: str  # e.g. "possible_casualty", "zone_entry", "uav_lost", "uav_stale"
    uav: str | None  # None for an alert that no single UAV owns
    stamp_ms: int
    message: str
    lat_deg: float | None = None
    lon_deg: float | None = None
    track: int | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)  # small: <= 16 scalar items


@dataclass(frozen=True, slots=True)
class AlertAck:
    """An operator acknowledged alert ``alert_id`` (published on ``fleet/alerts/<id>/ack``)."""

    alert_id: str
    stamp_ms: int  # when it was acknowledged, ms since the epoch
    by: str  # who acknowledged it (the ground station's name), 1-32 characters
    # what the alert was about, so another ground station can acknowledge its own alert of the same
    # event (its ids differ: each station raises its own): type ("" when not given), uav, position
    type: str = ""
    uav: str | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None


# ---------------------------------------------------------------------------------------------
# Helpers for producers


def clip_xyxy(xyxy: Any, frame_wh: tuple[int, int]) -> tuple[int, int, int, int]:
    """A float box (frame pixels) rounded and clipped into ``[0, W] x [0, H]``, ordered."""
    w, h = int(frame_wh[0]), int(frame_wh[1])
    x0, y0, x1, y1 = (float(v) for v in xyxy)
    if not all(math.isfinite(v) for v in (x0, y0, x1, y1)):
        raise ReportEncodeError(f"expected a finite box, got {(x0, y0, x1, y1)}")
    xs = sorted(min(max(round(v), 0), w) for v in (x0, x1))
    ys = sorted(min(max(round(v), 0), h) for v in (y0, y1))
    return (xs[0], ys[0], xs[1], ys[1])


# ---------------------------------------------------------------------------------------------
# Encoding: Python values -> wire integers (ReportEncodeError on bad values)


def _int(value: Any, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool):
        raise ReportEncodeError(f"expected {name} as int, got bool")
    try:
        v = operator.index(value)
    except TypeError:
        raise ReportEncodeError(f"expected {name} as int, got {type(value).__name__}") from None
    if not lo <= v <= hi:
        raise ReportEncodeError(f"expected {name} in [{lo}, {hi}], got {v}")
    return v


def _float(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ReportEncodeError(f"expected {name} as a number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise ReportEncodeError(f"expected a finite {name}, got {v}")
    return v


def _bool(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        raise ReportEncodeError(f"expected {name} as bool, got {type(value).__name__}")
    return bool(value)


def _str(value: Any, name: str, max_len: int) -> str:
    if not isinstance(value, str):
        raise ReportEncodeError(f"expected {name} as str, got {type(value).__name__}")
    if len(value) > max_len:
        raise ReportEncodeError(f"expected {name} of at most {max_len} characters, got {len(value)}")
    return value


def _id(check, value: Any) -> str:
    try:
        return check(value)
    except KeyExprError as exc:
        raise ReportEncodeError(str(exc)) from None


def _latlon_e7(lat: Any, lon: Any, what: str) -> tuple[int | None, int | None]:
    if lat is None and lon is None:
        return None, None
    if lat is None or lon is None:
        raise ReportEncodeError(f"expected {what} lat_deg and lon_deg both set or both None, got {lat!r}, {lon!r}")
    lat_f, lon_f = _float(lat, f"{what} lat_deg"), _float(lon, f"{what} lon_deg")
    if not -90.0 <= lat_f <= 90.0:
        raise ReportEncodeError(f"expected {what} lat_deg in [-90, 90], got {lat_f}")
    if not -180.0 <= lon_f <= 180.0:
        raise ReportEncodeError(f"expected {what} lon_deg in [-180, 180], got {lon_f}")
    return round(lat_f * 1e7), round(lon_f * 1e7)


def _opt_action(value: Any, name: str, n: int) -> int:
    return UNKNOWN_ACTION if value is None else _int(value, name, 0, n - 1)


def _person_record(p: PersonReport, frame_w: int, frame_h: int, i: int) -> bytes:
    where = f"people[{i}]"
    if not isinstance(p, PersonReport):
        raise ReportEncodeError(f"expected {where} as PersonReport, got {type(p).__name__}")
    if len(p.xyxy) != 4:
        raise ReportEncodeError(f"expected {where}.xyxy of 4 values, got {len(p.xyxy)}")
    x0 = _int(p.xyxy[0], f"{where}.x0", 0, frame_w)
    y0 = _int(p.xyxy[1], f"{where}.y0", 0, frame_h)
    x1 = _int(p.xyxy[2], f"{where}.x1", x0, frame_w)
    y1 = _int(p.xyxy[3], f"{where}.y1", y0, frame_h)
    conf = _float(p.conf, f"{where}.conf")
    if not 0.0 <= conf <= 1.0:
        raise ReportEncodeError(f"expected {where}.conf in [0, 1], got {conf}")
    lat, lon = _latlon_e7(p.lat_deg, p.lon_deg, where)
    if p.pos_err_m is None:
        err_dm = UNKNOWN_ERR
    else:
        err = _float(p.pos_err_m, f"{where}.pos_err_m")
        if err < 0:
            raise ReportEncodeError(f"expected {where}.pos_err_m >= 0, got {err}")
        err_dm = min(round(err * 10), MAX_ERR_DM)
    return PERSON_RECORD.pack(
        _int(p.track, f"{where}.track", 0, MAX_TRACK),
        x0, y0, x1, y1,
        _opt_action(p.primary, f"{where}.primary", len(PRIMARY)),
        _opt_action(p.secondary, f"{where}.secondary", len(SECONDARY_WITH_NONE)),
        round(conf * 255),
        UNKNOWN_POS if lat is None else lat,
        UNKNOWN_POS if lon is None else lon,
        err_dm,
    )


def encode_report(report: Report) -> bytes:
    """The wire bytes of ``report`` (ReportEncodeError if a field is invalid)."""
    if not isinstance(report, Report):
        raise ReportEncodeError(f"expected Report, got {type(report).__name__}")
    if len(report.frame_wh) != 2:
        raise ReportEncodeError(f"expected frame_wh of 2 values, got {len(report.frame_wh)}")
    w = _int(report.frame_wh[0], "frame width", 1, MAX_FRAME_SIDE)
    h = _int(report.frame_wh[1], "frame height", 1, MAX_FRAME_SIDE)
    if len(report.people) > MAX_PEOPLE:
        raise ReportEncodeError(f"expected at most {MAX_PEOPLE} people, got {len(report.people)}")
    lat, lon = _latlon_e7(report.lat_deg, report.lon_deg, "uav")
    alt_dm = None if report.alt_m is None else _int(round(_float(report.alt_m, "alt_m") * 10), "alt_m x 10", *ALT_DM_RANGE)
    heading = None if report.heading_deg is None else round(_float(report.heading_deg, "heading_deg") % 360.0 * 100) % 36000
    people = b"".join(_person_record(p, w, h, i) for i, p in enumerate(report.people))
    tail = [] if report.boot is None else [_int(report.boot, "boot", 0, MAX_BOOT)]
    return msgpack.packb(
        [
            REPORT_VERSION,
            _id(validate_uav_id, report.uav),
            _int(report.seq, "seq", 0, MAX_SEQ),
            _int(report.stamp_ms, "stamp_ms", 0, MAX_UINT),
            w, h, lat, lon, alt_dm, heading,
            _bool(report.gps_fix, "gps_fix"),
            people,
            *tail,
        ],
        use_bin_type=True,
    )


def encode_status(status: Status) -> bytes:
    if not isinstance(status, Status):
        raise ReportEncodeError(f"expected Status, got {type(status).__name__}")
    fps = _float(status.fps, "fps")
    if not 0.0 <= fps <= 10_000.0:
        raise ReportEncodeError(f"expected fps in [0, 10000], got {fps}")
    tail = []
    if (status.boot, status.backlog, status.matched, status.battery_pct, status.footprint_m) != (None,) * 5:
        tail = [None if status.boot is None else _int(status.boot, "boot", 0, MAX_BOOT),
                None if status.backlog is None else _int(status.backlog, "backlog", 0, MAX_UINT),
                None if status.matched is None else _bool(status.matched, "matched")]
    if status.battery_pct is not None or status.footprint_m is not None:
        tail.append(None if status.battery_pct is None else _int(status.battery_pct, "battery_pct", 0, 100))
    if status.footprint_m is not None:
        corners = status.footprint_m
        if not (isinstance(corners, (tuple, list)) and len(corners) == 4 and all(len(c) == 2 for c in corners)):
            raise ReportEncodeError(f"expected footprint_m as 4 (forward, right) pairs, got {corners!r:.80}")
        tail.append([_int(round(_float(v, "footprint_m") * 10), "footprint_dm", -32767, 32767) for c in corners for v in c])
    return msgpack.packb(
        [
            STATUS_VERSION,
            _id(validate_uav_id, status.uav),
            _int(status.seq, "seq", 0, MAX_UINT),
            _int(status.stamp_ms, "stamp_ms", 0, MAX_UINT),
            round(fps * 100),
            _int(status.frames_dropped, "frames_dropped", 0, MAX_UINT),
            _bool(status.camera_ok, "camera_ok"),
            _bool(status.gps_fix, "gps_fix"),
            _bool(status.link_ok, "link_ok"),
            _str(status.model_id, "model_id", MAX_MODEL_ID_LEN),
            _int(status.queue_depth, "queue_depth", 0, MAX_UINT),
            *tail,
        ],
        use_bin_type=True,
    )


def _extra_value(key: str, value: Any) -> Any:
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, str):
        return _str(value, f"extra[{key!r}]", MAX_EXTRA_STR_LEN)
    if isinstance(value, int):
        return _int(value, f"extra[{key!r}]", -MAX_UINT, MAX_UINT)
    if isinstance(value, float):
        return _float(value, f"extra[{key!r}]")
    raise ReportEncodeError(f"expected extra[{key!r}] as None, bool, int, float or str, got {type(value).__name__}")


def _check_extra(extra: Any, error) -> dict[str, Any]:
    if not isinstance(extra, Mapping):
        raise error(f"expected extra as a map, got {type(extra).__name__}")
    if len(extra) > MAX_EXTRA_ITEMS:
        raise error(f"expected at most {MAX_EXTRA_ITEMS} extra items, got {len(extra)}")
    out = {}
    for key, value in extra.items():
        if not isinstance(key, str) or not 1 <= len(key) <= MAX_EXTRA_KEY_LEN:
            raise error(f"expected extra keys as str of 1-{MAX_EXTRA_KEY_LEN} characters, got {key!r}")
        try:
            out[key] = _extra_value(key, value)
        except ReportEncodeError as exc:
            raise error(str(exc)) from None
    return out


def _alert_type(value: Any, error) -> str:
    if not isinstance(value, str) or not _ALERT_TYPE_RE.fullmatch(value):
        raise error(f"expected alert type of 1-32 characters from [a-z_], got {value!r}")
    return value


def encode_alert(alert: Alert) -> bytes:
    if not isinstance(alert, Alert):
        raise ReportEncodeError(f"expected Alert, got {type(alert).__name__}")
    lat, lon = _latlon_e7(alert.lat_deg, alert.lon_deg, "alert")
    return msgpack.packb(
        [
            ALERT_VERSION,
            _id(validate_alert_id, alert.id),
            _alert_type(alert.type, ReportEncodeError),
            None if alert.uav is None else _id(validate_uav_id, alert.uav),
            _int(alert.stamp_ms, "stamp_ms", 0, MAX_UINT),
            _str(alert.message, "message", MAX_MESSAGE_LEN),
            lat, lon,
            None if alert.track is None else _int(alert.track, "track", 0, MAX_TRACK),
            _check_extra(alert.extra, ReportEncodeError),
        ],
        use_bin_type=True,
    )


# ---------------------------------------------------------------------------------------------
# Decoding: wire values -> Python values (ReportDecodeError on anything unexpected)

_UNPACK_ERRORS = (ValueError, TypeError, OverflowError, RecursionError, UnicodeDecodeError, msgpack.UnpackException)


def _unpack(data: Any, what: str, version: int, n_fields: int | tuple[int, ...]) -> list:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ReportDecodeError(f"expected {what} payload as bytes, got {type(data).__name__}")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise ReportDecodeError(f"expected a {what} payload of at most {MAX_PAYLOAD_BYTES} bytes, got {len(data)}")
    try:
        msg = msgpack.unpackb(
            data, raw=False, use_list=True, strict_map_key=True,
            max_str_len=MAX_PAYLOAD_BYTES, max_bin_len=MAX_PAYLOAD_BYTES,
            max_array_len=64, max_map_len=MAX_EXTRA_ITEMS, max_ext_len=0,
        )
    except _UNPACK_ERRORS as exc:
        raise ReportDecodeError(f"expected a msgpack {what}, got undecodable bytes ({type(exc).__name__}: {exc})") from None
    if not isinstance(msg, list):
        raise ReportDecodeError(f"expected a {what} as a msgpack array, got {type(msg).__name__}")
    if not msg or type(msg[0]) is not int:
        raise ReportDecodeError(f"expected a {what} starting with an int version, got {msg[:1]!r}")
    if msg[0] != version:
        raise ReportDecodeError(f"expected {what} version {version}, got {msg[0]}")
    allowed = (n_fields,) if isinstance(n_fields, int) else n_fields
    if len(msg) not in allowed:
        counts = " or ".join(str(n) for n in allowed)
        raise ReportDecodeError(f"expected a {what} v{version} of {counts} fields, got {len(msg)}")
    return msg


def _wire_int(value: Any, name: str, lo: int, hi: int) -> int:
    if type(value) is not int:
        raise ReportDecodeError(f"expected {name} as int, got {type(value).__name__}")
    if not lo <= value <= hi:
        raise ReportDecodeError(f"expected {name} in [{lo}, {hi}], got {value}")
    return value


def _wire_opt_int(value: Any, name: str, lo: int, hi: int) -> int | None:
    return None if value is None else _wire_int(value, name, lo, hi)


def _wire_bool(value: Any, name: str) -> bool:
    if type(value) is not bool:
        raise ReportDecodeError(f"expected {name} as bool, got {type(value).__name__}")
    return value


def _wire_str(value: Any, name: str, max_len: int) -> str:
    if type(value) is not str:
        raise ReportDecodeError(f"expected {name} as str, got {type(value).__name__}")
    if len(value) > max_len:
        raise ReportDecodeError(f"expected {name} of at most {max_len} characters, got {len(value)}")
    return value


def _wire_id(check, value: Any) -> str:
    try:
        return check(value)
    except KeyExprError as exc:
        raise ReportDecodeError(str(exc)) from None


def _wire_latlon(lat: Any, lon: Any, what: str, unknown: Any = None) -> tuple[float | None, float | None]:
    """Wire lat/lon (int32 x 1e7, ``unknown`` marks "no position") -> degrees, both or neither."""
    lat_known, lon_known = lat != unknown, lon != unknown
    if not lat_known and not lon_known:
        return None, None
    if lat_known != lon_known:
        raise ReportDecodeError(f"expected {what} lat and lon both known or both unknown, got {lat!r}, {lon!r}")
    lat_e7 = _wire_int(lat, f"{what} lat_e7", -900_000_000, 900_000_000)
    lon_e7 = _wire_int(lon, f"{what} lon_e7", -1_800_000_000, 1_800_000_000)
    return lat_e7 / 1e7, lon_e7 / 1e7


def _decode_person(record: tuple, frame_w: int, frame_h: int, i: int) -> PersonReport:
    track, x0, y0, x1, y1, primary, secondary, conf, lat, lon, err_dm = record
    where = f"people[{i}]"
    if not (x0 <= x1 <= frame_w and y0 <= y1 <= frame_h):
        raise ReportDecodeError(
            f"expected {where}.xyxy with x0 <= x1 <= {frame_w} and y0 <= y1 <= {frame_h}, got {(x0, y0, x1, y1)}"
        )
    if primary != UNKNOWN_ACTION and primary >= len(PRIMARY):
        raise ReportDecodeError(f"expected {where}.primary in [0, {len(PRIMARY) - 1}] or 255, got {primary}")
    if secondary != UNKNOWN_ACTION and secondary >= len(SECONDARY_WITH_NONE):
        raise ReportDecodeError(
            f"expected {where}.secondary in [0, {len(SECONDARY_WITH_NONE) - 1}] or 255, got {secondary}"
        )
    lat_deg, lon_deg = _wire_latlon(lat, lon, where, unknown=UNKNOWN_POS)
    return PersonReport(
        track=track,
        xyxy=(x0, y0, x1, y1),
        primary=None if primary == UNKNOWN_ACTION else primary,
        secondary=None if secondary == UNKNOWN_ACTION else secondary,
        conf=conf / 255.0,
        lat_deg=lat_deg,
        lon_deg=lon_deg,
        pos_err_m=None if err_dm == UNKNOWN_ERR else err_dm / 10.0,
    )


def decode_report(data: bytes) -> Report:
    """A fully valid Report from wire bytes, else ReportDecodeError."""
    m = _unpack(data, "report", REPORT_VERSION, (12, 13))
    w = _wire_int(m[4], "frame width", 1, MAX_FRAME_SIDE)
    h = _wire_int(m[5], "frame height", 1, MAX_FRAME_SIDE)
    lat, lon = _wire_latlon(m[6], m[7], "uav")
    alt_dm = _wire_opt_int(m[8], "alt_dm", *ALT_DM_RANGE)
    heading = _wire_opt_int(m[9], "heading_cdeg", 0, 35999)
    blob = m[11]
    if type(blob) is not bytes:
        raise ReportDecodeError(f"expected people as bin, got {type(blob).__name__}")
    if len(blob) % PERSON_RECORD.size:
        raise ReportDecodeError(f"expected people bin of a multiple of {PERSON_RECORD.size} bytes, got {len(blob)}")
    if len(blob) // PERSON_RECORD.size > MAX_PEOPLE:
        raise ReportDecodeError(f"expected at most {MAX_PEOPLE} people, got {len(blob) // PERSON_RECORD.size}")
    people = tuple(_decode_person(r, w, h, i) for i, r in enumerate(PERSON_RECORD.iter_unpack(blob)))
    return Report(
        uav=_wire_id(validate_uav_id, m[1]),
        seq=_wire_int(m[2], "seq", 0, MAX_SEQ),
        stamp_ms=_wire_int(m[3], "stamp_ms", 0, MAX_UINT),
        frame_wh=(w, h),
        lat_deg=lat,
        lon_deg=lon,
        alt_m=None if alt_dm is None else alt_dm / 10.0,
        heading_deg=None if heading is None else heading / 100.0,
        gps_fix=_wire_bool(m[10], "gps_fix"),
        people=people,
        boot=_wire_int(m[12], "boot", 0, MAX_BOOT) if len(m) == 13 else None,
    )


def decode_status(data: bytes) -> Status:
    """A fully valid Status from wire bytes, else ReportDecodeError."""
    m = _unpack(data, "status", STATUS_VERSION, (11, 14, 15, 16))
    extended = len(m) >= 14
    return Status(
        uav=_wire_id(validate_uav_id, m[1]),
        seq=_wire_int(m[2], "seq", 0, MAX_UINT),
        stamp_ms=_wire_int(m[3], "stamp_ms", 0, MAX_UINT),
        fps=_wire_int(m[4], "fps_cHz", 0, 1_000_000) / 100.0,
        frames_dropped=_wire_int(m[5], "frames_dropped", 0, MAX_UINT),
        camera_ok=_wire_bool(m[6], "camera_ok"),
        gps_fix=_wire_bool(m[7], "gps_fix"),
        link_ok=_wire_bool(m[8], "link_ok"),
        model_id=_wire_str(m[9], "model_id", MAX_MODEL_ID_LEN),
        queue_depth=_wire_int(m[10], "queue_depth", 0, MAX_UINT),
        boot=_wire_opt_int(m[11], "boot", 0, MAX_BOOT) if extended else None,
        backlog=_wire_opt_int(m[12], "backlog", 0, MAX_UINT) if extended else None,
        matched=(None if m[13] is None else _wire_bool(m[13], "matched")) if extended else None,
        battery_pct=_wire_opt_int(m[14], "battery_pct", 0, 100) if len(m) >= 15 else None,
        footprint_m=_wire_footprint(m[15]) if len(m) == 16 else None,
    )


def _wire_footprint(value: Any) -> tuple[tuple[float, float], ...] | None:
    if value is None:
        return None
    if type(value) is not list or len(value) != 8:
        raise ReportDecodeError(f"expected footprint_dm as 8 ints or nil, got {value!r:.80}")
    v = [_wire_int(x, "footprint_dm", -32767, 32767) / 10.0 for x in value]
    return tuple((v[i], v[i + 1]) for i in range(0, 8, 2))


def decode_alert(data: bytes) -> Alert:
    """A fully valid Alert from wire bytes, else ReportDecodeError."""
    m = _unpack(data, "alert", ALERT_VERSION, 10)
    lat, lon = _wire_latlon(m[6], m[7], "alert")
    extra = m[9]
    if type(extra) is not dict:
        raise ReportDecodeError(f"expected extra as a map, got {type(extra).__name__}")
    for key, value in extra.items():
        if type(value) is float and not math.isfinite(value):
            raise ReportDecodeError(f"expected a finite extra[{key!r}], got {value}")
        if value is not None and type(value) not in (bool, int, float, str):
            raise ReportDecodeError(f"expected extra[{key!r}] as None, bool, int, float or str, got {type(value).__name__}")
    return Alert(
        id=_wire_id(validate_alert_id, m[1]),
        type=_alert_type(m[2], ReportDecodeError),
        uav=None if m[3] is None else _wire_id(validate_uav_id, m[3]),
        stamp_ms=_wire_int(m[4], "stamp_ms", 0, MAX_UINT),
        message=_wire_str(m[5], "message", MAX_MESSAGE_LEN),
        lat_deg=lat,
        lon_deg=lon,
        track=_wire_opt_int(m[8], "track", 0, MAX_TRACK),
        extra=_check_extra(extra, ReportDecodeError),
    )


def encode_ack(ack: AlertAck) -> bytes:
    if not isinstance(ack, AlertAck):
        raise ReportEncodeError(f"expected AlertAck, got {type(ack).__name__}")
    by = _str(ack.by, "by", MAX_ACK_BY_LEN)
    if not by:
        raise ReportEncodeError("expected a non-empty 'by', got ''")
    fields = [ACK_VERSION, _id(validate_alert_id, ack.alert_id), _int(ack.stamp_ms, "stamp_ms", 0, MAX_UINT), by]
    if ack.type:
        lat, lon = _latlon_e7(ack.lat_deg, ack.lon_deg, "ack")
        fields.append([_alert_type(ack.type, ReportEncodeError), None if ack.uav is None else _id(validate_uav_id, ack.uav),
                       lat, lon])
    return msgpack.packb(fields, use_bin_type=True)


def decode_ack(data: bytes) -> AlertAck:
    """A fully valid AlertAck from wire bytes, else ReportDecodeError."""
    m = _unpack(data, "alert ack", ACK_VERSION, (4, 5))
    by = _wire_str(m[3], "by", MAX_ACK_BY_LEN)
    if not by:
        raise ReportDecodeError("expected a non-empty 'by', got ''")
    about: dict = {}
    if len(m) == 5:
        if type(m[4]) is not list or len(m[4]) != 4:
            raise ReportDecodeError(f"expected the acknowledged alert as [type, uav, lat_e7, lon_e7], got {m[4]!r:.80}")
        kind, uav, lat_e7, lon_e7 = m[4]
        lat, lon = _wire_latlon(lat_e7, lon_e7, "ack")
        about = dict(type=_alert_type(kind, ReportDecodeError), uav=None if uav is None else _wire_id(validate_uav_id, uav),
                     lat_deg=lat, lon_deg=lon)
    return AlertAck(alert_id=_wire_id(validate_alert_id, m[1]), stamp_ms=_wire_int(m[2], "stamp_ms", 0, MAX_UINT), by=by,
                    **about)
