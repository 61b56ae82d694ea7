"""Bad input gets one line naming what is wrong, exit status 2, no traceback, nothing left running."""

import socket
import sys

import pytest

from tests.conftest import run_cli


@pytest.mark.parametrize(
    "args, needle",
    [
        (["run", "--scenario", "nosuch"], "unknown scenario 'nosuch'"),
        (["run", "--agents", "0"], "--agents: 0 is not an integer >= 1"),
        (["run", "--agents", "x"], "not an integer"),
        (["run", "--duration", "-3"], "--duration: -3 is not a number > 0"),
        (["run", "--mode", "fast"], "invalid choice: 'fast'"),
        (["run", "--kill-agent", "99@3"], "--kill-agent '99@3'"),
        (["world", "--connect", "nonsense"], "not a Zenoh endpoint"),
        (["agent", "--id", "40"], "scenario sim1 has agents 0..26"),
        (["agent"], "--id"),
        (["run", "--namespace", "a b"], "namespace"),
        (["record", "--out", "x.bag"], "--out x.bag: the file name must end in .mcap"),
        (["record", "--split-size", "0"], "--split-size: 0 is not a number > 0"),
        (["record", "--attach", "/nonexistent.toml"], "--attach /nonexistent.toml: no such file"),
        (["recover", "/nonexistent.mcap"], "/nonexistent.mcap: No such file"),
        (["analyze", "/nonexistent.mcap"], "no such file"),
        (["replay", "/nonexistent.mcap"], "no such file"),
        (["replay", "x.mcap", "--rate", "0"], "--rate 0.0: must be a number > 0"),
        (["replay", "x.mcap", "--clock", "-5"], "--clock: -5 is not a number > 0"),
        (["vehicle", "--id", "0", "--mavlink", "bogus"], "--mavlink 'bogus': expected udpin:HOST:PORT"),
        (["vehicle", "--id", "0", "--mavlink", "ftp://host:1"], "scheme 'ftp' is not one of"),
        (["vehicle", "--id", "0", "--mavlink", "udpin:127.0.0.1:9", "--signing-key", "/nonexistent.key"],
         "--signing-key /nonexistent.key: cannot read"),
        (["vehicle", "--id", "40", "--mavlink", "udpin:127.0.0.1:9"], "scenario sim1 has agents 0..26"),
        (["vehicle", "--id", "0", "--mavlink", "udpin:127.0.0.1:9", "--camera", "usb"], "--camera usb: cannot open it"),
        (["vehicle", "--id", "0"], "--mavlink"),
        (["run", "--vehicles", "mavlink", "--mode", "lockstep"], "--mode lockstep: MAVLink vehicles fly on the wall clock"),
        (["run", "--vehicles", "px4"], "invalid choice: 'px4'"),
        (["run", "--transport", "mesh"], "invalid choice: 'mesh'"),
        (["run", "--transport", "peers", "--secure"], "--transport peers is for one host's simulated run: not with --secure"),
        (["run", "--status-every", "0"], "--status-every: 0 is not an integer >= 1"),
        (["world", "--signing-key", "k.key"], "--signing-key needs --mavlink"),
        (["world", "--mavlink", "--mavlink-port", "70000"], "--mavlink-port: 70000 is not a port number"),
        (["world", "--mavlink", "--mavlink-port", "65530"], "vehicles need ports up to"),
    ],
)
def test_bad_flags(args, needle):
    r = run_cli(*args)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "secure, vehicles, sensors, expected",
    [(False, "sim", "detections", "peers"), (True, "sim", "detections", "router"),
     (False, "mavlink", "detections", "router"), (False, "sim", "images", "router")],
)
def test_auto_transport_is_peers_only_where_they_were_measured_to_pay(secure, vehicles, sensors, expected):
    from deploy.launcher import choose_transport

    assert choose_transport("auto", secure, vehicles, sensors) == expected
    assert choose_transport("router", secure, vehicles, sensors) == "router"  # asked for: always granted


def test_bad_scenario_file_names_the_field(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('version = 1\nname = "x"\n[rules]\nLr = -1.0\n')
    r = run_cli("run", "--scenario", str(f))
    assert r.returncode == 2 and "[rules].Lr: must be > 0" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("command", ["run", "router"])
def test_port_in_use_is_refused(tmp_path, command):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        extra = ["--out", str(tmp_path)] if command == "run" else []
        r = run_cli(command, "--listen", f"tcp/127.0.0.1:{port}", *extra)
    assert r.returncode == 2 and "cannot listen" in r.stderr and "Traceback" not in r.stderr


def test_version():
    r = run_cli("--version")
    assert r.returncode == 0 and r.stdout.startswith("mavswarm ")
    assert sys.executable


def test_recover_refuses_what_is_not_mcap(tmp_path):
    f = tmp_path / "notes.mcap"
    f.write_text("hello, this is not a recording\n")
    r = run_cli("recover", str(f))
    assert r.returncode == 2 and "not an MCAP file" in r.stderr and "Traceback" not in r.stderr


def test_vehicle_bridge_on_a_port_in_use_is_one_line():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        r = run_cli("vehicle", "--id", "0", "--mavlink", f"udpin:127.0.0.1:{s.getsockname()[1]}")
    assert r.returncode == 2 and "cannot open" in r.stderr and "vehicle 0" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
