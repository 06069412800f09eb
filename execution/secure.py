"""Secure mode: a private CA, one certificate per role, and zenoh configs with mTLS and access control.

``vbm-certs init DIR --robot NAME --cameras N --endpoint tls/HOST:PORT`` writes::

    DIR/ca.pem, DIR/ca.key              the CA (keep ca.key off the robots; it signs new certificates)
    DIR/<role>.pem, DIR/<role>.key      one certificate per role: planner, robot-NAME, bridge-NAME, cam0..camN-1, viewer
    DIR/planner.yaml, DIR/robot.yaml, DIR/camK.yaml, DIR/viewer.yaml   the config file for each role
    DIR/bridge.yaml, DIR/bridge.json5   the robot's zenoh-bridge-ros2dds (its own format; the YAML: the Nav2 stand-in)

Every config file has a ``zenoh`` section with the TLS endpoint and zenoh's own TLS settings (mutual
authentication: each side shows a certificate signed by the CA; plain TCP, no certificate and a
certificate of another CA are refused at the handshake). The planner's file also holds zenoh's access
control policy, enforced by the planner (every robot and camera connects only to it), keyed by the
certificate's common name, default deny:

* only the planner itself may put goals, cancel requests, the ROS 2 goal and reset requests (no remote
  subject may);
* only ``robot-NAME`` may put that robot's status and pose, hold its liveliness token and answer its
  reset queryable;
* only ``camK`` may publish camera K's preview topics, hold its token and answer its view queryable (and,
  with ``--robot-hosts-cameras``, ``robot-NAME``: the simulated robot serves the rig from its process);
* ``robot-NAME`` may also ask the planner for a plan and put the trigger of the next decision;
* ``bridge-NAME`` (zenoh-bridge-ros2dds on the robot, ``DIR/bridge.json5`` in its own format) may serve the
  NavigateToPose action's queryables and publish its feedback / status and ``amcl_pose`` / ``tf``; only
  ``robot-NAME`` (``vbm-nav2``) may call the action and read those topics;
* ``viewer`` may only subscribe (to what the planner publishes or routes to it); it may put nothing and
  query nothing;
* a certificate of this CA with any other name gets nothing.

Cryptography is the ``cryptography`` library's (X.509, EC P-256 keys); the transport's is zenoh's (rustls).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import re
from pathlib import Path

from vbm.common.config import ZenohSettings, validate
from vbm.common.keys import CAMERA_TOPICS, ActionKeys, CameraTopics, Keys, camera_layout, check_chunk, check_key

PLANNER, VIEWER = "planner", "viewer"
VALID_DAYS = 825  # the longest leaf validity browsers accept; renew with `vbm-certs init --force`


def robot_cn(robot: str) -> str:
    return f"robot-{check_chunk(robot, 'robot name')}"


def _name(cn: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name(
        [x509.NameAttribute(NameOID.COMMON_NAME, cn), x509.NameAttribute(NameOID.ORGANIZATION_NAME, "vbm")]
    )


def _write_key(path: Path, key) -> None:
    from cryptography.hazmat.primitives import serialization

    path.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    path.chmod(0o600)


def _write_cert(path: Path, cert) -> None:
    from cryptography.hazmat.primitives import serialization

    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def make_ca(out: Path, days: int = 3650):
    """A self-signed CA -> (certificate, key); written to ``out/ca.pem`` and ``out/ca.key`` (mode 600)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec

    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    name = _name("vbm-ca")
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    _write_cert(out / "ca.pem", cert)
    _write_key(out / "ca.key", key)
    return cert, key


def make_leaf(out: Path, cn: str, ca_cert, ca_key, hosts: list[str], days: int = VALID_DAYS) -> tuple[Path, Path]:
    """A certificate for common name ``cn`` signed by the CA, usable as TLS server and client; ``hosts``
    (names or IP addresses) go into its subject alternative names. -> (cert path, key path)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    sans = []
    for h in dict.fromkeys([*hosts, cn]):
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(True, False, False, False, False, False, False, False, False), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False
        )
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    crt, k = out / f"{cn}.pem", out / f"{cn}.key"
    _write_cert(crt, cert)
    _write_key(k, key)
    return crt, k


def tls_options(cn: str, listen: bool) -> dict:
    """zenoh config paths -> values for mutual TLS as ``cn`` (``listen``: the planner's listener side); file
    names relative to the folder of the config file that holds them."""
    base = "transport/link/tls"
    cert, key = f"{cn}.pem", f"{cn}.key"  # relative to the config file (common.config.load_config)
    opts = {
        f"{base}/root_ca_certificate": "ca.pem",
        f"{base}/enable_mtls": True,
        f"{base}/connect_certificate": cert,
        f"{base}/connect_private_key": key,
        f"{base}/verify_name_on_connect": True,
    }
    if listen:
        opts[f"{base}/listen_certificate"] = cert
        opts[f"{base}/listen_private_key"] = key
    return opts


def _rule(rid: str, messages: list[str], flows: list[str], keys: list[str]) -> dict:
    return {"id": rid, "permission": "allow", "messages": messages, "flows": flows, "key_exprs": keys}


def bridge_cn(robot: str) -> str:
    """The certificate common name of the zenoh-bridge-ros2dds of robot ``robot``."""
    return f"bridge-{check_chunk(robot, 'robot name')}"


def access_policy(
    keys: Keys,
    robot: str,
    cameras: list[str],
    robot_hosts_cameras: bool = False,
    ros_namespace: str = "",
    camera_topics: CameraTopics | None = None,
) -> dict:
    """zenoh's ``access_control`` section for the planner (see module doc): default deny; per remote role
    (by certificate common name) the messages it may send (ingress) and receive (egress).

    ``robot_hosts_cameras``: the robot's certificate may also serve every camera (the simulated robot,
    ``vbm-robot --sim --cameras N``, renders the rig in its own process); off, only camK serves camK.
    ``camera_topics``: where the cameras publish (a driver's layout, :func:`vbm.common.keys.camera_layout`;
    default our camera processes' keys): camK may publish camera K's topics there."""
    rb = robot_cn(robot)
    rules, subjects, policies = [], [], []
    ak = ActionKeys(ros_namespace=ros_namespace)

    def grant(subject: str, cn: str | list[str], rule_list: list[dict]) -> None:
        rules.extend(rule_list)
        subjects.append({"id": subject, "cert_common_names": [cn] if isinstance(cn, str) else cn})
        policies.append({"id": f"{subject}-policy", "rules": [r["id"] for r in rule_list], "subjects": [subject]})

    grant("robot", rb, _robot_rules(keys, ak))
    grant("bridge", bridge_cn(robot), _bridge_rules(ak))
    for cam in cameras:
        grant(f"camera-{cam}", [cam, rb] if robot_hosts_cameras else cam, _camera_rules(keys, cam, camera_topics))
    grant("viewer", VIEWER, _viewer_rules(keys, cameras, camera_topics))
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _nav2_keys(ak: ActionKeys) -> tuple[list[str], list[str]]:
    """The NavigateToPose queryables and the Nav2 topics that ``vbm-nav2`` reads, as the bridge names them."""
    return [ak.send_goal, ak.cancel_goal, ak.get_result], [ak.feedback, ak.status, ak.amcl_pose, ak.tf, ak.tf_static]


def _robot_rules(keys: Keys, ak: ActionKeys) -> list[dict]:
    """``robot-NAME``: the robot of our key layout (the simulated robot, or ``vbm-nav2``)."""
    robot_out = [keys.status, keys.pose]
    robot_in = [keys.goal, keys.ros_goal_key, keys.cancel]
    action, ros_topics = _nav2_keys(ak)
    watch = ["declare_liveliness_subscriber", "liveliness_query"]
    return [
        _rule("robot-puts", ["put"], ["ingress"], robot_out),
        _rule("robot-gets-goals", ["put"], ["egress"], robot_in),
        _rule("robot-subscribes", ["declare_subscriber"], ["ingress"], robot_in),
        _rule("robot-is-subscribed", ["declare_subscriber"], ["egress"], robot_out),
        _rule("robot-token", ["liveliness_token"], ["ingress"], [keys.alive]),
        _rule("robot-token-watched", watch, ["egress"], [keys.alive]),
        # the robot watches the planner's token (a robot whose planner is gone stops its goal)
        _rule("robot-watches-planner", watch, ["ingress"], [keys.planner_alive]),
        _rule("robot-sees-planner", ["liveliness_token"], ["egress"], [keys.planner_alive]),
        _rule("robot-reset-queryable", ["declare_queryable", "reply"], ["ingress"], [keys.sim_reset]),
        _rule("robot-reset-query", ["query"], ["egress"], [keys.sim_reset]),
        # a robot may ask for a plan or the next decision (vbm-run --trigger)
        _rule("robot-asks", ["query"], ["ingress"], [keys.plan]),
        _rule("robot-gets-plans", ["reply"], ["egress"], [keys.plan]),
        _rule("robot-triggers", ["put"], ["ingress"], [keys.trigger]),
        # vbm-nav2 (this certificate) drives Nav2 through the bridge: NavigateToPose, amcl_pose and tf
        _rule("robot-calls-nav2", ["query"], ["ingress"], action),
        _rule("robot-gets-nav2-replies", ["reply"], ["egress"], action),
        _rule("robot-subscribes-nav2", ["declare_subscriber"], ["ingress"], ros_topics),
        _rule("robot-gets-nav2-topics", ["put"], ["egress"], ros_topics),
    ]


def _bridge_rules(ak: ActionKeys) -> list[dict]:
    """``bridge-NAME``: zenoh-bridge-ros2dds on the robot serves the action and publishes the Nav2 topics."""
    action, ros_topics = _nav2_keys(ak)
    return [
        _rule("bridge-action-queryables", ["declare_queryable", "reply"], ["ingress"], action),
        _rule("bridge-action-called", ["query"], ["egress"], action),
        _rule("bridge-publishes", ["put"], ["ingress"], ros_topics),
        _rule("bridge-is-subscribed", ["declare_subscriber"], ["egress"], ros_topics),
        # the planner's live TF (execution/tf_live.py) to the robot's ROS 2 side: RViz, Foxglove
        _rule("bridge-subscribes-tf", ["declare_subscriber"], ["ingress"], [ak.tf, ak.tf_static]),
        _rule("bridge-gets-tf", ["put"], ["egress"], [ak.tf, ak.tf_static]),
    ]


def _camera_rules(keys: Keys, cam: str, layout: CameraTopics | None = None) -> list[dict]:
    """``camK``: camera K's topics (in ``layout``), its token and its view queryable."""
    topics = [keys.cam_topic(cam, t, layout) for t in CAMERA_TOPICS]
    view, alive = keys.cam_view(cam), keys.cam_alive(cam)
    watch = ["declare_liveliness_subscriber", "liveliness_query"]
    return [
        _rule(f"{cam}-puts", ["put"], ["ingress"], topics),
        _rule(f"{cam}-is-subscribed", ["declare_subscriber"], ["egress"], topics),
        _rule(f"{cam}-token", ["liveliness_token"], ["ingress"], [alive]),
        _rule(f"{cam}-token-watched", watch, ["egress"], [alive, keys.all_cams_alive]),
        _rule(f"{cam}-view-queryable", ["declare_queryable", "reply"], ["ingress"], [view]),
        _rule(f"{cam}-view-query", ["query"], ["egress"], [view]),
    ]


def _viewer_rules(keys: Keys, cameras: list[str], layout: CameraTopics | None = None) -> list[dict]:
    """``viewer``: may subscribe to everything, send nothing."""
    cams = [f"{c}/**" for c in cameras] + [keys.cam_topic(c, t, layout) for c in cameras for t in CAMERA_TOPICS]
    everything = [f"{keys.namespace}/**", keys.ros_goal_key, *dict.fromkeys(cams)]
    return [
        _rule("viewer-subscribes", ["declare_subscriber", "declare_liveliness_subscriber"], ["ingress"], everything),
        _rule("viewer-receives", ["put", "liveliness_token"], ["egress"], everything),
    ]


_HOST = re.compile(r"^[A-Za-z0-9_]([A-Za-z0-9_-]*[A-Za-z0-9_])?(\.[A-Za-z0-9_]([A-Za-z0-9_-]*[A-Za-z0-9_])?)*$")


def parse_tls_endpoint(endpoint: str) -> tuple[str, int]:
    """``tls/HOST:PORT`` (HOST a name, an IPv4 address or a bracketed IPv6 one; PORT 1..65535) -> (host, port).

    Raises:
        ValueError: anything else (one line naming ``--endpoint`` and what is allowed).
    """
    proto, _, rest = endpoint.partition("/")
    host, _, port = rest.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if proto != "tls" or not host or not (port.isascii() and port.isdigit()):
        raise ValueError(f"--endpoint must be tls/HOST:PORT (the planner's address), got {endpoint!r}")
    if not 1 <= int(port) <= 65535:
        raise ValueError(f"--endpoint {endpoint!r}: the port must be in 1..65535, got {int(port)}")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if len(host) > 253 or not _HOST.match(host):
            raise ValueError(
                f"--endpoint {endpoint!r}: the host must be a host name (letters, digits, '-', '_' and dots) or "
                f"an IP address, got {host!r}"
            ) from None
    return host, int(port)


def role_files(
    out: Path,
    robot: str,
    cameras: int,
    endpoint: str,
    namespace: str = "vbm",
    force: bool = False,
    robot_hosts_cameras: bool = False,
    camera_preset: str = "vbm",
) -> dict[str, Path]:
    """Make the CA, a certificate per role and a config file per role in ``out`` (see module doc).
    ``camera_preset``: the cameras' topic layout (:data:`vbm.common.keys.CAMERA_LAYOUTS`: our camera processes,
    or an official ROS 2 driver behind a bridge on the camera's host with the camK certificate); the planner's
    file then reads the cameras there (``cameras: {layout: ...}``).

    Returns:
        role -> config file (``planner``, ``robot``, ``cam0`` .., ``viewer``).
    Raises:
        ValueError: the endpoint is not ``tls/HOST:PORT`` (:func:`parse_tls_endpoint`), the robot name is not one
            key chunk or the namespace not a key, or ``out`` already holds
            a CA (``force`` replaces it: every role then needs its new files).
    """
    import yaml

    host, _ = parse_tls_endpoint(endpoint)
    if cameras < 0 or cameras > 64:
        raise ValueError(f"--cameras must be in 0..64, got {cameras}")
    check_chunk(robot, "--robot")
    check_key(namespace, "--namespace")
    layout = camera_layout(camera_preset)  # KeyError_ (a ValueError): an unknown preset
    zs = validate(ZenohSettings, {"endpoint": endpoint, "robot": robot, "namespace": namespace}, "zenoh")
    out = Path(out)
    if (out / "ca.key").exists() and not force:
        raise ValueError(f"{out} already holds a CA (ca.key); use --force to replace every certificate in it")
    out.mkdir(parents=True, exist_ok=True)
    ca, ca_key = make_ca(out)
    cams = [f"cam{i}" for i in range(cameras)]
    roles = {PLANNER: PLANNER, "robot": robot_cn(robot), "bridge": bridge_cn(robot), **{c: c for c in cams}}
    roles[VIEWER] = VIEWER
    for cn in roles.values():
        make_leaf(out, cn, ca, ca_key, [host, "localhost", "127.0.0.1"] if cn == PLANNER else [])
    files = {}
    for role, cn in roles.items():
        options = tls_options(cn, listen=role == PLANNER)
        if role == PLANNER:
            options["access_control"] = access_policy(zs.keys, robot, cams, robot_hosts_cameras, camera_topics=layout)
        section = {"endpoint": endpoint, "robot": robot, "namespace": namespace, "options": options}
        if role in (VIEWER, "bridge"):
            section["mode"] = "client"  # the planner routes to its clients
        tree = {"zenoh": section}
        if role == PLANNER and camera_preset != "vbm":
            tree["cameras"] = {"layout": camera_preset}
        files[role] = out / f"{role}.yaml"
        header = f"# vbm secure mode: the {role} role (certificate common name {cn}); made by vbm-certs init\n"
        files[role].write_text(header + yaml.safe_dump(tree, sort_keys=False, width=200))
    files["bridge.json5"] = out / "bridge.json5"
    files["bridge.json5"].write_text(bridge_config(endpoint, robot))
    return files


def bridge_config(endpoint: str, robot: str, ros_namespace: str = "") -> str:
    """zenoh-bridge-ros2dds's own config file (JSON5, bridge 1.x) for the robot's side in secure mode: a client
    of the planner with the ``bridge-NAME`` certificate, routing only what ``vbm-nav2`` needs (the Nav2
    NavigateToPose action server and the amcl_pose / tf topics). Run on the robot: ``zenoh-bridge-ros2dds -c
    bridge.json5`` from the folder that holds the certificates."""
    import json

    cn = bridge_cn(robot)
    ns = f"/{ros_namespace}" if ros_namespace else "/"
    cfg = {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": "ca.pem",
                    "enable_mtls": True,
                    "connect_certificate": f"{cn}.pem",
                    "connect_private_key": f"{cn}.key",
                    "verify_name_on_connect": True,
                }
            }
        },
        "plugins": {
            "ros2dds": {
                "namespace": ns,
                "allow": {
                    "publishers": ["/amcl_pose", "/tf", "/tf_static"],
                    "subscribers": ["/tf", "/tf_static"],  # the planner's live TF, for RViz / Foxglove
                    "service_servers": [],
                    "service_clients": [],
                    "action_servers": ["/navigate_to_pose"],
                    "action_clients": [],
                },
                # a long navigation: the bridge's get_result must wait as long as vbm-nav2 does
                "queries_timeout": {"default": 5.0, "actions": {"get_result": 600.0}},
            }
        },
    }
    head = (
        f"// zenoh-bridge-ros2dds (tested layout: version 1.10) on robot {robot!r}, secure mode; made by vbm-certs "
        "init.\n// Run it from this folder: zenoh-bridge-ros2dds -c bridge.json5\n"
    )
    return head + json.dumps(cfg, indent=2) + "\n"
