"""Zenoh key expressions of the fleet (the wire contract, DESIGN.md §2).

| key                     | payload                                   |
|-------------------------|-------------------------------------------|
| ``fleet/<uav>/report``  | Report (common/report.py)                 |
| ``fleet/<uav>/status``  | Status                                    |
| ``fleet/<uav>/alive``   | liveliness token                          |
| ``fleet/<uav>/latest``  | queryable: the UAV's latest encoded report |
| ``fleet/<uav>/crop``    | queryable: a JPEG crop of one tracked person (``track=<n>``) |
| ``fleet/alerts/<id>``   | Alert                                     |
| ``fleet/alerts/<id>/ack`` | AlertAck: an operator acknowledged the alert |

A ``<uav>`` id (and an alert ``<id>``) is one key chunk: 1 to 32 lowercase letters, digits,
``-`` or ``_``. Never ``*``, ``$``, ``/`` or empty, so an id can never widen a subscription.
The id ``alerts`` is reserved: ``fleet/alerts/<id>`` must never be read as a UAV's key.
"""

from __future__ import annotations

import re

from common.errors import KeyExprError

ROOT = "fleet"
ALERTS = "alerts"
MAX_ID_LEN = 32
_ID_RE = re.compile(r"[a-z0-9_-]{1,%d}" % MAX_ID_LEN)
_UAV_SUFFIXES = ("report", "status", "alive", "latest", "crop")

# Wildcards the ground station subscribes to.
ALL_REPORTS = f"{ROOT}/*/report"
ALL_STATUS = f"{ROOT}/*/status"
ALL_ALIVE = f"{ROOT}/*/alive"
ALL_ALERTS = f"{ROOT}/{ALERTS}/*"
ALL_ACKS = f"{ROOT}/{ALERTS}/*/ack"


def _check_id(value: object, what: str) -> str:
    if not isinstance(value, str):
        raise KeyExprError(f"expected {what} as str, got {type(value).__name__}")
    if not _ID_RE.fullmatch(value):
        raise KeyExprError(
            f"expected {what} of 1-{MAX_ID_LEN} characters from [a-z0-9_-], got {value!r}"
        )
    return value


def validate_uav_id(uav: object) -> str:
    """``uav`` if it is a valid UAV id, else KeyExprError."""
    _check_id(uav, "uav id")
    if uav == ALERTS:
        raise KeyExprError(f"expected a uav id other than the reserved {ALERTS!r}, got {uav!r}")
    return uav  # type: ignore[return-value]


def validate_alert_id(alert_id: object) -> str:
    """``alert_id`` if it is a valid alert id (same alphabet as a UAV id), else KeyExprError."""
    return _check_id(alert_id, "alert id")


def report_key(uav: str) -> str:
    return f"{ROOT}/{validate_uav_id(uav)}/report"


def status_key(uav: str) -> str:
    return f"{ROOT}/{validate_uav_id(uav)}/status"


def alive_key(uav: str) -> str:
    return f"{ROOT}/{validate_uav_id(uav)}/alive"


def latest_key(uav: str) -> str:
    return f"{ROOT}/{validate_uav_id(uav)}/latest"


def crop_key(uav: str) -> str:
    return f"{ROOT}/{validate_uav_id(uav)}/crop"


def uav_prefix(uav: str) -> str:
    """``fleet/<uav>/**``: everything one UAV declares (queryables included)."""
    return f"{ROOT}/{validate_uav_id(uav)}/**"


def alert_key(alert_id: str) -> str:
    return f"{ROOT}/{ALERTS}/{validate_alert_id(alert_id)}"


def parse_uav_key(key: object) -> tuple[str, str]:
    """``(uav, suffix)`` of a received ``fleet/<uav>/<suffix>`` key, else KeyExprError.

    ``suffix`` is one of report, status, alive, latest, crop.
    """
    text = str(key)  # zenoh.KeyExpr converts with str()
    parts = text.split("/")
    if len(parts) != 3 or parts[0] != ROOT:
        raise KeyExprError(f"expected a key {ROOT}/<uav>/<suffix>, got {text!r}")
    if parts[2] not in _UAV_SUFFIXES:
        raise KeyExprError(f"expected a key suffix in {_UAV_SUFFIXES}, got {parts[2]!r} in {text!r}")
    return validate_uav_id(parts[1]), parts[2]


def parse_uav(key: object) -> str:
    """The UAV id of a received ``fleet/<uav>/<suffix>`` key, else KeyExprError."""
    return parse_uav_key(key)[0]


def parse_alert_id(key: object) -> str:
    """The alert id of a received ``fleet/alerts/<id>`` key, else KeyExprError."""
    text = str(key)
    parts = text.split("/")
    if len(parts) != 3 or parts[0] != ROOT or parts[1] != ALERTS:
        raise KeyExprError(f"expected a key {ROOT}/{ALERTS}/<id>, got {text!r}")
    return validate_alert_id(parts[2])


def alert_ack_key(alert_id: str) -> str:
    """``fleet/alerts/<id>/ack``: where an acknowledgement of alert ``<id>`` is published."""
    return f"{ROOT}/{ALERTS}/{validate_alert_id(alert_id)}/ack"


def parse_ack_alert_id(key: object) -> str:
    """The alert id of a received ``fleet/alerts/<id>/ack`` key, else KeyExprError."""
    text = str(key)
    parts = text.split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[1] != ALERTS or parts[3] != "ack":
        raise KeyExprError(f"expected a key {ROOT}/{ALERTS}/<id>/ack, got {text!r}")
    return validate_alert_id(parts[2])
