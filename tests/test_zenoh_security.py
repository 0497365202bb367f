"""Who may talk: the router's access control, user-password authentication and TLS.

Real Zenoh sessions on 127.0.0.1 only: a Python session in ``mode="router"`` enforces
the shipped ACL (deploy/zenoh/); the gateway, the actuator side and a rogue are
clients with explicit endpoints, multicast scouting and gossip off.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import pytest
import zenoh
from gatewaytoml import engine_toml
from netutil import free_port, wait_for
from roverguard.adapters.zenoh_bridge import session_config
from roverguard.adapters.zenoh_security import (
    SecurityConfigError,
    build_config,
    load_access_control,
    read_usrpwd_file,
    router_config,
)
from roverguard.schemas.config import GatewayConfig
from roverguard.schemas.zenoh import ZenohConfig

DEPLOY = Path(__file__).resolve().parent.parent / "deploy" / "zenoh"
ACL = DEPLOY / "acl.json5"
ROUTER = DEPLOY / "router.json5"
CLIENT = DEPLOY / "client.json5"
GEN_CERTS = DEPLOY / "gen-certs.sh"

SETPOINT = "roverguard/rover1/setpoint"
COMMAND = "roverguard/rover1/command"
IDENTITIES = ("controller", "gateway", "vehicle", "operator")


def _secret(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    path.chmod(0o600)
    return path


@pytest.fixture
def secrets(tmp_path: Path) -> dict[str, Path]:
    """The router's dictionary and one ``user:password`` file per identity."""
    passwords = {name: f"{name}-pw-{os.urandom(6).hex()}" for name in IDENTITIES}
    files = {
        name: _secret(tmp_path / f"{name}.usrpwd", f"{name}:{pw}\n")
        for name, pw in passwords.items()
    }
    files["dictionary"] = _secret(
        tmp_path / "users.txt", "".join(f"{n}:{p}\n" for n, p in passwords.items())
    )
    # The gateway's name with the controller's password: must not authenticate.
    files["forged"] = _secret(tmp_path / "forged.usrpwd", f"gateway:{passwords['controller']}\n")
    return files


@dataclass
class Sink:
    """Payloads received by one subscriber, thread-safe."""

    payloads: list[bytes] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.payloads.append(sample.payload.to_bytes())

    def has(self, payload: bytes) -> bool:
        with self.lock:
            return payload in self.payloads

    def snapshot(self) -> list[bytes]:
        with self.lock:
            return list(self.payloads)


class Topology:
    """Opens sessions and closes them all, newest first, router last."""

    def __init__(self) -> None:
        self._stack = contextlib.ExitStack()

    def open(self, conf: zenoh.Config) -> zenoh.Session:
        session = zenoh.open(conf)
        self._stack.callback(session.close)
        return session

    def subscribe(self, session: zenoh.Session, key: str) -> Sink:
        sink = Sink()
        subscriber = session.declare_subscriber(key, sink)
        self._stack.callback(subscriber.undeclare)
        return sink

    def close(self) -> None:
        self._stack.close()


@pytest.fixture
def topology() -> Iterator[Topology]:
    top = Topology()
    try:
        yield top
    finally:
        top.close()


def deliver(session: zenoh.Session, key: str, sink: Sink, tag: str, timeout: float = 5.0) -> bool:
    """Put distinct probes every 50 ms until ``sink`` receives one (bounded wait)."""
    deadline = time.monotonic() + timeout
    n = 0
    while time.monotonic() < deadline:
        probe = f"{tag}-{n}".encode()
        session.put(key, probe)
        if wait_for(lambda p=probe: sink.has(p), timeout=0.05):  # type: ignore[misc]
            return True
        n += 1
    return False


def assert_denied(put: Callable[[bytes], None], legit: Callable[[bytes], None], sink: Sink) -> None:
    """``put`` a forbidden payload, then a legit marker on a path known to work; once
    the marker arrived (bounded), the forbidden payload must not have."""
    forbidden = b"forbidden-" + os.urandom(4).hex().encode()
    for _ in range(3):
        put(forbidden)
    marker = b"marker-" + os.urandom(4).hex().encode()
    legit(marker)
    assert wait_for(lambda: sink.has(marker), timeout=5.0), "legit marker never arrived"
    time.sleep(0.1)  # a forbidden put sent earlier would be in by now
    assert forbidden not in sink.snapshot()


def client(
    endpoint: str, *, usrpwd: Path | None = None, tls: dict[str, Path] | None = None
) -> zenoh.Config:
    """A client config as a roverguard component builds it (build_config)."""
    tls = tls or {}
    return build_config(
        ZenohConfig(
            mode="client",
            connect=[endpoint],
            usrpwd_file=str(usrpwd or ""),
            tls_root_ca_file=str(tls.get("ca", "")),
            tls_cert_file=str(tls.get("cert", "")),
            tls_key_file=str(tls.get("key", "")),
        )
    )


def try_open(top: Topology, conf: zenoh.Config) -> zenoh.Session | None:
    """The session, or None when the router refuses it."""
    try:
        return top.open(conf)
    except zenoh.ZError:
        return None


# -- usrpwd + ACL over TCP (always runs) --------------------------------------------


@dataclass
class AclNetwork:
    """A router with the ACL and the usrpwd dictionary, in the test's topology."""

    topology: Topology
    secrets: dict[str, Path]
    endpoint: str

    def join(self, role: str) -> zenoh.Session:
        """A client session of the router with ``role``'s credentials."""
        return self.topology.open(client(self.endpoint, usrpwd=self.secrets[role]))


@pytest.fixture
def acl(topology: Topology, secrets: dict[str, Path]) -> AclNetwork:
    """The ACL router on a free loopback TCP port."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    topology.open(
        router_config(
            listen=[endpoint], access_control_file=ACL, dictionary_file=secrets["dictionary"]
        )
    )
    return AclNetwork(topology, secrets, endpoint)


@pytest.mark.network
def test_only_the_gateway_reaches_the_actuator(topology: Topology, acl: AclNetwork) -> None:
    endpoint = acl.endpoint
    gateway = acl.join("gateway")
    setpoints = topology.subscribe(gateway, SETPOINT)
    actuator = acl.join("vehicle")
    commands = topology.subscribe(actuator, COMMAND)
    controller = acl.join("controller")

    # (4) positive control: the gateway's command reaches the actuator.
    assert deliver(gateway, COMMAND, commands, "command"), "gateway command not delivered"
    # (3) the controller's setpoint reaches the gateway.
    assert deliver(controller, SETPOINT, setpoints, "setpoint"), "setpoint not delivered"

    def legit(marker: bytes) -> None:
        gateway.put(COMMAND, marker)

    # (1) no credentials, or a wrong password: refused at the handshake, or at least
    # nothing it puts reaches the actuator.
    for conf in (client(endpoint), client(endpoint, usrpwd=acl.secrets["forged"])):
        rogue = try_open(topology, conf)
        if rogue is not None:
            assert_denied(lambda p, r=rogue: r.put(COMMAND, p), legit, commands)  # type: ignore[misc]

    # (2) the controller's own credentials: may put setpoints, not commands.
    rogue = acl.join("controller")
    assert_denied(lambda p: rogue.put(COMMAND, p), legit, commands)
    # ... nor state (trusted sensing), nor plan (the operator's) at the gateway.
    for key in ("roverguard/rover1/state", "roverguard/rover1/plan"):
        inputs = topology.subscribe(gateway, key)
        assert_denied(
            lambda p, k=key: rogue.put(k, p),  # type: ignore[misc]
            lambda m: controller.put(SETPOINT, m),
            setpoints,
        )
        assert inputs.snapshot() == []
    # A rogue subscriber on a wildcard hears no command.
    eavesdrop = topology.subscribe(rogue, "roverguard/**")
    assert deliver(gateway, COMMAND, commands, "after-eavesdrop")
    assert eavesdrop.snapshot() == []


@pytest.mark.network
def test_without_acl_the_rogue_put_would_arrive(
    topology: Topology, secrets: dict[str, Path]
) -> None:
    """Control for the test above: the same topology without access control delivers
    the controller's command put, so the denial there is the ACL's doing."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    topology.open(router_config(listen=[endpoint], dictionary_file=secrets["dictionary"]))
    actuator = topology.open(client(endpoint, usrpwd=secrets["vehicle"]))
    commands = topology.subscribe(actuator, COMMAND)
    rogue = topology.open(client(endpoint, usrpwd=secrets["controller"]))
    assert deliver(rogue, COMMAND, commands, "unguarded")


@pytest.mark.network
def test_gateway_as_router_enforces_the_acl(topology: Topology, secrets: dict[str, Path]) -> None:
    """``mode = "router"``: the gateway hosts the network and is the enforcement point;
    its own (local) subscriptions and publications are not filtered."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    gateway = topology.open(
        build_config(
            ZenohConfig(
                mode="router",
                listen=[endpoint],
                usrpwd_file=str(secrets["dictionary"]),
                access_control_file=str(ACL),
            )
        )
    )
    setpoints = topology.subscribe(gateway, SETPOINT)
    actuator = topology.open(client(endpoint, usrpwd=secrets["vehicle"]))
    commands = topology.subscribe(actuator, COMMAND)
    controller = topology.open(client(endpoint, usrpwd=secrets["controller"]))
    assert deliver(gateway, COMMAND, commands, "command")
    assert deliver(controller, SETPOINT, setpoints, "setpoint")
    assert_denied(lambda p: controller.put(COMMAND, p), lambda m: gateway.put(COMMAND, m), commands)
    assert try_open(topology, client(endpoint)) is None  # no credentials: refused


@pytest.mark.network
def test_status_query_and_decisions_reach_the_operator_only(acl: AclNetwork) -> None:
    gateway = acl.join("gateway")

    def on_query(query: zenoh.Query) -> None:
        query.reply("roverguard/rover1/status", b"ok")

    queryable = gateway.declare_queryable("roverguard/rover1/status", on_query)
    try:
        operator = acl.join("operator")
        decisions = acl.topology.subscribe(operator, "roverguard/rover1/decision")
        assert deliver(gateway, "roverguard/rover1/decision", decisions, "decision")

        def replies(session: zenoh.Session) -> list[bytes]:
            return [
                r.ok.payload.to_bytes()
                for r in session.get("roverguard/rover1/status", timeout=1.0)
                if r.ok is not None
            ]

        assert wait_for(lambda: replies(operator) == [b"ok"], timeout=5.0)
        controller = acl.join("controller")
        assert replies(controller) == []
    finally:
        queryable.undeclare()  # type: ignore[no-untyped-call]


# -- mutual TLS + usrpwd + ACL: the shipped router.json5 -----------------------------


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if shutil.which("openssl") is None or shutil.which("bash") is None:
        pytest.skip("the openssl CLI (and bash) are needed to generate test certificates")
    out = tmp_path_factory.mktemp("certs")
    subprocess.run(
        ["bash", str(GEN_CERTS), str(out), "localhost", "127.0.0.1"],
        check=True,
        capture_output=True,
        env={**os.environ, "DAYS": "2"},
        timeout=60,
    )
    return out


def identity(certs: Path, name: str) -> dict[str, Path]:
    return {"ca": certs / "ca.pem", "cert": certs / f"{name}.pem", "key": certs / f"{name}.key"}


@pytest.mark.network
def test_mtls_router_binds_certificate_and_password(
    topology: Topology, secrets: dict[str, Path], certs: Path
) -> None:
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    topology.open(
        router_config(
            config_file=ROUTER,  # the shipped ACL, mTLS and tls-only protocols
            listen=[endpoint],
            dictionary_file=secrets["dictionary"],
            tls_root_ca_file=certs / "ca.pem",
            tls_cert_file=certs / "router.pem",
            tls_key_file=certs / "router.key",
        )
    )
    gateway = topology.open(
        client(endpoint, usrpwd=secrets["gateway"], tls=identity(certs, "gateway"))
    )
    setpoints = topology.subscribe(gateway, SETPOINT)
    actuator = topology.open(
        client(endpoint, usrpwd=secrets["vehicle"], tls=identity(certs, "vehicle"))
    )
    commands = topology.subscribe(actuator, COMMAND)
    controller = topology.open(
        client(endpoint, usrpwd=secrets["controller"], tls=identity(certs, "controller"))
    )
    assert deliver(gateway, COMMAND, commands, "command")
    assert deliver(controller, SETPOINT, setpoints, "setpoint")

    def legit(marker: bytes) -> None:
        gateway.put(COMMAND, marker)

    # Plain TCP is not served at all; TLS without a client certificate is refused.
    assert try_open(topology, client(f"tcp/127.0.0.1:{port}", usrpwd=secrets["gateway"])) is None
    no_cert = {"ca": certs / "ca.pem"}
    assert try_open(topology, client(endpoint, usrpwd=secrets["gateway"], tls=no_cert)) is None
    # The gateway's certificate without its password: refused at the handshake.
    assert try_open(topology, client(endpoint, tls=identity(certs, "gateway"))) is None
    # The controller's certificate with the gateway's password: no subject matches
    # both (common name AND user name), so default deny.
    mixed = topology.open(
        client(endpoint, usrpwd=secrets["gateway"], tls=identity(certs, "controller"))
    )
    assert_denied(lambda p: mixed.put(COMMAND, p), legit, commands)
    # The controller's certificate and password: setpoints only.
    assert_denied(lambda p: controller.put(COMMAND, p), legit, commands)


# -- configuration building (no sockets) ---------------------------------------------


def _json(conf: zenoh.Config, key: str) -> object:
    return json.loads(conf.get_json(key))


def test_build_config_sets_the_verified_keys(secrets: dict[str, Path], tmp_path: Path) -> None:
    for name in ("ca.pem", "me.pem"):
        (tmp_path / name).write_text("not parsed until a TLS link opens\n")
    key = _secret(tmp_path / "me.key", "private\n")
    conf = build_config(
        ZenohConfig(
            mode="client",
            connect=["tls/localhost:7447"],
            usrpwd_file="gateway.usrpwd",
            tls_root_ca_file="ca.pem",
            tls_cert_file="me.pem",
            tls_key_file="me.key",
            access_control_file=str(ACL),
        ),
        base_dir=tmp_path,
    )
    user, password = read_usrpwd_file(secrets["gateway"])
    assert _json(conf, "mode") == "client"
    assert _json(conf, "connect/endpoints") == ["tls/localhost:7447"]
    assert _json(conf, "scouting/multicast/enabled") is False
    assert _json(conf, "scouting/gossip/enabled") is False
    assert _json(conf, "transport/auth/usrpwd/user") == user == "gateway"
    assert _json(conf, "transport/auth/usrpwd/password") == password
    assert _json(conf, "transport/link/tls") == {
        **json.loads(zenoh.Config().get_json("transport/link/tls")),
        "root_ca_certificate": str(tmp_path / "ca.pem"),
        "connect_certificate": str(tmp_path / "me.pem"),
        "connect_private_key": str(key),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }
    assert _json(conf, "access_control") == load_access_control(ACL)


def test_config_file_is_merged_under_our_settings(tmp_path: Path) -> None:
    conf = build_config(ZenohConfig(mode="client", config_file=str(CLIENT)))
    assert _json(conf, "connect/endpoints") == ["tls/router.local:7447"]  # the file's
    assert _json(conf, "transport/link/protocols") == ["tls"]
    ours = build_config(
        ZenohConfig(connect=["tls/127.0.0.1:9"], config_file=str(CLIENT), multicast_scouting=False)
    )
    assert _json(ours, "mode") == "peer"
    assert _json(ours, "connect/endpoints") == ["tls/127.0.0.1:9"]
    base = session_config(mode="peer", connect=["tls/127.0.0.1:9"])
    for key in ("scouting/multicast/enabled", "scouting/gossip/enabled", "listen/endpoints"):
        assert _json(ours, key) == _json(base, key)
    # Without a file, build_config is session_config.
    plain = build_config(ZenohConfig(mode="client", connect=["tcp/127.0.0.1:9"]))
    same = session_config(mode="client", connect=["tcp/127.0.0.1:9"])
    for key in ("mode", "connect", "listen", "scouting", "transport", "access_control"):
        assert plain.get_json(key) == same.get_json(key)


def test_secrets_come_from_private_files_only(tmp_path: Path) -> None:
    inline = tmp_path / "inline.json5"
    inline.write_text('{ transport: { auth: { usrpwd: { user: "u", password: "p" } } } }')
    with pytest.raises(SecurityConfigError, match="inline"):
        build_config(ZenohConfig(config_file=str(inline)))
    readable = tmp_path / "readable.usrpwd"
    readable.write_text("gateway:pw\n")
    readable.chmod(0o644)
    with pytest.raises(SecurityConfigError, match="other users"):
        build_config(ZenohConfig(usrpwd_file=str(readable)))
    with pytest.raises(SecurityConfigError, match="no such file"):
        build_config(ZenohConfig(usrpwd_file=str(tmp_path / "missing")))
    empty = _secret(tmp_path / "empty.usrpwd", "# comment only\n\n")
    with pytest.raises(SecurityConfigError, match="user:password"):
        read_usrpwd_file(empty)
    spaced = _secret(tmp_path / "spaced.usrpwd", "\n# who\n op : pass: word \n")
    assert read_usrpwd_file(spaced) == ("op", " pass: word ")
    (tmp_path / "ca.pem").write_text("x")
    with pytest.raises(SecurityConfigError, match="both"):
        build_config(ZenohConfig(tls_root_ca_file=str(tmp_path / "ca.pem"), tls_cert_file="c"))
    with pytest.raises(SecurityConfigError, match="root_ca"):
        build_config(ZenohConfig(tls_cert_file="c", tls_key_file="k"))


def test_acl_is_default_deny_and_router_json5_matches_it(tmp_path: Path) -> None:
    acl = load_access_control(ACL)
    shipped = load_access_control(ROUTER)
    assert shipped["rules"] == acl["rules"]
    assert shipped["policies"] == acl["policies"]
    assert [s["usernames"] for s in shipped["subjects"]] == [
        s["usernames"] for s in acl["subjects"]
    ]
    for subject in shipped["subjects"]:  # certificate AND user name, the same identity
        assert subject["cert_common_names"] == subject["usernames"] == [subject["id"]]
    router = zenoh.Config.from_file(str(ROUTER))
    assert _json(router, "transport/link/protocols") == ["tls"]
    assert _json(router, "transport/link/tls/enable_mtls") is True
    assert _json(router, "scouting/multicast/enabled") is False
    assert _json(router, "scouting/gossip/enabled") is False

    # Who may put what: the table, read off the ACL.
    rules = {rule["id"]: rule for rule in acl["rules"]}

    def may(subject: str, message: str, flow: str) -> set[str]:
        keys: set[str] = set()
        for policy in acl["policies"]:
            if subject in policy["subjects"]:
                for rule_id in policy["rules"]:
                    rule = rules[rule_id]
                    if message in rule["messages"] and flow in rule["flows"]:
                        assert rule["permission"] == "allow"
                        keys |= {k.rsplit("/", 1)[1] for k in rule["key_exprs"]}
        return keys

    assert may("controller", "put", "ingress") == {"setpoint"}
    assert may("gateway", "put", "ingress") == {"command", "decision"}
    assert may("vehicle", "put", "ingress") == {"state"}
    assert may("operator", "put", "ingress") == {"plan"}
    assert may("controller", "declare_subscriber", "ingress") == set()
    assert may("vehicle", "declare_subscriber", "ingress") == {"command"}

    allow = tmp_path / "allow.json5"
    allow.write_text('{ access_control: { enabled: true, default_permission: "allow" } }')
    with pytest.raises(SecurityConfigError, match="deny"):
        load_access_control(allow)
    disabled = tmp_path / "disabled.json5"
    disabled.write_text("{ access_control: { enabled: false } }")
    with pytest.raises(SecurityConfigError, match="enabled"):
        load_access_control(disabled)


def test_gateway_toml_accepts_the_security_fields() -> None:
    toml = f"""
plan = "plan.toml"
{engine_toml()}[zenoh]
mode = "client"
connect = ["tls/router.local:7447"]
usrpwd_file = "/etc/roverguard/zenoh/gateway.usrpwd"
tls_root_ca_file = "/etc/roverguard/zenoh/ca.pem"
tls_cert_file = "/etc/roverguard/zenoh/gateway.pem"
tls_key_file = "/etc/roverguard/zenoh/gateway.key"
""".encode()
    config = msgspec.toml.decode(toml, type=GatewayConfig)
    assert config.zenoh is not None
    assert config.zenoh.tls_verify_name is True
    assert config.zenoh.config_file == config.zenoh.access_control_file == ""
    assert ZenohConfig() == msgspec.toml.decode(b"", type=ZenohConfig)
