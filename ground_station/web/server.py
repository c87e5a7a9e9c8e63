"""The operator's page: an aiohttp server in its own thread beside the ground station's loop.

    web = WebServer(host, port, basemap=None, query=link.query, submit=gs.submit).start()
    web.publish(snapshot, alerts, acks, router_link)     # from the loop, every tick (cheap)
    web.close()

Routes:

| route | what |
|---|---|
| ``GET /`` | the page (static/index.html; assets under ``/static/``, Leaflet vendored) |
| ``GET /api/state`` | JSON: ``uavs``, ``people``, ``alerts`` (+ ``now_ms``, ``ground_station``, ``zones``) |
| ``GET /api/events`` | server-sent events: the same JSON each time the loop publishes (every tick) |
| ``POST /api/alerts/<id>/ack`` | acknowledge an alert (stored in SQLite, published on ``fleet/alerts/<id>/ack``) |
| ``GET /api/crop/<uav>/<track>`` | a JPEG crop of one tracked person, asked of that UAV (``fleet/<uav>/crop``) |
| ``GET /api/export.geojson``, ``/api/export.kml`` | people and alerts (QGroundControl and Google Earth open KML) |
| ``GET /api/basemap`` | the base map to draw: ``{"kind": "grid"}``, an image with bounds, or tiles |

The loop only hands its frozen snapshot over (``publish``: one call into the server's event
loop); the JSON is built in the server's thread, so the page never slows the ingest. Work that
touches the store (an acknowledgement) goes back to the loop through ``submit``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import logging
import re
import socket
import sqlite3
import threading
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from aiohttp import web

from common import keys
from common.errors import ConfigError, KeyExprError
from common.report import Alert, AlertAck
from ground_station.fleet import FleetSnapshot
from ground_station.web.basemap import Basemap, ImageBasemap, TilesBasemap
from ground_station.web.state import PageState, geojson, kml, router_link

log = logging.getLogger("ground_station.web")

STATIC = Path(__file__).resolve().parent / "static"
ACK_TIMEOUT_S = 5.0
CROP_TIMEOUT_S = 3.0
MAX_CROP_BYTES = 64 * 1024
_TRACK_RE = re.compile(r"[0-9]{1,7}")


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (port 0: any free one), else ConfigError."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"expected --http HOST:PORT (e.g. 127.0.0.1:8080), got {text!r}")
    return host, int(port)


class WebServer:
    """The page's HTTP server; every method but the handlers runs in the caller's thread."""

    def __init__(self, host: str, port: int, *, basemap: Basemap | None = None,
                 query: Callable[[str, str, float], tuple[bytes | None, str | None]] | None = None,
                 submit: Callable[[Callable], None] | None = None, station: str = "ground-station", zones=()):
        self.host, self.port = host, port
        self.zones = [{"name": z.name, "polygon": [list(v) for v in z.polygon]} for z in zones]  # the alert rules' zones
        self.basemap = basemap
        self.query = query
        self.submit = submit
        self.station = station[:32] or "ground-station"
        self.page = PageState()
        self.state: dict = {"now_ms": 0, "ground_station": {"router_link": "waiting"}, "uavs": [], "people": [], "alerts": []}
        self.state_text = json.dumps(self.state)
        self.publishes = 0
        self._clients: set[asyncio.Queue] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner: web.AppRunner | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stopped: asyncio.Event | None = None
        self._tiles_db: sqlite3.Connection | None = None
        self._link = None
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=4, thread_name_prefix="web-query")

    # -- life -----------------------------------------------------------------------------

    def start(self, timeout_s: float = 10.0) -> WebServer:
        """Listen (ConfigError if HOST:PORT cannot be bound); returns once it accepts connections."""
        self._thread = threading.Thread(target=self._serve, name="web", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise ConfigError(f"expected the page's server to listen on {self.host}:{self.port} within {timeout_s:g} s")
        if self._error is not None:
            err = self._error
            self._thread.join(2)
            raise ConfigError(f"cannot listen on {self.host}:{self.port} (--http): {getattr(err, 'strerror', None) or err}")
        return self

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def _serve(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(self._main())
        finally:
            loop.close()

    async def _main(self) -> None:
        self._stopped = asyncio.Event()
        try:
            if isinstance(self.basemap, TilesBasemap):
                self._tiles_db = sqlite3.connect(f"file:{self.basemap.path}?mode=ro", uri=True, check_same_thread=False)
            self._runner = web.AppRunner(self.app(), access_log=None, handle_signals=False, shutdown_timeout=2.0)
            await self._runner.setup()
            site = web.TCPSite(self._runner, self.host, self.port, reuse_address=True)
            await site.start()
            sockets = [s for s in getattr(site._server, "sockets", ()) or ()]  # the bound port (for port 0)
            if sockets:
                self.port = sockets[0].getsockname()[1]
        except (OSError, socket.gaierror) as exc:
            self._error = exc
            self._ready.set()
            if self._runner is not None:
                await self._runner.cleanup()
            return
        self._ready.set()
        await self._stopped.wait()
        for q in list(self._clients):  # each open event stream ends after what it has
            if q.full():
                q.get_nowait()
            q.put_nowait(None)
        await self._runner.cleanup()
        if self._tiles_db is not None:
            self._tiles_db.close()

    def close(self) -> None:
        loop, stopped = self._loop, self._stopped
        if loop is not None and stopped is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(stopped.set)
            except RuntimeError:  # the loop closed meanwhile
                pass
        if self._thread is not None:
            self._thread.join(10)
        self._pool.shutdown(wait=False, cancel_futures=True)

    def __enter__(self) -> WebServer:
        return self.start()

    def __exit__(self, *_exc) -> None:
        self.close()

    # -- from the ground station's loop ------------------------------------------------------

    def attach(self, gs, link) -> None:
        """Serve this ground station (``GroundStation``) and ask the UAVs through its ``link``."""
        self.submit = gs.submit
        self.query = getattr(link, "query", None)
        self._link = link

    def publish_from(self, gs) -> None:
        """``publish`` a ``GroundStation``'s current state (its snapshot, recent alerts, acks, link)."""
        snap = gs.snapshot
        self.publish(snap, gs.recent_alerts, gs.acks, router_link(self._link, snap),
                     {"router_link_since_ms": getattr(snap, "router_link_since_ms", None)})

    def publish(self, snap: FleetSnapshot, alerts: Sequence[Alert], acks: Mapping[str, AlertAck], router_link: str,
                extra: Mapping | None = None) -> None:
        """Hand the loop's latest state over (the snapshot is frozen; the lists are copied)."""
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        args = (snap, tuple(alerts), dict(acks), router_link, dict(extra or {}))
        try:
            loop.call_soon_threadsafe(self._update, *args)
        except RuntimeError:  # closing
            pass

    def _update(self, snap, alerts, acks, router_link, extra) -> None:
        self.state = self.page.build(snap, alerts, acks, router_link, {"station": self.station, **extra})
        self.state["zones"] = self.zones
        self.state_text = json.dumps(self.state, separators=(",", ":"))
        self.publishes += 1
        for q in self._clients:
            if q.full():  # a slow client gets the newest state only
                q.get_nowait()
            q.put_nowait(self.state_text)

    # -- the app --------------------------------------------------------------------------

    def app(self) -> web.Application:
        app = web.Application(client_max_size=64 * 1024)
        app.router.add_get("/", self._index)
        app.router.add_get("/api/state", self._state)
        app.router.add_get("/api/events", self._events)
        app.router.add_post("/api/alerts/{alert_id}/ack", self._ack)
        app.router.add_get("/api/crop/{uav}/{track}", self._crop)
        app.router.add_get("/api/export.geojson", self._geojson)
        app.router.add_get("/api/export.kml", self._kml)
        app.router.add_get("/api/basemap", self._basemap_info)
        app.router.add_get("/basemap/image", self._basemap_image)
        app.router.add_get("/tiles/{z}/{x}/{y}", self._tile)
        app.router.add_static("/static/", STATIC, follow_symlinks=False)
        return app

    async def _index(self, _request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    async def _state(self, _request: web.Request) -> web.Response:
        return web.Response(text=self.state_text, content_type="application/json", headers={"Cache-Control": "no-store"})

    async def _events(self, request: web.Request) -> web.StreamResponse:
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-store",
                                           "X-Accel-Buffering": "no"})
        await resp.prepare(request)
        q: asyncio.Queue = asyncio.Queue(maxsize=1)
        q.put_nowait(self.state_text)
        self._clients.add(q)
        try:
            while True:
                try:
                    text = await asyncio.wait_for(q.get(), timeout=15.0)
                except TimeoutError:
                    await resp.write(b": keep-alive\n\n")
                    continue
                if text is None:
                    break
                await resp.write(b"data: " + text.encode() + b"\n\n")
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        finally:
            self._clients.discard(q)
        return resp

    async def _ack(self, request: web.Request) -> web.Response:
        alert_id = request.match_info["alert_id"]
        try:
            keys.validate_alert_id(alert_id)
        except KeyExprError as exc:
            return web.json_response({"error": str(exc)}, status=400)
        if self.submit is None:
            return web.json_response({"error": "this server cannot acknowledge alerts"}, status=503)
        loop = asyncio.get_running_loop()
        done: asyncio.Future = loop.create_future()

        def call(gs) -> None:  # in the ground station's loop
            try:
                result = gs.acknowledge(alert_id, self.station)
            except Exception as exc:  # noqa: BLE001 - told to the page, the loop goes on
                log.warning("acknowledging %s failed: %s", alert_id, exc)
                result = exc
            loop.call_soon_threadsafe(lambda: done.done() or done.set_result(result))

        self.submit(call)
        try:
            ack = await asyncio.wait_for(done, ACK_TIMEOUT_S)
        except TimeoutError:
            return web.json_response({"error": f"the ground station did not answer within {ACK_TIMEOUT_S:g} s"}, status=503)
        if isinstance(ack, Exception):
            return web.json_response({"error": f"cannot acknowledge {alert_id}: {ack}"}, status=500)
        if ack is None:
            return web.json_response({"error": f"expected the id of a stored alert, got {alert_id!r}"}, status=404)
        return web.json_response({"id": ack.alert_id, "acked": True, "acked_ms": ack.stamp_ms, "acked_by": ack.by})

    async def _crop(self, request: web.Request) -> web.Response:
        uav, track = request.match_info["uav"], request.match_info["track"]
        try:
            key = keys.crop_key(uav)
        except KeyExprError as exc:
            return web.json_response({"error": str(exc)}, status=400)
        if not _TRACK_RE.fullmatch(track):
            return web.json_response({"error": f"expected a track number, got {track!r}"}, status=400)
        if self.query is None:
            return web.json_response({"error": "this server cannot ask the UAVs"}, status=503)
        loop = asyncio.get_running_loop()
        try:
            payload, why = await loop.run_in_executor(self._pool, self.query, key, f"track={int(track)}", CROP_TIMEOUT_S)
        except Exception as exc:  # noqa: BLE001 - one line to the page and the log, the server goes on
            log.warning("crop query %s failed: %s", key, exc)
            return web.json_response({"error": f"cannot ask {uav} for a crop: {exc}"}, status=502)
        if payload is None:
            status = 504 if why and why.startswith("no reply") else 404
            return web.json_response({"error": f"no crop of {uav}/{track}: {why}"}, status=status)
        if len(payload) > MAX_CROP_BYTES or payload[:2] != b"\xff\xd8":
            return web.json_response({"error": f"expected a JPEG crop of at most {MAX_CROP_BYTES} bytes from {uav}, "
                                               f"got {len(payload)} bytes"}, status=502)
        return web.Response(body=payload, content_type="image/jpeg", headers={"Cache-Control": "no-store"})

    async def _geojson(self, _request: web.Request) -> web.Response:
        return web.Response(text=json.dumps(geojson(self.state)), content_type="application/geo+json",
                            headers={"Content-Disposition": 'attachment; filename="fleet.geojson"'})

    async def _kml(self, _request: web.Request) -> web.Response:
        return web.Response(text=kml(self.state), content_type="application/vnd.google-earth.kml+xml",
                            headers={"Content-Disposition": 'attachment; filename="fleet.kml"'})

    async def _basemap_info(self, _request: web.Request) -> web.Response:
        return web.json_response(self.basemap.info() if self.basemap is not None else {"kind": "grid"})

    async def _basemap_image(self, _request: web.Request) -> web.StreamResponse:
        if not isinstance(self.basemap, ImageBasemap):
            raise web.HTTPNotFound()
        return web.FileResponse(self.basemap.path, headers={"Content-Type": self.basemap.content_type})

    async def _tile(self, request: web.Request) -> web.Response:
        if not isinstance(self.basemap, TilesBasemap) or self._tiles_db is None:
            raise web.HTTPNotFound()
        try:
            z, x, y = (int(request.match_info[k].split(".")[0]) for k in ("z", "x", "y"))
        except ValueError:
            raise web.HTTPBadRequest(text="expected /tiles/Z/X/Y with integers") from None
        data = self.basemap.tile(self._tiles_db, z, x, y)
        if data is None:
            raise web.HTTPNotFound()
        return web.Response(body=data, content_type=self.basemap.content_type, headers={"Cache-Control": "max-age=3600"})
