"""The tail's line formats (JSON and readable) and its malformed counting, without a network."""

from __future__ import annotations

import io
import json

import pytest

from common import keys
from common.report import Alert, encode_alert
from ground_station.fleet import LYING
from ground_station.node import Inbound
from ground_station.tail import Tail
from tests.ground_station.doubles_link import T0_MS, person, report, report_msg, status, status_msg

ALERT = Alert(id="cas-1", type="possible_casualty", uav="u1", stamp_ms=T0_MS, message="lying", lat_deg=35.0, lon_deg=139.0, track=2)


def messages() -> list[Inbound]:
    return [
        report_msg(report(seq=4, people=[person(2, primary=LYING), person(3, primary=None, secondary=None, lat_deg=None)])),
        report_msg(report(seq=5, people=[], lat_deg=None, lon_deg=None, alt_m=None)),
        Inbound("alert", keys.alert_key(ALERT.id), encode_alert(ALERT), T0_MS),
        status_msg(status()),
        Inbound("report", "fleet/u1/report", b"junk", T0_MS),
        Inbound("alert", "fleet/alerts/x", b"", T0_MS),
    ]


def test_json_lines() -> None:
    out = io.StringIO()
    tail = Tail(out, as_json=True)
    for msg in messages():
        tail.handle(msg)
    objs = [json.loads(line) for line in out.getvalue().splitlines()]
    assert [o["kind"] for o in objs] == ["report", "report", "alert", "status"]
    first = objs[0]
    assert (first["uav"], first["seq"], first["stamp_ms"], first["lat_deg"], first["alt_m"]) == ("u1", 4, T0_MS, 35.0, 30.0)
    assert first["bytes"] == len(messages()[0].payload)
    assert first["people"][0]["primary"] == "Lying" and first["people"][0]["xyxy"] == [10, 10, 20, 40]
    assert first["people"][1]["primary"] is None and first["people"][1]["secondary"] is None
    assert first["people"][1]["lat_deg"] is None
    assert objs[1]["people"] == [] and objs[1]["lat_deg"] is None
    assert (objs[2]["type"], objs[2]["uav"], objs[2]["track"]) == ("possible_casualty", "u1", 2)
    assert dict(tail.malformed) == {"fleet/u1/report": 1, "fleet/alerts/x": 1}


@pytest.mark.parametrize("index, expected", [(0, "report u1 #4 2 people (1 ?, 1 Lying) @35.000000,139.000000 alt 30.0 m"),
                                             (1, "report u1 #5 0 people @?"), (2, "ALERT"), (3, "status u1 #0 fps 5.0")])
def test_readable_lines(index: int, expected: str) -> None:
    out = io.StringIO()
    Tail(out, as_json=False).handle(messages()[index])
    assert out.getvalue().startswith(expected) or expected in out.getvalue()
