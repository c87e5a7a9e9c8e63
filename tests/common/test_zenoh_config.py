"""Zenoh config builder: validated settings -> json5 pairs -> zenoh.Config."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from common.errors import ConfigError
from common.zenoh_config import (
    TlsFiles,
    ZenohSettings,
    add_zenoh_arguments,
    build_config,
    client_config,
    listen_endpoints,
    read_user_password,
    settings_from_args,
    settings_json5,
)


def as_dict(s: ZenohSettings) -> dict:
    return {k: json.loads(v) for k, v in settings_json5(s)}


def test_client_defaults() -> None:
    d = as_dict(ZenohSettings(connect=("tcp/127.0.0.1:7447",)))
    assert d["mode"] == "client" and d["connect/endpoints"] == ["tcp/127.0.0.1:7447"]
    assert d["scouting/multicast/enabled"] is False
    assert 500 <= d["transport/link/tx/lease"] <= 5000  # a lost link drops the UAV within a few seconds


def test_build_config_applies_keys() -> None:
    conf = build_config(ZenohSettings(mode="router", listen=("tcp/127.0.0.1:7999",), lease_ms=2000))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 2000
    assert listen_endpoints(conf) == ["tcp/127.0.0.1:7999"]
    conf = client_config(["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"], connect_timeout_ms=0)
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]


def test_router_default_listen_from_zenoh() -> None:
    assert listen_endpoints(build_config(ZenohSettings(mode="router"))) == ["tcp/[::]:7447"]


@pytest.mark.parametrize(
    "settings, expected",
    [
        (ZenohSettings(), "at least one connect endpoint"),
        (ZenohSettings(mode="server", connect=("tcp/a:1",)), "mode in"),
        (ZenohSettings(connect=("127.0.0.1:7447",)), "like tcp/HOST:PORT"),
        (ZenohSettings(connect="tcp/a:1"), "list of str"),
        (ZenohSettings(connect=("tcp/a:1",), listen=("tcp/a:2",)), "no listen endpoints for a client"),
        (ZenohSettings(connect=("tcp/a:1",), lease_ms=10), "lease_ms in"),
        (ZenohSettings(connect=("tcp/a:1",), connect_timeout_ms=-5), "connect_timeout_ms"),
        (ZenohSettings(mode="router", listen=("tls/127.0.0.1:7447",)), "TLS cert and key"),
        (ZenohSettings(connect=("tls/a:1",), tls=TlsFiles(root_ca=Path("/nonexistent/ca.pem"))), "existing file"),
        (ZenohSettings(connect=("tcp/a:1",), user_password_file=Path("/nonexistent")), "existing file"),
    ],
)
def test_invalid_settings(settings: ZenohSettings, expected: str) -> None:
    with pytest.raises(ConfigError, match=expected):
        settings_json5(settings)


def test_tls_and_auth_keys(tmp_path: Path) -> None:
    for name in ("ca.pem", "cert.pem", "key.pem"):
        (tmp_path / name).write_text("-----BEGIN X-----\n")
    (tmp_path / "cred").write_text("drone1:s3cret\n")
    tls = TlsFiles(root_ca=tmp_path / "ca.pem", cert=tmp_path / "cert.pem", key=tmp_path / "key.pem", mtls=True)
    d = as_dict(ZenohSettings(connect=("tls/localhost:7447",), tls=tls, user_password_file=tmp_path / "cred"))
    assert d["transport/link/tls/root_ca_certificate"] == str(tmp_path / "ca.pem")
    assert d["transport/link/tls/connect_certificate"] == str(tmp_path / "cert.pem")
    assert d["transport/link/tls/enable_mtls"] is True
    assert "transport/link/tls/listen_certificate" not in d
    assert (d["transport/auth/usrpwd/user"], d["transport/auth/usrpwd/password"]) == ("drone1", "s3cret")
    d = as_dict(ZenohSettings(mode="router", listen=("tls/0.0.0.0:7447",), tls=tls, auth_dictionary_file=tmp_path / "cred"))
    assert d["transport/link/tls/listen_private_key"] == str(tmp_path / "key.pem")
    assert d["transport/auth/usrpwd/dictionary_file"] == str(tmp_path / "cred")


@pytest.mark.parametrize("text, ok", [("", False), ("user", False), (":pw", False), ("u:", False), ("u:p\nx:y", False), ("u:p:q", True)])
def test_read_user_password(tmp_path: Path, text: str, ok: bool) -> None:
    path = tmp_path / "cred"
    path.write_text(text)
    if ok:
        assert read_user_password(path) == ("u", "p:q")
    else:
        with pytest.raises(ConfigError, match="user:password"):
            read_user_password(path)


def test_config_file_is_the_base(tmp_path: Path) -> None:
    path = tmp_path / "base.json5"
    path.write_text('{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:7001"] }, // comment\n }')
    conf = build_config(ZenohSettings(mode="router", config_file=path))
    assert listen_endpoints(conf) == ["tcp/127.0.0.1:7001"]
    conf = build_config(ZenohSettings(mode="router", listen=("tcp/127.0.0.1:7002",), config_file=path))
    assert listen_endpoints(conf) == ["tcp/127.0.0.1:7002"]
    path.write_text("{ not json5 ")
    with pytest.raises(ConfigError, match="json5 config file"):
        build_config(ZenohSettings(mode="router", config_file=path))


@pytest.mark.parametrize(
    "argv, router, mode",
    [([], True, "router"), (["--connect", "tcp/127.0.0.1:7447"], False, "client"), (["--peer"], False, "peer")],
)
def test_arguments(argv: list[str], router: bool, mode: str) -> None:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser, router=router)
    s = settings_from_args(parser.parse_args(argv), router=router)
    assert s.mode == mode and s.tls is None and s.multicast_scouting is False
