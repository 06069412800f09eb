"""A bad zenoh endpoint is one line naming the flag and the problem, in every command (never zenoh's Json5Err)."""

from __future__ import annotations

import subprocess
import sys

import pytest
from typer.testing import CliRunner

from vbm.common.config import ConfigError, ZenohSettings, endpoint_problem, load_config

BAD = [
    ("tcp/::::", "an IPv6 address goes in brackets"),
    ("foo", "has no protocol"),
    ("tcp/1.2.3.4:99999", "port 99999 is out of range 1-65535"),
    ("tls/", "has no address"),
    ("tcp/1.2.3.4", "has no port"),
    ("tcp/1.2.3.4:", "has no port"),
    ("tcp/:7447", "has no host"),
    ("tcp/[::1:7447", "no ']' after the IPv6 address"),
    ("tcp/[zz]:7447", "'zz' is not an IPv6 address"),
    ("tcp/1.2.3.999:7447", "is not an IPv4 address"),
    ("tcp/a b:7447", "is not an IP address or a host name"),
    ("tcp/1.2.3.4:74x7", "port '74x7' is not a number"),
    ("serial/ttyUSB0", "unknown protocol 'serial'"),
]
GOOD = [
    "tcp/127.0.0.1:7447",
    "tls/192.168.1.10:7447",
    "tcp/[::1]:7447",
    "tcp/[fe80::1%eth0]:7447",
    "udp/0.0.0.0:7447",
    "quic/planner.lan:65535",
    "ws/robot_1.local:80",
    "tcp/10.0.0.2:7447?iface=eth0#rel=1",
    "unixsock-stream//tmp/vbm.sock",
]


def _clean(text: str) -> None:
    assert "Json5Err" not in text and ".rs" not in text and "Traceback" not in text, text


@pytest.mark.parametrize(("endpoint", "problem"), BAD)
def test_bad_endpoint_is_one_line_naming_the_flag(endpoint, problem):
    assert problem in endpoint_problem(endpoint)
    with pytest.raises(ConfigError) as err:
        load_config(None, {"zenoh.endpoint": endpoint})
    msg = str(err.value)
    assert msg.startswith(f"invalid zenoh.endpoint: {endpoint!r}") and problem in msg and "--endpoint" in msg
    assert "\n" not in msg
    with pytest.raises(ConfigError, match="--endpoint"):
        ZenohSettings().with_endpoint(endpoint)  # the API path (capture_views' endpoint=) checks it too


@pytest.mark.parametrize("endpoint", GOOD)
def test_good_endpoints_pass(endpoint):
    assert endpoint_problem(endpoint) is None
    assert load_config(None, {"zenoh.endpoint": endpoint}).zenoh.endpoint == endpoint


def test_listen_may_take_port_0_and_lists_are_checked():
    assert ZenohSettings(listen=("tcp/0.0.0.0:0",)).listen == ("tcp/0.0.0.0:0",)  # any free port
    assert "out of range 1-65535" in endpoint_problem("tcp/127.0.0.1:0")
    with pytest.raises(ConfigError, match=r"invalid zenoh\.connect: 'tcp/x:1:2'"):
        load_config(None, {"zenoh.connect": ["tcp/127.0.0.1:7447", "tcp/x:1:2"]})
    kept = ZenohSettings(mode="client").with_endpoint("tcp/10.0.0.1:7447")
    assert kept.model_fields_set == {"mode", "endpoint"}  # client_mode() still sees that the mode was chosen


def test_zenoh_errors_lose_their_wrapper_and_source_paths():
    import json
    import socket

    import zenoh

    from vbm.execution.zconfig import SessionError, loopback_settings, open_session, zenoh_reason

    with pytest.raises(zenoh.ZError) as raw:
        zenoh.Config().insert_json5("listen/endpoints", json.dumps(["foo"]))
    assert "Json5Err" in str(raw.value)  # what zenoh says
    reason = zenoh_reason(raw.value)
    _clean(reason)
    assert reason == "Endpoints must be of the form <protocol>/<address>[?<metadata>][#<config>]: foo"
    with pytest.raises(SessionError) as err:  # an option zenoh refuses is named
        open_session(loopback_settings(options={"transport/no_such_key": 1}), "camera")
    assert str(err.value) == "zenoh refuses zenoh.options['transport/no_such_key'] = 1: unknown key"
    s = loopback_settings()
    port = int(s.endpoint.rpartition(":")[2])
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", port))
        busy.listen()
        with pytest.raises(SessionError) as err:
            open_session(s, "planner")
    msg = str(err.value)
    _clean(msg)
    assert msg.startswith(f"cannot open zenoh session (planner: listen on {s.endpoint}; set by --endpoint")
    assert "Address already in use" in msg and "\n" not in msg


def _apps():
    from vbm.calib.cli import app as calibrate
    from vbm.execution.cameras.cli import app as camera
    from vbm.execution.run_cli import app as run

    return {
        "vbm-calibrate": (calibrate, ["--source", "cameras", "--calib-init", "INIT.yaml", "--timeout", "0.2"]),
        "vbm-camera": (camera, ["sim", "--camera", "cam0"]),
        "vbm-run": (run, ["--episodes", "1"]),
    }


@pytest.mark.parametrize("command", ["vbm-calibrate", "vbm-camera", "vbm-run"])
@pytest.mark.parametrize(("endpoint", "problem"), BAD[:4])
def test_every_command_says_the_same_line(tmp_path, command, endpoint, problem):
    init = tmp_path / "INIT.yaml"
    init.write_text("cameras:\n  cam0:\n    T_world_camera: [[1,0,0,0],[0,1,0,0],[0,0,1,2],[0,0,0,1]]\n")
    app, args = _apps()[command]
    args = [str(init) if a == "INIT.yaml" else a for a in args]
    res = CliRunner().invoke(app, [*args, "--endpoint", endpoint])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 2, res.output
    assert len(lines) == 1 and lines[0].startswith(f"error: invalid zenoh.endpoint: {endpoint!r}"), res.output
    assert problem in lines[0] and "--endpoint" in lines[0]
    _clean(res.output)


def test_as_a_user_sees_it():
    """A process: one line on stderr, exit 2 (vbm-camera, whose bad connect endpoint zenoh only retries)."""
    cmd = [sys.executable, "-m", "vbm.execution.cameras.cli", "sim", "--camera", "cam0", "--endpoint", "tcp/::::"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip().splitlines() == [
        "error: invalid zenoh.endpoint: 'tcp/::::': an IPv6 address goes in brackets, before the port "
        "(--endpoint or zenoh.endpoint: PROTO/HOST:PORT, e.g. tcp/192.168.1.10:7447, tcp/[::1]:7447)"
    ]
