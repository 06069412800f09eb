"""Secure mode (vbm-certs): mutual TLS + access control by certificate name, over loopback, real zenoh.

The planner, the robot and a camera use the role files ``vbm-certs init`` writes; intruders hold a
certificate of the same CA under another role (viewer) or another name, no certificate, a certificate of
another CA, or plain TCP.
"""

import json
import time

import pytest
from typer.testing import CliRunner

from vbm.common.config import ZenohSettings, load_config
from vbm.execution.certs_cli import app as certs_app
from vbm.execution.messages import REJECTED, SUCCEEDED, Goal, Status
from vbm.execution.secure import make_ca, make_leaf, tls_options
from vbm.execution.transport import PlannerLink
from vbm.execution.zconfig import SessionError, free_port, open_session
from vbm.sim.bench.loopback import wait_until


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    res = CliRunner().invoke(certs_app, ["init", str(d), "--robot", "sim", "--cameras", "2", "--endpoint", endpoint])
    assert res.exit_code == 0, res.output
    return d


def _session(settings, role):
    s = open_session(settings, role)
    time.sleep(0.3)
    return s


def test_certs_init_writes_a_ca_certificates_and_role_files_and_refuses_bad_input(certs, tmp_path):
    names = {p.name for p in certs.iterdir()}
    assert {"ca.pem", "ca.key", "planner.pem", "robot-sim.pem", "cam0.key", "viewer.pem"} <= names
    assert {"planner.yaml", "robot.yaml", "cam0.yaml", "cam1.yaml", "viewer.yaml"} <= names
    assert (certs / "ca.key").stat().st_mode & 0o077 == 0  # private keys: owner only
    z = load_config(certs / "robot.yaml").zenoh  # certificate paths resolve next to the config file
    assert z.options["transport/link/tls/connect_certificate"] == str(certs / "robot-sim.pem")
    assert "access_control" in load_config(certs / "planner.yaml").zenoh.options
    assert z.insecure_warning("robot") is None
    again = CliRunner().invoke(certs_app, ["init", str(certs), "--endpoint", z.endpoint])
    assert again.exit_code == 2 and "already holds a CA" in again.output
    bad = CliRunner().invoke(certs_app, ["init", str(tmp_path / "x"), "--endpoint", "tcp/10.0.0.1:7447"])
    assert bad.exit_code == 2 and "tls/HOST:PORT" in bad.output
    assert ZenohSettings(endpoint="tcp/192.0.2.7:7447").insecure_warning("planner").startswith("the planner is on")


def test_only_the_planner_commands_and_only_the_robot_reports(certs, tmp_path):
    from vbm.sim.robot.server import SimRobotServer, reset_sim_robot
    from vbm.sim.world.baselines import nbs
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.scene import sample_scene

    planner_z = load_config(certs / "planner.yaml").zenoh
    ps = _session(planner_z, "planner")
    rs = _session(load_config(certs / "robot.yaml").zenoh, "robot")
    robot = SimRobotServer(rs, planner_z.keys).start()
    pl = PlannerLink(ps, planner_z.keys)
    intruders = []
    try:
        assert pl.wait_robot(5.0)
        # over TLS with access control the robot sees the planner's liveliness token (it stops when it goes)
        assert wait_until(lambda: robot.planner_alive is True, timeout=5.0)
        scene = sample_scene(SceneConfig(), 3)
        reset_sim_robot(ps, planner_z.keys, scene, timeout=3.0, retry_s=10.0)
        pose = nbs(scene).pose
        for i in range(5):  # planner and robot: every goal delivered, over TLS
            assert pl.send_goal(Goal(f"ok-{i}", *pose), ack_timeout=2.0).accepted
            assert pl.wait_result(f"ok-{i}", 10.0).status.state == SUCCEEDED
        # a certificate of the same CA: the viewer's, and one made for another name
        ca_pem, ca_key = make_ca(tmp_path)  # a rogue CA, for later
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization

        real_ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
        real_key = serialization.load_pem_private_key((certs / "ca.key").read_bytes(), None)
        make_leaf(certs, "someone", real_ca, real_key, [])
        keys = planner_z.keys
        for cn in ("viewer", "someone"):
            z = ZenohSettings(mode="client", endpoint=planner_z.endpoint, options=tls_options(cn, False))
            z = z.model_copy(
                update={"options": {k: str(certs / v) if isinstance(v, str) else v for k, v in z.options.items()}}
            )
            s = _session(z, "client")
            intruders.append(s)
            before = robot.handled
            s.put(keys.goal, Goal(f"evil-{cn}", *pose).encode())
            pl.board.expect(f"mine-{cn}")
            s.put(keys.status, Status(f"mine-{cn}", REJECTED, "in_collision: forged").encode())
            replies = list(s.get(keys.sim_reset, payload=b"{}", timeout=1.0))
            time.sleep(0.5)
            assert robot.handled == before, cn  # no goal executed
            assert pl.board.history(f"mine-{cn}") == [], cn  # no status believed
            assert not [r for r in replies if r.ok is not None], cn  # no reset answered
        # no certificate, a rogue CA's certificate, plain TCP: refused at the handshake
        make_leaf(tmp_path, "planner", ca_pem, ca_key, [])
        rogue = {k: (str(tmp_path / v) if isinstance(v, str) else v) for k, v in tls_options("planner", False).items()}
        nocert = {k: v for k, v in rogue.items() if "connect_" not in k}
        nocert["transport/link/tls/root_ca_certificate"] = str(certs / "ca.pem")
        for opts in (rogue, nocert):
            with pytest.raises(SessionError):
                open_session(ZenohSettings(mode="client", endpoint=planner_z.endpoint, options=opts), "client")
        with pytest.raises(SessionError):
            open_session(ZenohSettings(mode="client", endpoint=planner_z.endpoint.replace("tls/", "tcp/")), "client")
        assert pl.send_goal(Goal("still-ok", *pose), ack_timeout=2.0).accepted  # the real pair still works
    finally:
        for s in intruders:
            s.close()
        pl.close()
        robot.stop()
        rs.close()
        ps.close()


def test_only_camera_k_serves_camera_k(certs):
    from test_exec_camlink import ToyCamera

    from vbm.execution.cameras.link import CameraServer, cameras_alive, request_views

    planner_z = load_config(certs / "planner.yaml").zenoh
    keys = planner_z.keys
    ps = _session(planner_z, "planner")
    cs = _session(load_config(certs / "cam0.yaml").zenoh, "camera")
    viewer = _session(load_config(certs / "viewer.yaml").zenoh, "client")
    cam = CameraServer(cs, keys, ToyCamera("cam0", fps=0), preview_hz=0).start()
    try:
        assert wait_until(lambda: "cam0" in cameras_alive(ps, keys, 0.5), timeout=5.0)
        got = request_views(ps, keys, ["cam0"], 3, 5.0)
        assert got["cam0"].view is not None, got["cam0"].error
        # the viewer pretends to be cam1: its token and its view queryable do not reach the planner
        token = viewer.liveliness().declare_token(keys.cam_alive("cam1"))
        fake = viewer.declare_queryable(keys.cam_view("cam1"), lambda q: q.reply(q.key_expr, b"fake"))
        time.sleep(0.5)
        assert "cam1" not in cameras_alive(ps, keys, 0.5)
        got = request_views(ps, keys, ["cam1"], 3, 1.5, topics=False)
        assert got["cam1"].view is None
        # and it may not ask cam0 for a view
        assert [r for r in viewer.get(f"{keys.cam_view('cam0')}?n=2", timeout=1.5) if r.ok is not None] == []
        token.undeclare()
        fake.undeclare()
    finally:
        cam.stop()
        viewer.close()
        cs.close()
        ps.close()


def _robot_serves_cam0(d) -> bool:
    """Does a camera server under the robot's certificate reach the planner (token seen, view answered)?"""
    from test_exec_camlink import ToyCamera

    from vbm.execution.cameras.link import CameraServer, cameras_alive, request_views

    planner_z = load_config(d / "planner.yaml").zenoh
    keys = planner_z.keys
    ps = _session(planner_z, "planner")
    rs = _session(load_config(d / "robot.yaml").zenoh, "robot")
    cam = CameraServer(rs, keys, ToyCamera("cam0", fps=0), preview_hz=0).start()
    try:
        seen = wait_until(lambda: "cam0" in cameras_alive(ps, keys, 0.5), timeout=3.0)
        got = request_views(ps, keys, ["cam0"], 2, 2.0, topics=False)
        return bool(seen) and got["cam0"].view is not None
    finally:
        cam.stop()
        rs.close()
        ps.close()


def test_the_robot_serves_the_cameras_only_with_robot_hosts_cameras(certs, tmp_path):
    assert not _robot_serves_cam0(certs)
    d = tmp_path / "hosted"
    endpoint = f"tls/127.0.0.1:{free_port()}"
    args = ["init", str(d), "--robot", "sim", "--cameras", "2", "--endpoint", endpoint, "--robot-hosts-cameras"]
    assert CliRunner().invoke(certs_app, args).exit_code == 0
    assert _robot_serves_cam0(d)


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--endpoint", "tls/127.0.0.1:0"], "--endpoint 'tls/127.0.0.1:0': the port must be in 1..65535, got 0"),
        (
            ["--endpoint", "tls/127.0.0.1:99999"],
            "--endpoint 'tls/127.0.0.1:99999': the port must be in 1..65535, got 99999",
        ),
        (["--endpoint", "tls/:7447"], "--endpoint must be tls/HOST:PORT (the planner's address), got 'tls/:7447'"),
        (["--endpoint", "tls/[]:7447"], "--endpoint must be tls/HOST:PORT (the planner's address), got 'tls/[]:7447'"),
        (
            ["--endpoint", "tls/a b:7447"],
            "--endpoint 'tls/a b:7447': the host must be a host name (letters, digits, '-', '_' and dots) or an IP "
            "address, got 'a b'",
        ),
        (
            ["--endpoint", "tls/127.0.0.1:7447", "--namespace", "a b"],
            "--namespace 'a b' must be chunks of letters, digits, '_', '.', '-' joined by '/'",
        ),
        (
            ["--endpoint", "tls/127.0.0.1:7447", "--robot", "a b"],
            "--robot 'a b' must be one zenoh key chunk: letters, digits, '_', '.', '-' only",
        ),
        (
            ["--endpoint", "tls/127.0.0.1:7447", "--robot", "a/b"],
            "--robot 'a/b' must be one zenoh key chunk: letters, digits, '_', '.', '-' only",
        ),
    ],
)
def test_certs_init_refuses_a_bad_port_host_or_name_in_one_line(tmp_path, args, says):
    res = CliRunner().invoke(certs_app, ["init", str(tmp_path / "c"), *args])
    assert res.exit_code == 2 and res.output.strip() == f"error: {says}", res.output
    assert "validation error" not in res.output and not (tmp_path / "c").exists()


def test_certs_init_takes_ipv6_hosts_names_and_a_namespace_of_chunks(tmp_path):
    for i, (endpoint, ns) in enumerate([("tls/[::1]:1", "a/b"), ("tls/planner.lan:65535", "vbm")]):
        res = CliRunner().invoke(certs_app, ["init", str(tmp_path / str(i)), "--endpoint", endpoint, "--namespace", ns,
                                             "--cameras", "0"])  # fmt: skip
        assert res.exit_code == 0, res.output
        assert load_config(tmp_path / str(i) / "planner.yaml").zenoh.namespace == ns


def test_vbm_nav2_drives_the_bridge_role_and_no_other_certificate_can_pose_as_nav2(certs):
    """Secure mode with Nav2: vbm-nav2 (robot certificate) calls NavigateToPose on the bridge's certificate
    (the stand-in in the bridge's place); the same stand-in under the viewer's certificate is never reached."""

    from vbm.common.config import Nav2Settings
    from vbm.common.keys import ActionKeys
    from vbm.execution.nav2.adapter import Nav2Adapter
    from vbm.execution.nav2.standin import StandInRobot
    from vbm.execution.zconfig import client_mode

    bridge = json.loads(
        "\n".join(ln for ln in (certs / "bridge.json5").read_text().splitlines() if not ln.startswith("//"))
    )
    assert bridge["plugins"]["ros2dds"]["allow"]["action_servers"] == ["/navigate_to_pose"]
    assert bridge["transport"]["link"]["tls"]["connect_certificate"] == "bridge-sim.pem"
    planner_z = load_config(certs / "planner.yaml").zenoh
    fast = Nav2Settings(probe_s=0.2, pose_period_s=0.05)
    ps = _session(planner_z, "planner")
    opened = [ps]
    try:
        pl = PlannerLink(ps, planner_z.keys)
        rogue = _session(client_mode(load_config(certs / "viewer.yaml").zenoh), "client")
        opened.append(rogue)
        fake = StandInRobot(rogue, ActionKeys()).start()
        rs = _session(client_mode(load_config(certs / "robot.yaml").zenoh), "robot")
        opened.append(rs)
        adapter = Nav2Adapter(rs, planner_z.keys, fast).start()
        assert not pl.wait_robot(2.0)  # the viewer's certificate may not serve the action: nobody answers
        fake.stop()
        bs = _session(load_config(certs / "bridge.yaml").zenoh, "client")
        opened.append(bs)
        standin = StandInRobot(bs, ActionKeys(), speed=5.0).start()
        assert pl.wait_robot(10.0)
        g = Goal(f"tls-{time.time_ns()}", 0.5, 0.5, 0.0)
        assert pl.send_goal(g, ack_timeout=2.0).accepted
        assert pl.wait_result(g.id, 10.0).status.state == SUCCEEDED
        assert len(standin.server.received) == 1
        adapter.stop()
        standin.stop()
        pl.close()
    finally:
        for s in reversed(opened):
            s.close()


def test_a_driver_layout_lets_camera_k_publish_only_camera_k_on_the_drivers_topics(tmp_path):
    """vbm-certs init --camera-layout realsense2_camera: camK (the bridge beside the official driver) may put
    camera/camK/...; another camera's certificate may not, and the planner's file reads that layout."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    args = ["init", str(tmp_path), "--cameras", "2", "--endpoint", endpoint, "--camera-layout", "realsense2_camera"]
    res = CliRunner().invoke(certs_app, args)
    assert res.exit_code == 0, res.output
    cfg = load_config(tmp_path / "planner.yaml")
    layout = cfg.cameras.topics("cam0")
    key = cfg.zenoh.keys.cam_topic("cam0", "color", layout)
    assert key == "camera/cam0/color/image_raw"
    ps = _session(cfg.zenoh, "planner")
    got: list[bytes] = []
    sub = ps.declare_subscriber(key, lambda s: got.append(bytes(s.payload.to_bytes())))
    c0, c1 = (_session(load_config(tmp_path / f"cam{i}.yaml").zenoh, "camera") for i in (0, 1))
    try:
        time.sleep(0.5)
        c1.put(key, b"forged by cam1")
        c0.put(key, b"from cam0")
        assert wait_until(lambda: got, timeout=3.0)
        time.sleep(0.3)
        assert got == [b"from cam0"]
    finally:
        sub.undeclare()
        for s in (c0, c1, ps):
            s.close()
    bad = CliRunner().invoke(certs_app, ["init", str(tmp_path / "x"), "--endpoint", endpoint, "--camera-layout", "x"])
    assert bad.exit_code == 2 and "unknown camera layout 'x'" in bad.output
