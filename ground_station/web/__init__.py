"""The operator's web page of the ground station (``ground-station --http HOST:PORT``)."""

from __future__ import annotations

from pathlib import Path

from common.errors import ConfigError


def start_web(http: str | None, basemap: Path | None, basemap_bounds: str | None, zones=()):
    """The page's server for the ground station's flags, listening; ConfigError (one line) on a
    bad flag, an unreadable base map or an address that cannot be bound."""
    from ground_station.web.basemap import load_basemap, parse_bounds
    from ground_station.web.server import WebServer, parse_listen

    if http is None:
        raise ConfigError("expected --http HOST:PORT with --basemap / --basemap-bounds, got no --http")
    host, port = parse_listen(http)
    if basemap_bounds is not None and basemap is None:
        raise ConfigError("expected --basemap FILE with --basemap-bounds, got no --basemap")
    bm = None if basemap is None else load_basemap(basemap, None if basemap_bounds is None else parse_bounds(basemap_bounds))
    return WebServer(host, port, basemap=bm, zones=zones).start()
