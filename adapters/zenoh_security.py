"""Zenoh security: TLS / mutual TLS, user-password authentication and access control.

``build_config(config)`` turns a ``[zenoh]`` section (``schemas/zenoh.py``) into a
``zenoh.Config``; ``router_config(...)`` builds the enforcing router's configuration
(a Python session opened with ``mode="router"`` is a Zenoh router). Both start from
``zenoh_bridge.session_config``: explicit endpoints, multicast scouting and gossip off
unless asked for.

Secrets are always named by files, never written in configuration text:

* ``usrpwd_file``: one line ``user:password`` (the format of the router's
  ``dictionary_file``, which holds one such line per identity);
* certificates and private keys: PEM files, whose paths Zenoh reads itself;
* a Zenoh JSON5 file given as ``config_file`` is refused if it holds a password or a
  private key inline.

Files holding secrets must not be readable or writable by others (mode ``o-rwx``).
The Zenoh 1.x keys set here (verified with eclipse-zenoh 1.10.2):

* ``transport/auth/usrpwd/{user,password,dictionary_file}``
* ``transport/link/tls/{root_ca_certificate,listen_certificate,listen_private_key,
  connect_certificate,connect_private_key,enable_mtls,verify_name_on_connect}``
* ``transport/link/protocols`` (e.g. ``["tls"]``: refuse plain TCP)
* ``access_control/{enabled,default_permission,rules,subjects,policies}``
"""

from __future__ import annotations

import json
import stat
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import zenoh
from roverguard.adapters.zenoh_bridge import session_config
from roverguard.schemas.zenoh import ZenohConfig

PathLike = str | Path

# Keys under which Zenoh would accept a secret inline: refused in loaded files.
_INLINE_SECRETS = (
    "transport/auth/usrpwd/password",
    "transport/auth/pubkey/private_key_pem",
)
# Schemes whose endpoints use transport/link/tls (QUIC shares the TLS settings).
_TLS_SCHEMES = ("tls/", "quic/")


class SecurityConfigError(ValueError):
    """A security setting is missing, inconsistent or unsafe."""


def _path(path: PathLike, base_dir: PathLike | None) -> Path:
    """``path`` made absolute against ``base_dir`` (or the working directory)."""
    candidate = Path(path).expanduser()
    if not candidate.is_absolute() and base_dir is not None:
        candidate = Path(base_dir) / candidate
    return candidate.resolve()


def _existing(path: PathLike, what: str, base_dir: PathLike | None = None) -> Path:
    """An existing regular file, else ``SecurityConfigError``."""
    resolved = _path(path, base_dir)
    if not resolved.is_file():
        raise SecurityConfigError(f"{what}: no such file {resolved}")
    return resolved


def _private(path: PathLike, what: str, base_dir: PathLike | None = None) -> Path:
    """An existing file that others can neither read nor write (a secret)."""
    resolved = _existing(path, what, base_dir)
    mode = resolved.stat().st_mode
    if mode & (stat.S_IROTH | stat.S_IWOTH):
        raise SecurityConfigError(
            f"{what}: {resolved} is accessible to other users (mode {stat.filemode(mode)});"
            " run chmod o-rwx on it"
        )
    return resolved


def _insert(conf: zenoh.Config, key: str, value: Any) -> None:
    """Set ``key`` to a JSON-encodable value."""
    conf.insert_json5(key, json.dumps(value))


def read_usrpwd_file(path: PathLike, base_dir: PathLike | None = None) -> tuple[str, str]:
    """The ``(user, password)`` of the first line ``user:password`` of a private file.

    Blank lines and lines starting with ``#`` are skipped; the password is everything
    after the first colon, up to the end of the line.
    """
    resolved = _private(path, "usrpwd_file", base_dir)
    for line in resolved.read_text(encoding="utf-8").splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        user, sep, password = line.partition(":")
        if not sep or not user.strip() or not password:
            break
        return user.strip(), password
    raise SecurityConfigError(f"usrpwd_file: {resolved} holds no line 'user:password'")


def apply_usrpwd(conf: zenoh.Config, path: PathLike, base_dir: PathLike | None = None) -> str:
    """Authenticate this session as the user of ``path``; returns the user name."""
    user, password = read_usrpwd_file(path, base_dir)
    _insert(conf, "transport/auth/usrpwd/user", user)
    _insert(conf, "transport/auth/usrpwd/password", password)
    return user


def apply_dictionary(conf: zenoh.Config, path: PathLike, base_dir: PathLike | None = None) -> None:
    """Accept only the identities of a private ``user:password`` file (router side)."""
    _insert(
        conf,
        "transport/auth/usrpwd/dictionary_file",
        str(_private(path, "dictionary_file", base_dir)),
    )


def apply_tls(
    conf: zenoh.Config,
    *,
    root_ca_file: PathLike,
    cert_file: PathLike = "",
    key_file: PathLike = "",
    listen: bool = False,
    connect: bool = True,
    mutual: bool | None = None,
    verify_name: bool = True,
    base_dir: PathLike | None = None,
) -> None:
    """TLS settings: trust ``root_ca_file``; present ``cert_file``/``key_file``.

    ``listen``: serve the certificate on ``tls/`` listen endpoints; ``connect``: present
    it when connecting (client certificate). ``mutual`` sets ``enable_mtls`` (require a
    CA-signed certificate from the other end when listening, present ours when
    connecting); by default on exactly when a certificate and key are given.
    """
    if bool(cert_file) != bool(key_file):
        raise SecurityConfigError("TLS: give both a certificate file and a private key file")
    has_identity = bool(cert_file)
    if mutual is None:
        mutual = has_identity
    if mutual and not has_identity:
        raise SecurityConfigError("mutual TLS needs this side's certificate and key files")
    if listen and not has_identity:
        raise SecurityConfigError("a TLS listener needs a certificate and key file")
    _insert(
        conf,
        "transport/link/tls/root_ca_certificate",
        str(_existing(root_ca_file, "TLS root CA", base_dir)),
    )
    if has_identity:
        cert = str(_existing(cert_file, "TLS certificate", base_dir))
        key = str(_private(key_file, "TLS private key", base_dir))
        if listen:
            _insert(conf, "transport/link/tls/listen_certificate", cert)
            _insert(conf, "transport/link/tls/listen_private_key", key)
        if connect:
            _insert(conf, "transport/link/tls/connect_certificate", cert)
            _insert(conf, "transport/link/tls/connect_private_key", key)
    _insert(conf, "transport/link/tls/enable_mtls", mutual)
    _insert(conf, "transport/link/tls/verify_name_on_connect", verify_name)


def load_json5_section(path: PathLike, key: str, base_dir: PathLike | None = None) -> Any:
    """The value at ``key`` of a Zenoh JSON5 file, parsed and validated by Zenoh."""
    resolved = _existing(path, key, base_dir)
    conf = zenoh.Config.from_file(str(resolved))
    return json.loads(conf.get_json(key))


def load_access_control(path: PathLike, base_dir: PathLike | None = None) -> dict[str, Any]:
    """The ``access_control`` object of a JSON5 file, checked for a safe shape.

    Refused: ACL not enabled, a default other than ``deny``, a policy naming an unknown
    rule or subject (Zenoh checks this too, but only when the session opens).
    """
    acl = load_json5_section(path, "access_control", base_dir)
    if not isinstance(acl, dict) or not acl.get("enabled"):
        raise SecurityConfigError(f"{path}: access_control must be enabled")
    if acl.get("default_permission") != "deny":
        raise SecurityConfigError(f"{path}: access_control default_permission must be 'deny'")
    rule_ids = {rule["id"] for rule in acl.get("rules") or []}
    subject_ids = {subject["id"] for subject in acl.get("subjects") or []}
    for policy in acl.get("policies") or []:
        unknown = set(policy.get("rules", [])) - rule_ids
        unknown |= set(policy.get("subjects", [])) - subject_ids
        if unknown:
            raise SecurityConfigError(f"{path}: policy names unknown ids {sorted(unknown)}")
    return acl


def apply_access_control(
    conf: zenoh.Config, path: PathLike, base_dir: PathLike | None = None
) -> dict[str, Any]:
    """Enforce the ``access_control`` of ``path`` on this session; returns it."""
    acl = load_access_control(path, base_dir)
    _insert(conf, "access_control", acl)
    return acl


def _reject_inline_secrets(conf: zenoh.Config, source: str) -> None:
    for key in _INLINE_SECRETS:
        if json.loads(conf.get_json(key)) is not None:
            raise SecurityConfigError(
                f"{source}: {key} is set inline; secrets come from files only"
            )


def _uses_tls(endpoints: Iterable[str]) -> bool:
    return any(endpoint.startswith(_TLS_SCHEMES) for endpoint in endpoints)


def _assemble(session: ZenohConfig, base_dir: PathLike | None) -> zenoh.Config:
    """``session.config_file`` (or an empty config) with ``session_config``'s settings
    of ``session`` (mode, endpoints, scouting) on top.

    Mode and scouting always come from ``session_config``; endpoints only when given,
    so that a file's endpoints stand when ours are empty.
    """
    config_file, connect, listen = session.config_file, session.connect, session.listen
    if config_file:
        source = str(_existing(config_file, "config_file", base_dir))
        conf = zenoh.Config.from_file(source)
        _reject_inline_secrets(conf, source)
    else:
        conf = zenoh.Config()
    ours = session_config(
        mode=session.mode,
        connect=list(connect),
        listen=list(listen),
        multicast_scouting=session.multicast_scouting,
    )
    keys = ["mode", "scouting/multicast/enabled", "scouting/gossip/enabled"]
    if connect:
        keys.append("connect/endpoints")
    if listen:
        keys.append("listen/endpoints")
    if not config_file:
        keys += ["connect/endpoints", "listen/endpoints"]
    for key in dict.fromkeys(keys):
        conf.insert_json5(key, ours.get_json(key))
    return conf


def _endpoints(conf: zenoh.Config, key: str) -> list[str]:
    value = json.loads(conf.get_json(key))
    if isinstance(value, dict):  # per-mode form {router: [...], peer: [...], ...}
        return [str(e) for endpoints in value.values() for e in endpoints or []]
    return [str(e) for e in value or []]


def build_config(config: ZenohConfig, *, base_dir: PathLike | None = None) -> zenoh.Config:
    """The ``zenoh.Config`` of a roverguard session (gateway, or any other identity).

    With ``mode = "router"`` (the gateway hosts the network and enforces
    ``access_control_file`` itself), ``usrpwd_file`` is the dictionary of accepted
    ``user:password`` lines; otherwise its first line is this session's identity.
    Relative file paths resolve against ``base_dir`` (e.g. the gateway configuration's
    folder), else the working directory. Raises ``SecurityConfigError`` on a missing,
    unsafe or inconsistent setting, before any socket is opened.
    """
    conf = _assemble(config, base_dir)
    if config.usrpwd_file and config.mode == "router":
        apply_dictionary(conf, config.usrpwd_file, base_dir)  # the accepted identities
    elif config.usrpwd_file:
        apply_usrpwd(conf, config.usrpwd_file, base_dir)
    tls_listen = _uses_tls(_endpoints(conf, "listen/endpoints"))
    if config.tls_root_ca_file:
        apply_tls(
            conf,
            root_ca_file=config.tls_root_ca_file,
            cert_file=config.tls_cert_file,
            key_file=config.tls_key_file,
            listen=tls_listen,
            connect=True,
            verify_name=config.tls_verify_name,
            base_dir=base_dir,
        )
    elif config.tls_cert_file or config.tls_key_file:
        raise SecurityConfigError("TLS: tls_root_ca_file is required with a certificate")
    if config.access_control_file:
        apply_access_control(conf, config.access_control_file, base_dir)
    return conf


def router_config(
    *,
    listen: Sequence[str] = (),
    config_file: PathLike = "",
    access_control_file: PathLike = "",
    dictionary_file: PathLike = "",
    tls_root_ca_file: PathLike = "",
    tls_cert_file: PathLike = "",
    tls_key_file: PathLike = "",
    require_client_cert: bool = True,
    protocols: Sequence[str] | None = None,
    base_dir: PathLike | None = None,
) -> zenoh.Config:
    """The enforcing router: ``zenoh.open(router_config(...))`` runs it in-process.

    ``config_file`` (e.g. ``deploy/zenoh/router.json5``) is the base; the other
    arguments override it: ``listen`` endpoints, the ``access_control`` of
    ``access_control_file``, the ``user:password`` ``dictionary_file``, the TLS files
    (``require_client_cert``: mutual TLS) and the allowed link ``protocols``.
    Scouting and gossip are always off.
    """
    router = ZenohConfig(mode="router", listen=list(listen), config_file=str(config_file))
    conf = _assemble(router, base_dir)
    if dictionary_file:
        apply_dictionary(conf, dictionary_file, base_dir)
    if tls_root_ca_file:
        apply_tls(
            conf,
            root_ca_file=tls_root_ca_file,
            cert_file=tls_cert_file,
            key_file=tls_key_file,
            listen=True,
            connect=False,
            mutual=require_client_cert,
            base_dir=base_dir,
        )
    if access_control_file:
        apply_access_control(conf, access_control_file, base_dir)
    if protocols is not None:
        _insert(conf, "transport/link/protocols", list(protocols))
    return conf
