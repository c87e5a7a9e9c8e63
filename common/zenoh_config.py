"""Build a ``zenoh.Config`` for the fleet's sessions (agent, ground station, field-router).

``ZenohSettings`` is a plain frozen dataclass; ``settings_json5(settings)`` turns it into the
(key, json5 value) pairs inserted with ``Config.insert_json5`` (pure, testable without a
network); ``build_config(settings)`` makes the ``zenoh.Config`` (zenoh is imported there only).

Keys used (eclipse-zenoh 1.10): ``mode``, ``connect/endpoints``, ``connect/timeout_ms``,
``listen/endpoints``, ``scouting/multicast/enabled``, ``transport/link/tx/lease`` and
``keep_alive``, ``transport/link/tls/{root_ca_certificate, listen_certificate,
listen_private_key, connect_certificate, connect_private_key, enable_mtls,
verify_name_on_connect}``, ``transport/auth/usrpwd/{user, password, dictionary_file}``.

Lease: a session announces its lease to the other end; the other end closes the link (and so
drops the session's liveliness tokens) when it hears nothing for that long. A killed process's
TCP connection is closed by the kernel, so its tokens go at once; the lease bounds the time for
a drone that silently drops off the radio link. ``DEFAULT_LEASE_MS`` keeps that to a few
seconds (zenoh's own default is 10 s), with ``keep_alive`` 4 keep-alives per lease.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.cli import ensure_file
from common.errors import ConfigError

MODES = ("client", "peer", "router")
DEFAULT_LEASE_MS = 3000
DEFAULT_KEEP_ALIVE = 4
_ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream|unixpipe|serial|vsock)/\S+")


@dataclass(frozen=True, slots=True)
class TlsFiles:
    """PEM files for TLS. A client needs ``root_ca`` (the CA that signed the router's cert) and,
    for mTLS, its own ``cert``/``key``; a router needs ``cert``/``key`` and, for mTLS, ``root_ca``
    to verify clients."""

    root_ca: Path | None = None
    cert: Path | None = None
    key: Path | None = None
    mtls: bool = False
    verify_name: bool = True  # check the router's certificate names the host connected to


@dataclass(frozen=True, slots=True)
class ZenohSettings:
    mode: str = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    tls: TlsFiles | None = None
    user_password_file: Path | None = None  # one line "user:password": credentials this session presents
    auth_dictionary_file: Path | None = None  # router: lines "user:password" it accepts
    lease_ms: int | None = DEFAULT_LEASE_MS  # None = zenoh's default (10 s)
    connect_timeout_ms: int | None = None  # None = zenoh's default for the mode; -1 = retry forever
    config_file: Path | None = None  # a json5 file loaded first; the fields above override it


def _check_endpoints(endpoints: Any, what: str) -> tuple[str, ...]:
    if isinstance(endpoints, str) or not isinstance(endpoints, (tuple, list)):
        raise ConfigError(f"expected {what} endpoints as a list of str, got {type(endpoints).__name__}")
    for ep in endpoints:
        if not isinstance(ep, str) or not _ENDPOINT_RE.fullmatch(ep):
            raise ConfigError(f"expected {what} endpoint like tcp/HOST:PORT, got {ep!r}")
    return tuple(endpoints)


def _existing(path: Any, what: str) -> str:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"expected {what} to be an existing file, got {str(p)!r}")
    return str(p)


def read_user_password(path: Path) -> tuple[str, str]:
    """``(user, password)`` from a one-line ``user:password`` file, else ConfigError."""
    text = Path(_existing(path, "user:password file")).read_text(encoding="utf-8").strip()
    user, sep, password = text.partition(":")
    if not sep or not user or not password or "\n" in text:
        raise ConfigError(f"expected one line 'user:password' in {str(path)!r}, got {len(text.splitlines())} line(s)")
    return user, password


def settings_json5(s: ZenohSettings) -> list[tuple[str, str]]:
    """The ``(key, json5 value)`` pairs for ``Config.insert_json5``, validated (ConfigError)."""
    if s.mode not in MODES:
        raise ConfigError(f"expected mode in {MODES}, got {s.mode!r}")
    connect = _check_endpoints(s.connect, "connect")
    listen = _check_endpoints(s.listen, "listen")
    if s.mode == "client" and not connect and s.config_file is None:
        raise ConfigError("expected at least one connect endpoint for a client, got none")
    if s.mode == "client" and listen:
        raise ConfigError(f"expected no listen endpoints for a client, got {listen}")
    out: list[tuple[str, Any]] = [
        ("mode", s.mode),
        ("scouting/multicast/enabled", bool(s.multicast_scouting)),
    ]
    # Endpoints given here replace the config file's; none given keeps the file's (or zenoh's).
    if connect:
        out.append(("connect/endpoints", list(connect)))
    if listen:
        out.append(("listen/endpoints", list(listen)))
    if s.lease_ms is not None:
        if type(s.lease_ms) is not int or not 500 <= s.lease_ms <= 600_000:
            raise ConfigError(f"expected lease_ms in [500, 600000], got {s.lease_ms!r}")
        out += [("transport/link/tx/lease", s.lease_ms), ("transport/link/tx/keep_alive", DEFAULT_KEEP_ALIVE)]
    if s.connect_timeout_ms is not None:
        if type(s.connect_timeout_ms) is not int or s.connect_timeout_ms < -1:
            raise ConfigError(f"expected connect_timeout_ms >= -1, got {s.connect_timeout_ms!r}")
        out.append(("connect/timeout_ms", s.connect_timeout_ms))
    tls_listen = any(ep.startswith(("tls/", "quic/")) for ep in listen)
    if tls_listen and s.config_file is None and (s.tls is None or s.tls.cert is None):  # a config file may hold them
        raise ConfigError("expected a TLS cert and key to listen on tls/ or quic/, got none")
    if s.tls is not None:
        out += _tls_pairs(s.tls, s.mode)
    if s.user_password_file is not None:
        user, password = read_user_password(s.user_password_file)
        out += [("transport/auth/usrpwd/user", user), ("transport/auth/usrpwd/password", password)]
    if s.auth_dictionary_file is not None:
        out.append(("transport/auth/usrpwd/dictionary_file", _existing(s.auth_dictionary_file, "auth dictionary file")))
    return [(key, json.dumps(value)) for key, value in out]


def _tls_pairs(tls: TlsFiles, mode: str) -> list[tuple[str, Any]]:
    base = "transport/link/tls/"
    out: list[tuple[str, Any]] = []
    if tls.root_ca is not None:
        out.append((base + "root_ca_certificate", _existing(tls.root_ca, "TLS root CA")))
    if (tls.cert is None) != (tls.key is None):
        raise ConfigError("expected TLS cert and key both given or both omitted, got only one")
    if tls.cert is not None:
        cert, key = _existing(tls.cert, "TLS certificate"), _existing(tls.key, "TLS private key")
        if mode != "client":
            out += [(base + "listen_certificate", cert), (base + "listen_private_key", key)]
        out += [(base + "connect_certificate", cert), (base + "connect_private_key", key)]
    if tls.mtls and (tls.root_ca is None or tls.cert is None):
        raise ConfigError("expected root_ca, cert and key for mTLS, got some missing")
    out += [(base + "enable_mtls", bool(tls.mtls)), (base + "verify_name_on_connect", bool(tls.verify_name))]
    return out


# How often an open client retries its router after a lost link (zenoh 1.x `connect/retry`).
CONNECT_RETRY_JSON5 = "{period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 1.5}"
OPEN_RETRY_S = 0.1  # pause between two zenoh.open attempts while no router answers


def open_until_router(config, stop, on_failed: Callable[[int, Exception], None]):
    """``zenoh.open(config)`` tried again every ``OPEN_RETRY_S`` until it opens (the session) or
    ``stop`` (a threading.Event) is set (None). ``on_failed(attempt, error)`` hears each failed
    attempt (1, 2, ...), so the caller counts and says what it wants."""
    import zenoh

    attempt = 0
    while not stop.is_set():
        attempt += 1
        try:
            return zenoh.open(config)
        except zenoh.ZError as exc:
            on_failed(attempt, exc)
            stop.wait(OPEN_RETRY_S)
    return None


def build_config(settings: ZenohSettings):
    """A ``zenoh.Config`` for ``settings`` (ConfigError on invalid settings)."""
    import zenoh  # only here: the pure part above is usable without a network stack

    pairs = settings_json5(settings)
    try:
        conf = zenoh.Config.from_file(str(settings.config_file)) if settings.config_file else zenoh.Config()
    except (zenoh.ZError, OSError, ValueError) as exc:
        raise ConfigError(f"expected a valid zenoh json5 config file, got {settings.config_file}: {exc}") from None
    for key, value in pairs:
        try:
            conf.insert_json5(key, value)
        except (zenoh.ZError, ValueError) as exc:
            raise ConfigError(f"expected a valid value for zenoh config {key}, got {value}: {exc}") from None
    return conf


def client_config(connect: str | list[str] | tuple[str, ...], **kwargs) -> Any:
    """Shortcut: a client ``zenoh.Config`` connecting to ``connect`` (one endpoint or several)."""
    endpoints = (connect,) if isinstance(connect, str) else tuple(connect)
    return build_config(ZenohSettings(mode="client", connect=endpoints, **kwargs))


def add_zenoh_arguments(parser, *, router: bool = False) -> None:
    """The Zenoh flags every command shares (agent, ground station, field-router)."""
    g = parser.add_argument_group("zenoh")
    if router:
        g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                       help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
        g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                       help="another router to connect to (repeatable)")
        g.add_argument("--auth-dictionary", type=Path, metavar="FILE",
                       help="user:password lines this router accepts")
    else:
        g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                       help="router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
        g.add_argument("--peer", action="store_true", help="peer mode instead of client (no router)")
        g.add_argument("--user-password-file", type=Path, metavar="FILE",
                       help="one line user:password to authenticate with")
    g.add_argument("--config", type=Path, metavar="FILE.json5", help="zenoh json5 config loaded first")
    g.add_argument("--tls-root-ca", type=Path, metavar="PEM", help="CA certificate that signed the peer's cert")
    g.add_argument("--tls-cert", type=Path, metavar="PEM", help="this node's certificate")
    g.add_argument("--tls-key", type=Path, metavar="PEM", help="this node's private key")
    g.add_argument("--mtls", action="store_true", help="mutual TLS (both ends present certificates)")
    g.add_argument("--multicast-scouting", action="store_true", help="enable multicast scouting (off by default)")
    g.add_argument("--lease-ms", type=int, default=DEFAULT_LEASE_MS,
                   help=f"link lease announced to the other end (default {DEFAULT_LEASE_MS})")


def settings_from_args(args, *, router: bool = False) -> ZenohSettings:
    """ZenohSettings from flags added by ``add_zenoh_arguments``."""
    tls = None
    if args.tls_root_ca or args.tls_cert or args.tls_key or args.mtls:
        tls = TlsFiles(root_ca=args.tls_root_ca, cert=args.tls_cert, key=args.tls_key, mtls=args.mtls)
    common = dict(
        connect=tuple(args.connect),
        multicast_scouting=args.multicast_scouting,
        tls=tls,
        lease_ms=args.lease_ms,
        config_file=args.config,
    )
    if router:
        return ZenohSettings(mode="router", listen=tuple(args.listen), auth_dictionary_file=args.auth_dictionary, **common)
    return ZenohSettings(mode="peer" if args.peer else "client", user_password_file=args.user_password_file, **common)


def listen_endpoints(conf) -> list[str]:
    """The listen endpoints a built ``zenoh.Config`` will use (mode-specific defaults resolved)."""
    value = json.loads(conf.get_json("listen/endpoints"))
    if isinstance(value, dict):
        mode = json.loads(conf.get_json("mode")) or "peer"
        value = value.get(mode, [])
    return list(value)


# --------------------------------------------------------------------------- shared checks of the zenoh flags

_SOURCE_AT = re.compile(r"\s+at \S+\.rs:\d+\.?")  # zenoh appends the Rust source location
_PEST = re.compile(r"\s*-->\s*(\d+:\d+).*?^\s*=\s*([^\n]+)", re.S | re.M)  # a json5 parse error's block
_SERDE = re.compile(r'(?:JSON error: )?Message \{ msg: "(.*)", location: Some\(Location \{ line: (\d+), column: (\d+) \}\) \}', re.S)
_PORT = re.compile(r"(?:tcp|udp|tls|quic|ws)/(?:\[[^\]]*\]|[^\[\]/]*?):([^:/?#]*)(?:[?#].*)?")


def zenoh_message(exc: object) -> str:
    """A zenoh (or wrapped zenoh) error as one readable line: no Rust source locations, a json5
    parse error as ``at LINE:COL: what was expected``."""
    text = _SOURCE_AT.sub("", str(exc))
    m = _PEST.search(text)
    if m:
        text = f"{text[:m.start()].rstrip()} at {m.group(1)}: {m.group(2)}"
    text = _SERDE.sub(lambda m: f"{m.group(1)} (at {m.group(2)}:{m.group(3)})", text)
    return " ".join(text.split()) or type(exc).__name__


def check_endpoint_ports(endpoints: Sequence[str], flag: str, *, allow_zero: bool = False) -> None:
    """ConfigError unless every tcp/udp/tls/quic/ws endpoint's port is a number in range (zenoh
    itself would refuse it only when the session opens, or, for a client, retry it forever)."""
    low = 0 if allow_zero else 1
    for ep in endpoints:
        m = _PORT.fullmatch(ep)
        if m and not (m.group(1).isdigit() and low <= int(m.group(1)) <= 65535):
            raise ConfigError(f"expected {flag} ENDPOINT with a port in {low}-65535 such as tcp/127.0.0.1:7447, got {ep!r}")


def check_zenoh_args(args, *, router: bool = False) -> None:
    """Checks of the flags of ``add_zenoh_arguments`` that zenoh_config leaves to the session:
    endpoint ports and an existing ``--config`` file (ConfigError, "expected X, got Y")."""
    if router:
        check_endpoint_ports(args.listen, "--listen", allow_zero=True)
    check_endpoint_ports(args.connect, "--connect")
    if args.config is not None:
        ensure_file(args.config, "zenoh json5 config file (--config)")
