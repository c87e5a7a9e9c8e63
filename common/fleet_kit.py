"""`deploy/make-fleet`: the identities and configs of a secured fleet, one command.

    deploy/make-fleet OUT --uavs uav-1,uav-2 --ground-stations gs-1 [--router-host HOST]
                      [--listen tls/0.0.0.0:7448] [--user-password]

Writes into OUT (created; existing certificates are kept):

- ``ca.pem`` / ``ca.key`` (keep the key off the drones), ``router.pem`` / ``.key`` (SAN: HOST,
  localhost, 127.0.0.1) and one ``<id>.pem`` / ``.key`` per UAV and ground station (CN = id),
  by deploy/make_certs.sh (openssl);
- ``router.json5``: a router config with the TLS listener, mTLS on (a client without a
  certificate of the CA cannot connect), and an access control list by ``cert_common_names``,
  default deny: UAV ``X`` may only put and declare (reports, statuses, its liveliness token,
  its queryables) under ``fleet/X/**`` and answer queries there; ground stations may subscribe
  to ``fleet/**``, query the drones and put ``fleet/alerts/**``. Each drone may also be told of
  the ground stations' subscriptions (egress ``declare_subscriber``): without it a drone's
  declared publisher never learns that anyone listens and sends nothing at all;
- ``<id>.json5`` per identity: a client config with the CA, its own certificate and mTLS.

With ``--user-password`` the same ACL is by ``usernames`` instead (one rule per drone as well),
with ``users.txt`` (the router's dictionary), ``<id>.cred`` (one line ``id:password``, random)
per identity, and the client configs carrying their credentials.

Then: ``field-router --config OUT/router.json5 --listen tls/HOST:PORT``, ``drone-agent run
--config OUT/uav-1.json5 --connect tls/HOST:PORT ...``, ``ground-station --config
OUT/gs-1.json5 --connect tls/HOST:PORT ...``. Zenoh denies silently: a put outside the rules is
dropped at the router, not refused to the sender.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import subprocess
import sys
from pathlib import Path

from common.cli import EXIT_RUNTIME, EXIT_USAGE, fail, make_parser
from common.errors import ConfigError, KeyExprError
from common.keys import validate_uav_id
from common.zenoh_config import DEFAULT_KEEP_ALIVE, DEFAULT_LEASE_MS

PROG = "make-fleet"
MAKE_CERTS = Path(__file__).resolve().parents[1] / "deploy" / "make_certs.sh"
DEFAULT_LISTEN = "tls/0.0.0.0:7448"


def _ids(text: str, what: str) -> list[str]:
    ids = [s.strip() for s in text.split(",") if s.strip()]
    if not ids:
        raise ConfigError(f"expected {what} as a comma-separated list of ids, got {text!r}")
    for i in ids:
        try:
            validate_uav_id(i)
        except KeyExprError as exc:
            raise ConfigError(f"expected {what} ids of [a-z0-9_-], 1-32 characters, got {i!r}: {exc}") from None
    if len(set(ids)) != len(ids):
        raise ConfigError(f"expected distinct {what} ids, got {ids}")
    return ids


def acl(uavs: list[str], ground_stations: list[str], subject_key: str = "cert_common_names") -> dict:
    """The access_control block: one rule set per drone, one for the ground stations."""
    rules, subjects, policies = [], [], []
    for u in uavs:
        own = [f"fleet/{u}/**"]
        rules += [
            {"id": f"{u}-out", "permission": "allow", "flows": ["ingress"],
             "messages": ["put", "delete", "liveliness_token", "declare_queryable", "reply"], "key_exprs": own},
            {"id": f"{u}-in", "permission": "allow", "flows": ["egress"], "messages": ["query"], "key_exprs": own},
        ]
        subjects.append({"id": u, subject_key: [u]})
        policies.append({"id": u, "rules": [f"{u}-out", f"{u}-in", "drones-see-subscribers"], "subjects": [u]})
    rules.append({"id": "drones-see-subscribers", "permission": "allow", "flows": ["egress"],
                  "messages": ["declare_subscriber"], "key_exprs": ["fleet/**"]})
    rules += [
        {"id": "ground-listens", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"],
         "key_exprs": ["fleet/**"]},
        {"id": "ground-alerts", "permission": "allow", "flows": ["ingress"], "messages": ["put", "declare_queryable", "reply"],
         "key_exprs": ["fleet/alerts/**"]},
        {"id": "ground-receives", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "liveliness_token", "reply", "declare_subscriber", "declare_queryable"],
         "key_exprs": ["fleet/**"]},
    ]
    subjects.append({"id": "ground-stations", subject_key: list(ground_stations)})
    policies.append({"id": "ground-stations", "rules": ["ground-listens", "ground-alerts", "ground-receives"],
                     "subjects": ["ground-stations"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def router_config(out: Path, uavs: list[str], ground_stations: list[str], listen: str, user_password: bool) -> dict:
    tls = {"root_ca_certificate": str(out / "ca.pem"), "listen_certificate": str(out / "router.pem"),
           "listen_private_key": str(out / "router.key"), "enable_mtls": not user_password}
    transport: dict = {"link": {"tx": {"lease": DEFAULT_LEASE_MS, "keep_alive": DEFAULT_KEEP_ALIVE}, "tls": tls}}
    if user_password:
        transport["auth"] = {"usrpwd": {"dictionary_file": str(out / "users.txt")}}
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": transport,
        "access_control": acl(uavs, ground_stations, "usernames" if user_password else "cert_common_names"),
    }


def client_config(out: Path, ident: str, user_password: bool, password: str | None) -> dict:
    tls = {"root_ca_certificate": str(out / "ca.pem")}
    transport: dict = {"link": {"tx": {"lease": DEFAULT_LEASE_MS, "keep_alive": DEFAULT_KEEP_ALIVE}, "tls": tls}}
    if user_password:
        transport["auth"] = {"usrpwd": {"user": ident, "password": password}}
    else:
        tls.update(connect_certificate=str(out / f"{ident}.pem"), connect_private_key=str(out / f"{ident}.key"),
                   enable_mtls=True)
    return {"mode": "client", "scouting": {"multicast": {"enabled": False}}, "transport": transport}


def _write(path: Path, header: str, obj: dict, private: bool = False) -> None:
    text = "".join(f"// {line}\n" for line in header.splitlines()) + json.dumps(obj, indent=2) + "\n"
    path.write_text(text, encoding="utf-8")
    if private:
        os.chmod(path, 0o600)


def make_fleet(out: Path, uavs: list[str], ground_stations: list[str], *, router_host: str = "localhost",
               listen: str = DEFAULT_LISTEN, user_password: bool = False) -> list[Path]:
    """Write the fleet kit into ``out``; the files written (certificates kept if present)."""
    overlap = set(uavs) & set(ground_stations)
    if overlap:
        raise ConfigError(f"expected UAV and ground-station ids to differ, got {sorted(overlap)} in both")
    out = out.resolve()
    idents = [*uavs, *ground_stations]
    made = subprocess.run(["bash", str(MAKE_CERTS), str(out), router_host, *idents], capture_output=True, text=True,
                          timeout=120)
    if made.returncode != 0:
        raise RuntimeError(f"make_certs.sh failed ({made.returncode}): {made.stderr.strip()[-500:]}")
    passwords = {}
    if user_password:
        passwords = {i: secrets.token_urlsafe(18) for i in idents}
        (out / "users.txt").write_text("".join(f"{i}:{p}\n" for i, p in passwords.items()))
        os.chmod(out / "users.txt", 0o600)
        for i, p in passwords.items():
            (out / f"{i}.cred").write_text(f"{i}:{p}\n")
            os.chmod(out / f"{i}.cred", 0o600)
    auth = "user/password" if user_password else "mTLS (certificate CN = id)"
    _write(out / "router.json5", f"Router of the fleet ({auth}): field-router --config {out / 'router.json5'} "
           f"--listen tls/HOST:PORT\nUAVs: {', '.join(uavs)}; ground stations: {', '.join(ground_stations)}",
           router_config(out, uavs, ground_stations, listen, user_password))
    written = [out / "router.json5"]
    for i in idents:
        cmd = "drone-agent run --uav-id " + i if i in uavs else "ground-station"
        _write(out / f"{i}.json5", f"{i}: {cmd} --config {out / (i + '.json5')} --connect tls/HOST:PORT ...",
               client_config(out, i, user_password, passwords.get(i)), private=user_password)
        written.append(out / f"{i}.json5")
    return written


def build_parser() -> argparse.ArgumentParser:
    parser = make_parser(PROG, __doc__.splitlines()[0], examples=[
        "deploy/make-fleet fleet --uavs uav-1,uav-2 --ground-stations gs-1",
        "deploy/make-fleet /etc/drone-fleet --uavs uav-1,uav-2,uav-3 --ground-stations gs-1,gs-2 --router-host fieldlaptop.local",
    ])
    parser.add_argument("out", type=Path, metavar="OUT", help="folder for the kit (created)")
    parser.add_argument("--uavs", required=True, metavar="A,B,...", help="the drones' ids")
    parser.add_argument("--ground-stations", required=True, metavar="G,...", help="the ground stations' ids")
    parser.add_argument("--router-host", default="localhost", metavar="HOST",
                        help="the name (or IP) drones connect to, in the router's certificate (default localhost)")
    parser.add_argument("--listen", default=DEFAULT_LISTEN, metavar="ENDPOINT",
                        help=f"router.json5's listen endpoint (default {DEFAULT_LISTEN}; field-router --listen overrides it)")
    parser.add_argument("--user-password", action="store_true",
                        help="ACL by user name with random passwords (users.txt, <id>.cred) instead of by certificate CN")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        uavs = _ids(args.uavs, "--uavs")
        gss = _ids(args.ground_stations, "--ground-stations")
        if args.out.exists() and not args.out.is_dir():
            raise ConfigError(f"expected OUT to be a folder, got the file {str(args.out)!r}")
        written = make_fleet(args.out, uavs, gss, router_host=args.router_host, listen=args.listen,
                             user_password=args.user_password)
    except ConfigError as exc:
        return fail(PROG, exc, EXIT_USAGE)
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as exc:
        return fail(PROG, exc, EXIT_RUNTIME)
    print(f"{PROG}: wrote {' '.join(p.name for p in written)} and the certificates in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
