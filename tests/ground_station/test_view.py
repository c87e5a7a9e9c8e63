"""Text views: the rendered screen and the plain / JSON event printers."""

from __future__ import annotations

import io
import json

from common.report import Alert
from ground_station.fleet import LYING, FleetState
from ground_station.view import JsonLogView, PlainView, TtyView, render
from tests.ground_station.doubles_link import T0_MS, person, report, status


def snapshot(with_people: bool = True):
    fleet = FleetState()
    fleet.apply_report(report("u1", seq=0, people=[person(2, primary=LYING), person(3, lat_deg=None)] if with_people else []), T0_MS)
    fleet.apply_status(status("u1"), T0_MS)
    fleet.set_alive("u1", True, T0_MS)
    fleet.set_alive("u2", False, T0_MS)
    return fleet.snapshot(T0_MS + 500)


ALERT = Alert(id="lost-abc", type="uav_lost", uav="u2", stamp_ms=T0_MS, message="UAV u2 lost")


def test_render_empty_and_full() -> None:
    empty = render(FleetState().snapshot(T0_MS), {}, [])
    assert "uavs 0" in empty[0] and empty[-1] == "  (none)"
    lines = render(snapshot(), {"reports": 1, "alerts": 1}, [ALERT])
    text = "\n".join(lines)
    assert "u1" in text and "LOST" in text and "u1/2" in text and "Lying/none" in text and "UAV u2 lost" in text


def test_header_says_when_no_router_is_connected() -> None:
    snap = FleetState().snapshot(T0_MS)
    assert "NO ROUTER" in render(snap, {"link_ok": False}, [])[0]
    for stats in ({"link_ok": True}, {"link_ok": None}, {}):  # connected, or not a Zenoh link
        assert "NO ROUTER" not in render(snap, stats, [])[0]


def test_plain_view_prints_changes_once() -> None:
    out = io.StringIO()
    view = PlainView(out, summary_every_s=3600)
    view.update(snapshot(), {"alerts": 1}, [ALERT])
    view.update(snapshot(), {"alerts": 1}, [ALERT])
    text = out.getvalue()
    assert text.count("ALERT") == 1 and text.count("uav u2 LOST") == 1 and text.count("uav u1 up") == 1
    view.update(snapshot(), {"alerts": 1}, [ALERT], final=True)
    assert "ground station" in out.getvalue()


def test_json_log_view() -> None:
    out = io.StringIO()
    JsonLogView(out).update(snapshot(False), {"alerts": 1, "reports": 1}, [ALERT], final=True)
    objs = [json.loads(line) for line in out.getvalue().splitlines()]
    assert [o["kind"] for o in objs] == ["uav", "uav", "alert", "stats"]
    assert objs[2]["type"] == "uav_lost" and objs[3]["reports"] == 1


def test_tty_view_rate_limited() -> None:
    out = io.StringIO()
    view = TtyView(out, refresh_s=3600)
    view.update(snapshot(), {}, [])
    view.update(snapshot(), {}, [])
    assert out.getvalue().count("\x1b[2J") == 1


def test_health_only_from_a_fresh_status() -> None:
    fleet = FleetState()
    fleet.apply_report(report("u1", seq=0), T0_MS)
    fleet.apply_status(status("u1"), T0_MS)  # fps 5.0, camera ok
    fleet.set_alive("u1", True, T0_MS)
    row = lambda snap: next(line for line in render(snap, {}, []) if line.startswith("u1 "))  # noqa: E731
    assert " 5.0 " in row(fleet.snapshot(T0_MS + 1000)) and " ok" in row(fleet.snapshot(T0_MS + 1000))
    assert " 5.0 " not in row(fleet.snapshot(T0_MS + 10_000))  # the status is 10 s old
    fleet.set_alive("u1", False, T0_MS + 1500)  # stopped: no last fps shown as now
    assert " 5.0 " not in row(fleet.snapshot(T0_MS + 2000)) and " ok" not in row(fleet.snapshot(T0_MS + 2000))
