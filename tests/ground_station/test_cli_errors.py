"""ground-station, ground-station tail and fleet-sim: every expected fault is one line on stderr,
``<command>: <what was wrong, what was expected>``, with its exit code, before any work starts;
the helps show defaults and examples; --version."""

from __future__ import annotations

from pathlib import Path

import pytest

from common import __version__
from ground_station import cli, fleet_sim

EP = "tcp/127.0.0.1:1"  # never reached: every case fails before a session opens


def run(main, argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse: --help, --version, bad flags
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture
def paths(tmp_path: Path) -> dict[str, str]:
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    bad_zone = tmp_path / "bad_zone.json"
    bad_zone.write_text("[]]")
    short_zone = tmp_path / "short_zone.json"
    short_zone.write_text('{"zones": [{"name": "a", "polygon": [[1, 2]]}]}')
    bad_json5 = tmp_path / "bad.json5"
    bad_json5.write_text('{mode: "client", connect: {endpoints: [')
    not_a_db = tmp_path / "not_a.db"
    not_a_db.write_text("this is not SQLite, it is more than a header's worth of text " * 4)
    return {"tmp": str(tmp_path), "file": str(a_file), "db": str(tmp_path / "gs.db"), "bad_zone": str(bad_zone),
            "short_zone": str(short_zone), "bad_json5": str(bad_json5), "not_a_db": str(not_a_db)}


GS_CASES = [
    (["--db", "{file}/x.db"], "expected a writable SQLite database (--db), got {file}/x.db: {file} is a file, not a folder"),
    (["--db", "{tmp}"], "expected a writable SQLite database (--db), got {tmp}, which is a folder"),
    (["--db", "{not_a_db}"], "expected a ground-station SQLite database at '{not_a_db}'"),
    (["--db", "{db}", "--stats-json", "{file}/x"], "expected a writable stats file (--stats-json), got {file}/x: {file} is a file"),
    (["--db", "{db}", "--zone", "{tmp}/missing.json"], "expected an existing zone file (--zone), got {tmp}/missing.json"),
    (["--db", "{db}", "--zone", "{bad_zone}"], "expected a readable JSON zone file, got '{bad_zone}'"),
    (["--db", "{db}", "--zone", "{short_zone}"], "expected zones[0].polygon of at least 3 [lat, lon] points"),
    (["--db", "{db}", "--fusion-gate-m", "-1"], "argument --fusion-gate-m: expected a number > 0, got -1"),
    (["--db", "{db}", "--fusion-gate-m", "30"], "expected --fusion-gate-m in (0, 25] m, got 30"),
    (["--db", "{db}", "--tick-ms", "0"], "argument --tick-ms: expected an integer >= 1, got 0"),
    (["--db", "{db}", "--tick-ms", "5"], "expected --tick-ms in [10, 5000], got 5"),
    (["--db", "{db}", "--lying-s", "0"], "argument --lying-s: expected a number > 0, got 0"),
    (["--db", "{db}", "--stale-s", "-3"], "argument --stale-s: expected a number > 0, got -3"),
    (["--db", "{db}", "--person-timeout-s", "0"], "argument --person-timeout-s: expected a number > 0, got 0"),
    (["--db", "{db}", "--fusion-every-ms", "-1"], "argument --fusion-every-ms: expected an integer >= 0, got -1"),
    (["--db", "{db}", "--duration", "0"], "argument --duration: expected a number > 0, got 0"),
    (["--db", "{db}", "--duration", "nan"], "argument --duration: expected a number > 0, got nan"),
    (["--db", "{db}", "--config", "{tmp}/missing.json5"], "expected an existing zenoh json5 config file (--config), got {tmp}/missing.json5"),
    (["--db", "{db}", "--config", "{bad_json5}"], "expected a valid zenoh json5 config file, got {bad_json5}: at 1:"),
    (["--db", "{db}", "--lease-ms", "1"], "expected lease_ms in [500, 600000], got 1"),
    (["--db", "{db}", "--user-password-file", "{tmp}/nope"], "expected user:password file to be an existing file"),
    (["--db", "{db}", "--roster", "{tmp}/nope"], "expected a readable roster file (--roster), got '{tmp}/nope'"),
    (["--db", "{db}", "--roster", "{bad_zone}"], "expected one UAV id a line in roster '{bad_zone}', got '[]]' on line 1"),
    (["--db", "{db}", "--max-uavs", "-1"], "argument --max-uavs: expected an integer >= 0, got -1"),
    (["--db", "{db}", "--clock-skew-s", "0"], "argument --clock-skew-s: expected a number > 0, got 0"),
    (["--db", "{db}", "--http", "8080"], "expected --http HOST:PORT (e.g. 127.0.0.1:8080), got '8080'"),
    (["--db", "{db}", "--http", "127.0.0.1:70000"], "expected --http HOST:PORT (e.g. 127.0.0.1:8080), got '127.0.0.1:70000'"),
    (["--db", "{db}", "--http", "192.0.2.1:8080"], "cannot listen on 192.0.2.1:8080 (--http)"),
    (["--db", "{db}", "--basemap", "{file}"], "expected --http HOST:PORT with --basemap / --basemap-bounds, got no --http"),
    (["--db", "{db}", "--http", "127.0.0.1:0", "--basemap", "{tmp}/none.mbtiles"], "expected a base map file (--basemap), got '{tmp}/none.mbtiles' (missing)"),
    (["--db", "{db}", "--http", "127.0.0.1:0", "--basemap-bounds", "1,2,3,4"], "expected --basemap FILE with --basemap-bounds"),
    (["--db", "{db}", "--http", "127.0.0.1:0", "--basemap", "{file}"], "expected a base map .mbtiles or image"),
]


@pytest.mark.parametrize("argv, expected", GS_CASES)
def test_ground_station_faults_are_one_line(argv, expected, paths, capsys) -> None:
    rc, _out, err = run(cli.main, ["--connect", EP] + [a.format(**paths) for a in argv], capsys)
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("ground-station: "), err
    assert expected.format(**paths) in err, err


@pytest.mark.parametrize("argv, expected", [
    (["--db", "{db}"], "ground-station: expected at least one connect endpoint for a client, got none"),
    (["--connect", "bogus", "--db", "{db}"], "ground-station: expected connect endpoint like tcp/HOST:PORT, got 'bogus'"),
    (["--connect", "tcp/127.0.0.1:70000", "--db", "{db}"], "ground-station: expected --connect ENDPOINT with a port in 1-65535"),
    (["--connect", EP], "ground-station: the following arguments are required: --db (see ground-station --help)"),
    (["tail"], "ground-station tail: expected at least one connect endpoint for a client, got none"),
    (["tail", "--connect", "tcp/h:x"], "ground-station tail: expected --connect ENDPOINT with a port in 1-65535"),
    (["tail", "--connect", EP, "--duration", "-1"], "ground-station tail: argument --duration: expected a number > 0, got -1"),
    (["tail", "--connect", EP, "--config", "{bad_json5}"], "ground-station tail: expected a valid zenoh json5 config file"),
    (["tail", "--bogus"], "ground-station tail: unrecognized arguments: --bogus (see ground-station tail --help)"),
])
def test_endpoint_and_tail_faults_are_one_line(argv, expected, paths, capsys) -> None:
    rc, _out, err = run(cli.main, [a.format(**paths) for a in argv], capsys)
    assert rc == 2 and err.count("\n") == 1, err
    assert err.startswith(expected.format(**paths)), err


@pytest.mark.parametrize("argv, expected", [
    (["--drones", "0"], "argument --drones: expected an integer >= 1, got 0"),
    (["--drones", "17"], "argument --drones: expected an integer in [1, 16], got 17"),
    (["--duration", "0"], "argument --duration: expected a number > 0, got 0"),
    (["--duration", "-5"], "argument --duration: expected a number > 0, got -5"),
    (["--duration", "inf"], "argument --duration: expected a number > 0, got inf"),
    (["--seed", "-1"], "argument --seed: expected an integer >= 0, got -1"),
    (["--max-rate", "0"], "argument --max-rate: expected a number > 0, got 0"),
    (["--fps", "-1"], "argument --fps: expected a number > 0, got -1"),
    (["--threads", "0"], "argument --threads: expected an integer >= 1, got 0"),
    (["--perception-factory", "nonsense"], "argument --perception-factory: expected MODULE:NAME"),
    (["--out", "{file}/runs"], "expected a writable output folder (--out), got {file}/runs/fleet-sim: {file} is a file"),
    (["--out", "{tmp}", "--http", "localhost"], "expected --http HOST:PORT (e.g. 127.0.0.1:8080), got 'localhost'"),
    (["--out", "{tmp}", "--silent-at", "0"], "argument --silent-at: expected a number > 0, got 0"),
])
def test_fleet_sim_faults_are_one_line(argv, expected, paths, capsys) -> None:
    rc, out, err = run(fleet_sim.main, [a.format(**paths) for a in argv], capsys)
    assert rc == 2 and err.count("\n") == 1 and err.startswith("fleet-sim: "), err
    assert expected.format(**paths) in err, err
    assert "router" not in out  # nothing started


def test_fleet_sim_missing_weights_exit_3_at_once(paths, capsys) -> None:
    rc, out, err = run(fleet_sim.main, ["--out", paths["tmp"], "--weights", paths["tmp"] + "/missing.pt"], capsys)
    assert rc == 3 and err.count("\n") == 1, err
    assert "cannot be loaded: expected an existing weights file (--weights)" in err and "--perception-factory" in err
    assert out == ""  # not even the model check started


@pytest.mark.parametrize("main, argv, prog", [
    (cli.main, [], "ground-station"), (cli.main, ["tail"], "ground-station tail"), (fleet_sim.main, [], "fleet-sim"),
])
def test_help_shows_defaults_and_examples_and_version(main, argv, prog, capsys) -> None:
    rc, out, _err = run(main, [*argv, "--help"], capsys)
    assert rc == 0
    assert "(default: " in out and f"examples:\n  {prog} " in out
    assert "(default N)" not in out and "(default 1000)" not in out and "(default 60)" not in out
    assert "--perception-factory" not in out  # a test hook, not for users
    rc, out, _err = run(main, [*argv, "--version"], capsys)
    assert rc == 0 and out.strip() == f"{prog} {__version__}"


def test_perception_factory_still_reaches_the_agents() -> None:
    args = fleet_sim.build_parser().parse_args(["--perception-factory", "tests.doubles:FakePerception", "--threads", "1"])
    cmd = fleet_sim.agent_command(fleet_sim.DronePlan("uav-1", 0, None), "tcp/127.0.0.1:7447", args)
    assert cmd[cmd.index("--perception-factory") + 1] == "tests.doubles:FakePerception"
