"""Build a Zenoh ``Config`` from the ``--connect``/``--listen``/``--config`` flags every command shares."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import zenoh

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


def add_args(parser: argparse.ArgumentParser, *, default_mode: str = "client") -> None:
    parser.add_argument(
        "--connect", "-e", action="append", default=None, metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to (repeatable; default {DEFAULT_ROUTER} for clients)",
    )
    parser.add_argument(
        "--listen", "-l", action="append", default=None, metavar="ENDPOINT",
        help="Zenoh endpoint to listen on (repeatable)",
    )
    parser.add_argument("--config", "-c", type=Path, default=None, help="Zenoh JSON5 config file")
    parser.add_argument("--namespace", default="mavswarm", help="key namespace (default: mavswarm)")
    parser.set_defaults(zenoh_mode=default_mode)


def make_config(
    mode: str,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    config_file: Path | None = None,
) -> zenoh.Config:
    """A Zenoh config in ``mode`` ("client", "peer" or "router") with multicast scouting off.

    Clients connect to ``connect`` (default the local router); nothing is discovered implicitly, so
    which process talks to which is exactly what the flags say.
    """
    conf = load_file(config_file) if config_file else zenoh.Config()
    if config_file is None or mode != "client":
        # a config file chooses its own mode (a generated client config stays a client)
        conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if mode == "client" and not connect and not (config_file and json.loads(conf.get_json("connect/endpoints"))):
        connect = [DEFAULT_ROUTER]
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    return conf


class ConfigError(ValueError):
    """A Zenoh config file that cannot be used; the message names the file."""


def load_file(path: Path) -> zenoh.Config:
    if not Path(path).is_file():
        raise ConfigError(f"--config {path}: no such file")
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ConfigError(f"--config {path}: not a Zenoh config Zenoh accepts: {exc}") from None


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    return make_config(args.zenoh_mode, args.connect, args.listen, args.config)


def session_error(args: argparse.Namespace, exc: Exception) -> str:
    """What to tell a user whose Zenoh session could not open: where to, as whom, and why it may be."""
    text = str(exc).split(" at /")[0].strip()
    if "Unable to connect" not in text:
        return f"Zenoh: {text}"
    where, who = ", ".join(getattr(args, "connect", None) or []), ""
    if getattr(args, "config", None):
        try:
            conf = load_file(args.config)
            where = where or ", ".join(json.loads(conf.get_json("connect/endpoints")) or [])
            cert = json.loads(conf.get_json("transport/link/tls/connect_certificate"))
            if cert:
                from cryptography import x509
                from cryptography.x509.oid import NameOID

                c = x509.load_pem_x509_certificate(Path(cert).read_bytes())
                cn = c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
                who = f" as {cn[0].value if cn else '?'} ({cert})"
                why = _credential_problem(c, json.loads(conf.get_json("transport/link/tls/root_ca_certificate")))
                if why:
                    return f"cannot open a Zenoh session to {where}{who}: {why}"
        except (ConfigError, OSError, ValueError):
            pass
    return (f"cannot open a Zenoh session to {where or DEFAULT_ROUTER}{who}: the router is not reachable or refused "
            f"the credentials (its log names the reason: expired, unknown issuer, no certificate)")


def _credential_problem(cert, ca_path: str | None) -> str | None:
    """What is wrong with a session's own certificate, when something visibly is (the router says no more
    than that it refused): not valid now, or not issued by the authority the config trusts."""
    import datetime as dt

    from cryptography import x509

    now = dt.datetime.now(dt.timezone.utc)
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        return (f"the certificate is valid {cert.not_valid_before_utc:%Y-%m-%d %H:%M} to "
                f"{cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC, not now (expired or not yet valid); render it again")
    if ca_path:
        try:
            cert.verify_directly_issued_by(x509.load_pem_x509_certificate(Path(ca_path).read_bytes()))
        except OSError:
            return f"the authority's certificate {ca_path} cannot be read"
        except Exception:  # noqa: BLE001 - cryptography raises several kinds for a wrong issuer
            return f"the certificate is not issued by the authority {ca_path} the config trusts"
    return None
