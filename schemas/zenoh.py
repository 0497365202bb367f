"""Configuration of the Zenoh bridge (adapters/zenoh_bridge.py)."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec


class ZenohConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Zenoh session and key expressions. Multicast scouting stays off unless enabled:
    give explicit endpoints such as ``tcp/127.0.0.1:7447``.

    Security (adapters/zenoh_security.py, deploy/zenoh/README.md): every secret is named
    by a file path, never written in this configuration's text. Empty = not used.
    """

    enabled: bool = True
    # "router" lets a gateway host the Zenoh network itself (vehicle and controller
    # connect to it as clients); "peer" and "client" join an existing one.
    mode: Literal["peer", "client", "router"] = "peer"
    connect: list[str] = msgspec.field(default_factory=list)
    listen: list[str] = msgspec.field(default_factory=list)
    # Key expressions live under <prefix>/<vehicle>/: setpoint, state, plan, command,
    # decision, status.
    prefix: str = "roverguard"
    encoding: Literal["msgpack", "json"] = "msgpack"
    # Every this many seconds the gateway also publishes its Status on
    # <prefix>/<vehicle>/status (``roverguard fleet status`` subscribes to
    # <prefix>/*/status); 0 = only the status queryable answers.
    status_period_s: Annotated[float, msgspec.Meta(ge=0.0, le=3600.0)] = 1.0
    multicast_scouting: bool = False
    # A Zenoh JSON5 configuration file merged *under* the settings above: mode,
    # scouting and (when non-empty) connect/listen above win over the file's.
    config_file: str = ""
    # One line ``user:password``: this session's identity for the router's ACL; with
    # mode "router", the accepted identities, one ``user:password`` line each.
    usrpwd_file: str = ""
    # TLS: the CA that signs the router's (and peers') certificates.
    tls_root_ca_file: str = ""
    # This session's own certificate (mutual TLS when given with tls_key_file).
    tls_cert_file: str = ""
    # This session's private key (mutual TLS when given with tls_cert_file).
    tls_key_file: str = ""
    # Check that the certificate of the endpoint we connect to names its host.
    tls_verify_name: bool = True
    # A JSON5 file ``{ access_control: {...} }`` enforced by this session itself (a
    # peer that others connect to); the router normally enforces (deploy/zenoh/).
    access_control_file: str = ""
