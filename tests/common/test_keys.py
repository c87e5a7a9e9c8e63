"""Key expressions and id validation."""

from __future__ import annotations

import pytest

from common import keys
from common.errors import KeyExprError


@pytest.mark.parametrize(
    "uav, ok",
    [
        ("", False),
        ("uav-01", True),
        ("a", True),
        ("drone_7", True),
        ("a" * 32, True),
        ("a" * 33, False),
        ("UAV", False),
        ("uav/1", False),
        ("*", False),
        ("**", False),
        ("$uav", False),
        ("uav 1", False),
        ("uäv", False),
        ("alerts", False),  # reserved: fleet/alerts/* must never read as a UAV
        (None, False),
        (7, False),
    ],
)
def test_validate_uav_id(uav, ok: bool) -> None:
    if ok:
        assert keys.validate_uav_id(uav) == uav
    else:
        with pytest.raises(KeyExprError, match="expected"):
            keys.validate_uav_id(uav)


@pytest.mark.parametrize(
    "make, expected",
    [
        (keys.report_key, "fleet/u1/report"),
        (keys.status_key, "fleet/u1/status"),
        (keys.alive_key, "fleet/u1/alive"),
        (keys.latest_key, "fleet/u1/latest"),
        (keys.uav_prefix, "fleet/u1/**"),
    ],
)
def test_uav_keys(make, expected: str) -> None:
    assert make("u1") == expected
    with pytest.raises(KeyExprError):
        make("u*")


def test_alert_key() -> None:
    assert keys.alert_key("zone-u1-3") == "fleet/alerts/zone-u1-3"
    assert keys.parse_alert_id("fleet/alerts/zone-u1-3") == "zone-u1-3"
    for bad in ("", "a/b", "*"):
        with pytest.raises(KeyExprError):
            keys.alert_key(bad)


@pytest.mark.parametrize(
    "key, expected",
    [
        ("", None),
        ("fleet/u1/report", ("u1", "report")),
        ("fleet/u-2/status", ("u-2", "status")),
        ("fleet/u_3/alive", ("u_3", "alive")),
        ("fleet/u1/latest", ("u1", "latest")),
        ("fleet/u1/other", None),
        ("fleet/alerts/x", None),
        ("fleet/U1/report", None),
        ("other/u1/report", None),
        ("fleet/u1/report/extra", None),
        ("fleet/*/report", None),
    ],
)
def test_parse_uav_key(key: str, expected) -> None:
    if expected is None:
        with pytest.raises(KeyExprError):
            keys.parse_uav_key(key)
    else:
        assert keys.parse_uav_key(key) == expected
        assert keys.parse_uav(key) == expected[0]


def test_wildcards_match_the_keys() -> None:
    import zenoh

    for wildcard, concrete in ((keys.ALL_REPORTS, keys.report_key("a")), (keys.ALL_STATUS, keys.status_key("a")),
                               (keys.ALL_ALIVE, keys.alive_key("a")), (keys.ALL_ALERTS, keys.alert_key("x"))):
        assert zenoh.KeyExpr(wildcard).intersects(zenoh.KeyExpr(concrete))
    assert not zenoh.KeyExpr(keys.ALL_REPORTS).intersects(zenoh.KeyExpr(keys.status_key("a")))
