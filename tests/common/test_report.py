"""Wire format of Report / Status / Alert: round trips, size budget, golden bytes, decode errors."""

from __future__ import annotations

import random
import struct
from pathlib import Path

import msgpack
import pytest

from common.errors import ReportDecodeError
from common.report import (
    PERSON_RECORD,
    Alert,
    PersonReport,
    Report,
    ReportEncodeError,
    Status,
    clip_xyxy,
    decode_alert,
    decode_report,
    decode_status,
    encode_alert,
    encode_report,
    encode_status,
)

GOLDEN = Path(__file__).with_name("golden_report_v1.bin")


def person(i: int = 0, **kw) -> PersonReport:
    base = dict(track=i + 1, xyxy=(10 + i, 20, 40 + i, 90), primary=i % 5, secondary=i % 8,
                conf=(i * 37 % 256) / 255.0, lat_deg=35.6895 + i * 1e-5, lon_deg=139.6917 - i * 1e-5,
                pos_err_m=1.5 + i / 10)
    base.update(kw)
    return PersonReport(**base)


def report(n_people: int = 1, **kw) -> Report:
    base = dict(uav="uav-01", seq=42, stamp_ms=1_700_000_000_123, frame_wh=(960, 544), lat_deg=35.6895,
                lon_deg=139.6917, alt_m=30.5, heading_deg=87.25, gps_fix=True,
                people=tuple(person(i) for i in range(n_people)))
    base.update(kw)
    return Report(**base)


def worst_case(n_people: int) -> Report:
    """The largest encoding the format allows for ``n_people``."""
    p = PersonReport(track=2**32 - 1, xyxy=(0, 0, 65535, 65535), primary=4, secondary=7, conf=1.0,
                     lat_deg=-89.9999999, lon_deg=-179.9999999, pos_err_m=6000.0)
    return Report(uav="u" * 32, seq=2**32 - 1, stamp_ms=2**62, frame_wh=(65535, 65535),
                  lat_deg=-89.9999999, lon_deg=-179.9999999, alt_m=-3276.8, heading_deg=359.99,
                  gps_fix=True, people=(p,) * n_people)


def assert_close(a: Report, b: Report) -> None:
    """Equal up to the wire's quantisation (1e-7 deg, 0.1 m, 0.01 deg, 1/255)."""
    assert (a.uav, a.seq, a.stamp_ms, a.frame_wh, a.gps_fix) == (b.uav, b.seq, b.stamp_ms, b.frame_wh, b.gps_fix)
    for x, y, tol in ((a.lat_deg, b.lat_deg, 6e-8), (a.lon_deg, b.lon_deg, 6e-8), (a.alt_m, b.alt_m, 0.051),
                      (a.heading_deg, b.heading_deg, 0.0051)):
        assert (x is None) == (y is None) and (x is None or abs(x - y) <= tol)
    assert len(a.people) == len(b.people)
    for p, q in zip(a.people, b.people):
        assert (p.track, p.xyxy, p.primary, p.secondary) == (q.track, q.xyxy, q.primary, q.secondary)
        assert abs(p.conf - q.conf) <= 1 / 510 + 1e-12
        for x, y, tol in ((p.lat_deg, q.lat_deg, 6e-8), (p.lon_deg, q.lon_deg, 6e-8), (p.pos_err_m, q.pos_err_m, 0.051)):
            assert (x is None) == (y is None) and (x is None or abs(x - y) <= tol)


@pytest.mark.parametrize(
    "r",
    [
        report(0),
        report(1),
        report(4),
        report(16),
        report(2, lat_deg=None, lon_deg=None, alt_m=None, heading_deg=None, gps_fix=False),
        report(1, people=(person(0, lat_deg=None, lon_deg=None, pos_err_m=None, primary=None, secondary=None),)),
        report(1, people=(person(0, xyxy=(0, 0, 0, 0), conf=0.0),)),
        report(1, people=(person(0, xyxy=(960, 544, 960, 544), conf=1.0),)),
        report(1, lat_deg=90.0, lon_deg=-180.0, alt_m=-3276.8, heading_deg=0.0, seq=0, stamp_ms=0),
        report(1, lat_deg=-90.0, lon_deg=180.0, alt_m=3276.7, heading_deg=359.994, seq=2**32 - 1),
        worst_case(16),
    ],
    ids=["0", "1", "4", "16", "no-pose", "no-person-pos", "empty-box", "corner-box", "min", "max", "worst"],
)
def test_round_trip(r: Report) -> None:
    data = encode_report(r)
    back = decode_report(data)
    assert_close(back, r)
    assert encode_report(back) == data  # the decoded values are exactly representable


def test_heading_wraps_into_0_360() -> None:
    assert decode_report(encode_report(report(0, heading_deg=-90.0))).heading_deg == 270.0
    assert decode_report(encode_report(report(0, heading_deg=359.999))).heading_deg == 0.0


def test_pos_err_saturates() -> None:
    r = report(1, people=(person(0, pos_err_m=1e6),))
    assert decode_report(encode_report(r)).people[0].pos_err_m == 6553.4


@pytest.mark.parametrize("n_people, budget", [(0, 100), (1, 100), (16, 500)])
def test_size_budget(n_people: int, budget: int) -> None:
    assert len(encode_report(worst_case(n_people))) <= budget
    assert len(encode_report(report(n_people))) <= budget


def test_person_record_size() -> None:
    assert PERSON_RECORD.size == 25
    assert len(encode_report(report(5))) - len(encode_report(report(4))) == 25


def golden_report() -> Report:
    return Report(uav="uav-7", seq=1234, stamp_ms=1_717_171_717_171, frame_wh=(960, 544), lat_deg=35.6895,
                  lon_deg=139.6917, alt_m=42.3, heading_deg=271.5, gps_fix=True,
                  people=(PersonReport(7, (100, 200, 120, 260), 4, 7, 200 / 255, 35.6896, 139.6918, 3.2),
                          PersonReport(8, (0, 0, 960, 544), None, None, 1.0, None, None, None)))


def test_golden_bytes() -> None:
    golden = GOLDEN.read_bytes()
    assert encode_report(golden_report()) == golden, "the wire format changed: bump REPORT_VERSION"
    assert decode_report(golden) == golden_report()


def _patch(field: int, value) -> bytes:
    msg = msgpack.unpackb(encode_report(report(1)))
    msg[field] = value
    return msgpack.packb(msg, use_bin_type=True)


def _person_bytes(**kw) -> bytes:
    fields = dict(track=1, x0=10, y0=20, x1=30, y1=40, primary=1, secondary=2, conf=128, lat=1, lon=1, err=5)
    fields.update(kw)
    return PERSON_RECORD.pack(*fields.values())


@pytest.mark.parametrize(
    "data, expected",
    [
        (b"", "undecodable"),
        (b"\xc1", "undecodable"),
        (encode_report(report(1))[:-3], "undecodable"),
        (encode_report(report(1)) + b"\x00", "undecodable"),
        (msgpack.packb({"a": 1}), "as a msgpack array"),
        (msgpack.packb([]), "int version"),
        (msgpack.packb(["1"]), "int version"),
        (_patch(0, 2), "version 1, got 2"),
        (msgpack.packb([1, "uav"]), "of 12 or 13 fields, got 2"),
        (_patch(1, "UAV"), "uav id"),
        (_patch(1, "a/b"), "uav id"),
        (_patch(1, "*"), "uav id"),
        (_patch(1, ""), "uav id"),
        (_patch(1, 5), "uav id as str"),
        (_patch(2, -1), "seq in"),
        (_patch(2, 1.5), "seq as int, got float"),
        (_patch(2, True), "seq as int, got bool"),
        (_patch(3, None), "stamp_ms as int"),
        (_patch(4, 0), "frame width in"),
        (_patch(6, 900_000_001), "lat_e7 in"),
        (_patch(7, -1_800_000_001), "lon_e7 in"),
        (_patch(6, None), "both known or both unknown"),
        (_patch(6, float("nan")), "lat_e7 as int, got float"),
        (_patch(8, 40000), "alt_dm in"),
        (_patch(9, 36000), "heading_cdeg in"),
        (_patch(10, 1), "gps_fix as bool"),
        (_patch(11, "people"), "people as bin"),
        (_patch(11, b"\x00" * 24), "multiple of 25"),
        (_patch(11, _person_bytes(x0=31)), "x0 <= x1"),
        (_patch(11, _person_bytes(x1=961)), "<= 960"),
        (_patch(11, _person_bytes(y1=545)), "<= 544"),
        (_patch(11, _person_bytes(primary=5)), "primary in"),
        (_patch(11, _person_bytes(secondary=8)), "secondary in"),
        (_patch(11, _person_bytes(lat=-(2**31))), "both known or both unknown"),
        (_patch(11, _person_bytes(lat=900_000_001)), "lat_e7 in"),
        (msgpack.packb([1] * 12 + [msgpack.ExtType(1, b"x")]), "undecodable"),
        (b"\x00" * 70_000, "at most 65536 bytes"),
        ("not bytes", "as bytes"),
    ],
)
def test_decode_errors(data, expected: str) -> None:
    with pytest.raises(ReportDecodeError, match=expected.replace("*", r"\*")):
        decode_report(data)


def test_decode_accepts_memoryview() -> None:
    data = encode_report(report(2))
    assert decode_report(memoryview(data)) == decode_report(data)


@pytest.mark.parametrize(
    "r, expected",
    [
        (report(0, uav="Bad"), "uav id"),
        (report(0, seq=-1), "seq in"),
        (report(0, seq=2**32), "seq in"),
        (report(0, frame_wh=(0, 10)), "frame width"),
        (report(0, lat_deg=None), "both set or both None"),
        (report(0, lat_deg=float("nan")), "finite"),
        (report(0, lon_deg=181.0), "lon_deg in"),
        (report(0, alt_m=5000.0), "alt_m"),
        (report(0, gps_fix=1), "gps_fix as bool"),
        (report(1, people=(person(0, xyxy=(10, 0, 5, 5)),)), "x1 in"),
        (report(1, people=(person(0, xyxy=(0, 0, 961, 5)),)), "x1 in"),
        (report(1, people=(person(0, xyxy=(0.5, 0, 5, 5)),)), "x0 as int"),
        (report(1, people=(person(0, conf=1.5),)), "conf in"),
        (report(1, people=(person(0, primary=5),)), "primary in"),
        (report(1, people=(person(0, secondary=-1),)), "secondary in"),
        (report(1, people=(person(0, lat_deg=float("nan")),)), "finite"),
        (report(1, people=(person(0, pos_err_m=-1.0),)), "pos_err_m >= 0"),
        (report(1, people=(person(0, track=-1),)), "track in"),
        (report(1, people=("x",)), "PersonReport"),
        ("report", "expected Report"),
    ],
)
def test_encode_errors(r, expected: str) -> None:
    with pytest.raises(ReportEncodeError, match=expected):
        encode_report(r)


def test_encode_accepts_numpy_scalars() -> None:
    np = pytest.importorskip("numpy")
    p = person(0, xyxy=tuple(np.int64(v) for v in (1, 2, 3, 4)), conf=np.float32(0.5), track=np.int32(3))
    back = decode_report(encode_report(report(1, people=(p,), lat_deg=np.float64(35.0))))
    assert back.people[0].xyxy == (1, 2, 3, 4) and back.people[0].track == 3


@pytest.mark.parametrize(
    "xyxy, expected",
    [((-5.2, 3.6, 970.0, 600.0), (0, 4, 960, 544)), ((30.4, 40.6, 10.0, 20.0), (10, 20, 30, 41)), ((0, 0, 0, 0), (0, 0, 0, 0))],
)
def test_clip_xyxy(xyxy, expected) -> None:
    assert clip_xyxy(xyxy, (960, 544)) == expected


def test_clip_xyxy_rejects_nan() -> None:
    with pytest.raises(ReportEncodeError):
        clip_xyxy((float("nan"), 0, 1, 1), (960, 544))


def test_fuzz_only_report_decode_error() -> None:
    rng = random.Random(1234)
    valid = [encode_report(report(n)) for n in (0, 1, 4)] + [encode_status(status()), encode_alert(alert())]
    decoders = (decode_report, decode_status, decode_alert)
    accepted = 0
    for i in range(3000):
        if i % 3 == 0:
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 80)))
        else:
            data = bytearray(rng.choice(valid))
            for _ in range(rng.randrange(1, 4)):
                data[rng.randrange(len(data))] = rng.randrange(256)
            if i % 7 == 0:
                data = data[: rng.randrange(len(data) + 1)]
            data = bytes(data)
        for decode in decoders:
            try:
                decode(data)
                accepted += 1
            except ReportDecodeError:
                pass
    assert accepted > 0  # some mutations stay valid: the fuzzer does reach the field checks


def status(**kw) -> Status:
    base = dict(uav="uav-01", seq=5, stamp_ms=1_700_000_000_000, fps=7.25, frames_dropped=3, camera_ok=True,
                gps_fix=False, link_ok=True, model_id="poinet-w0.5-deadbeef", queue_depth=2)
    base.update(kw)
    return Status(**base)


def alert(**kw) -> Alert:
    base = dict(id="casualty-uav-01-7-1700000000000", type="possible_casualty", uav="uav-01",
                stamp_ms=1_700_000_000_000, message="person 7 lying for 30 s", lat_deg=35.6895, lon_deg=139.6917,
                track=7, extra={"lying_s": 30.5, "n_uavs": 1, "zone": "river", "confirmed": False, "x": None})
    base.update(kw)
    return Alert(**base)


@pytest.mark.parametrize("s", [status(), status(fps=0.0, frames_dropped=0, queue_depth=0, model_id="")])
def test_status_round_trip(s: Status) -> None:
    assert decode_status(encode_status(s)) == s


@pytest.mark.parametrize("a", [alert(), alert(uav=None, lat_deg=None, lon_deg=None, track=None, extra={})])
def test_alert_round_trip(a: Alert) -> None:
    back = decode_alert(encode_alert(a))
    assert (back.id, back.type, back.uav, back.track, back.extra) == (a.id, a.type, a.uav, a.track, dict(a.extra))
    assert back.lat_deg == a.lat_deg and back.lon_deg == a.lon_deg


@pytest.mark.parametrize(
    "a, expected",
    [
        (alert(id="a/b"), "alert id"),
        (alert(type="Bad Type"), "alert type"),
        (alert(extra={"k": [1, 2]}), "extra"),
        (alert(extra={"k": float("inf")}), "finite"),
        (alert(extra={str(i): i for i in range(17)}), "at most 16"),
        (alert(message="x" * 501), "at most 500"),
        (alert(lat_deg=None), "both set or both None"),
    ],
)
def test_alert_encode_errors(a: Alert, expected: str) -> None:
    with pytest.raises(ReportEncodeError, match=expected):
        encode_alert(a)


@pytest.mark.parametrize(
    "data, decode, expected",
    [
        (b"", decode_status, "undecodable"),
        (encode_report(report(0)), decode_status, "of 11 or 14 or 15 or 16 fields"),
        (encode_status(status()), decode_report, "of 12 or 13 fields"),
        (encode_status(status()), decode_alert, "of 10 fields"),
        (msgpack.packb([1, "a", "t", None, 0, "m", None, None, None, {"k": float("nan")}]), decode_alert, "finite"),
        (msgpack.packb([1, "a", "t", None, 0, "m", None, None, None, {1: 2}]), decode_alert, "undecodable"),
        (msgpack.packb([1, "a", "t", None, 0, "m", None, None, None, []]), decode_alert, "extra as a map"),
        (msgpack.packb([1, "u", 0, 0, -5, 0, True, True, True, "m", 0]), decode_status, "fps_cHz in"),
    ],
)
def test_status_alert_decode_errors(data: bytes, decode, expected: str) -> None:
    with pytest.raises(ReportDecodeError, match=expected):
        decode(data)


def test_person_record_is_little_endian() -> None:
    rec = encode_report(report(1, people=(person(0, track=0x01020304),)))[-PERSON_RECORD.size:]
    assert struct.unpack_from("<I", rec)[0] == 0x01020304 and rec[:4] == b"\x04\x03\x02\x01"


# -- the optional boot id (report) and store-and-forward fields (status) ----------------------


@pytest.mark.parametrize("boot", [0, 1, 2**32 - 1])
def test_report_boot_round_trip(boot: int) -> None:
    r = report(2, boot=boot)
    data = encode_report(r)
    assert len(data) - len(encode_report(report(2))) <= 5  # the field's cost
    assert decode_report(data).boot == boot
    assert decode_report(encode_report(report(2))).boot is None  # the 12-field form stays valid


def test_report_boot_typical_within_budget() -> None:
    assert len(encode_report(report(1, boot=2**32 - 1))) <= 100


@pytest.mark.parametrize("boot, expected", [(-1, "boot in"), (2**32, "boot in"), (1.5, "boot as int"), (True, "boot as int")])
def test_report_boot_encode_errors(boot, expected: str) -> None:
    with pytest.raises(ReportEncodeError, match=expected):
        encode_report(report(0, boot=boot))


@pytest.mark.parametrize("value, expected", [(-1, "boot in"), (2**32, "boot in"), ("x", "boot as int"), (None, "boot as int")])
def test_report_boot_decode_errors(value, expected: str) -> None:
    fields = msgpack.unpackb(encode_report(report(0)), raw=False)
    with pytest.raises(ReportDecodeError, match=expected):
        decode_report(msgpack.packb([*fields, value], use_bin_type=True))


@pytest.mark.parametrize("kw", [dict(boot=7, backlog=0, matched=True), dict(boot=None, backlog=12, matched=False),
                                dict(boot=2**32 - 1, backlog=None, matched=None)])
def test_status_extended_round_trip(kw) -> None:
    s = status(**kw)
    data = encode_status(s)
    assert len(msgpack.unpackb(data, raw=False)) == 14
    assert decode_status(data) == s
    assert len(msgpack.unpackb(encode_status(status()), raw=False)) == 11


@pytest.mark.parametrize("tail, expected", [([1, 2, "yes"], "matched as bool"), ([1, -2, True], "backlog in"),
                                             ([2**32, 0, True], "boot in")])
def test_status_extended_decode_errors(tail, expected: str) -> None:
    fields = msgpack.unpackb(encode_status(status()), raw=False)
    with pytest.raises(ReportDecodeError, match=expected):
        decode_status(msgpack.packb([*fields, *tail], use_bin_type=True))


@pytest.mark.parametrize("kw, n_fields", [(dict(battery_pct=87), 15), (dict(boot=3, battery_pct=0), 15), (dict(battery_pct=100), 15),
                                          (dict(battery_pct=None, boot=3), 14)])
def test_status_battery_round_trip(kw, n_fields) -> None:
    s = status(**kw)
    data = encode_status(s)
    assert len(msgpack.unpackb(data, raw=False)) == n_fields
    assert decode_status(data) == s


@pytest.mark.parametrize("value, expected", [(101, "battery_pct in"), (-1, "battery_pct in"), ("x", "battery_pct as int")])
def test_status_battery_decode_errors(value, expected: str) -> None:
    fields = msgpack.unpackb(encode_status(status(boot=1)), raw=False)
    with pytest.raises(ReportDecodeError, match=expected):
        decode_status(msgpack.packb([*fields, value], use_bin_type=True))
    with pytest.raises(ReportEncodeError):
        encode_status(status(battery_pct=101))


def test_status_footprint_round_trip_and_errors() -> None:
    corners = ((12.3, -20.0), (12.3, 20.0), (-8.5, 14.2), (-8.5, -14.2))
    for kw in (dict(footprint_m=corners), dict(footprint_m=corners, battery_pct=50, boot=9)):
        data = encode_status(status(**kw))
        assert len(msgpack.unpackb(data, raw=False)) == 16
        assert decode_status(data) == status(**kw)
    for bad in (((1, 2),), ((1, 2, 3),) * 4, ((float("nan"), 0),) * 4, ((4000.0, 0),) * 4):
        with pytest.raises(ReportEncodeError):
            encode_status(status(footprint_m=bad))
    fields = msgpack.unpackb(encode_status(status(boot=1)), raw=False)
    for tail, expected in (([None, [1] * 7], "footprint_dm as 8 ints"), ([None, "x"], "footprint_dm as 8 ints"),
                           ([None, [40000] * 8], "footprint_dm in")):
        with pytest.raises(ReportDecodeError, match=expected):
            decode_status(msgpack.packb([*fields, *tail], use_bin_type=True))
    assert decode_status(msgpack.packb([*fields, None, None], use_bin_type=True)).footprint_m is None
