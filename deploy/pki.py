"""The deployment's certificate authority and one certificate per identity (made with ``cryptography``).

Each process identity (``world``, ``recorder``, ``operator``, ``agent-<i>``, ``router-<host>``) has an ECDSA
P-256 key and a certificate whose common name is the identity: Zenoh's access control matches subjects by
that name. Router certificates also carry the host's address and name as subject alternative names, so
clients and other routers verify whom they connect to.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID


class CredentialError(ValueError):
    """A certificate or key that cannot be used; the message names the file."""


@dataclass(frozen=True)
class Authority:
    key: ec.EllipticCurvePrivateKey
    cert: x509.Certificate


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def new_authority(name: str, days: int = 3650, now: dt.datetime | None = None) -> Authority:
    now = now or _now()
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return Authority(key, cert)


def save_authority(ca: Authority, cert_path: Path, key_path: Path) -> None:
    _write_cert(cert_path, ca.cert)
    _write_key(key_path, ca.key)


def load_authority(cert_path: Path, key_path: Path) -> Authority:
    cert = load_cert(cert_path)
    try:
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except (OSError, ValueError) as exc:
        raise CredentialError(f"{key_path}: not a readable PEM private key ({exc})") from None
    return Authority(key, cert)  # type: ignore[arg-type]


def issue(ca: Authority, name: str, cert_path: Path, key_path: Path, *, days: int = 365, addresses: tuple[str, ...] = (),
          dns: tuple[str, ...] = (), not_before: dt.datetime | None = None, not_after: dt.datetime | None = None) -> None:
    """A key and a certificate for identity ``name`` (its common name), signed by ``ca``."""
    now = _now()
    key = ec.generate_private_key(ec.SECP256R1())
    sans: list[x509.GeneralName] = [x509.DNSName(d) for d in (name, *dns)]
    sans += [x509.IPAddress(ipaddress.ip_address(a)) for a in addresses]
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca.cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(not_before or now - dt.timedelta(minutes=5))
            .not_valid_after(not_after or now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False, key_agreement=True,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()), critical=False)
            .sign(ca.key, hashes.SHA256()))
    _write_cert(cert_path, cert)
    _write_key(key_path, key)


def load_cert(path: Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(Path(path).read_bytes())
    except FileNotFoundError:
        raise CredentialError(f"{path}: missing certificate file (run mavswarm deploy render again)") from None
    except (OSError, ValueError) as exc:
        raise CredentialError(f"{path}: not a readable PEM certificate ({exc})") from None


def common_name(cert: x509.Certificate) -> str:
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


def check_issued_and_valid(cert: x509.Certificate, cert_path: Path, ca_path: Path, now: dt.datetime | None = None) -> None:
    """Raise ``CredentialError`` naming the file unless ``cert`` comes from the authority and is valid now."""
    now = now or _now()
    ca = load_cert(ca_path)
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise CredentialError(f"{cert_path}: not issued by the deployment's authority {ca_path}") from None
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        raise CredentialError(f"{cert_path}: valid {cert.not_valid_before_utc:%Y-%m-%d %H:%M} to "
                              f"{cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC, not now (expired or not yet valid); "
                              f"render the deployment again")


def check_identity(cert_path: Path, key_path: Path, ca_path: Path, identity: str, now: dt.datetime | None = None) -> None:
    """Raise ``CredentialError`` naming the file unless the pair is ``identity``'s, valid now and from the CA."""
    cert = load_cert(cert_path)
    cn = common_name(cert)
    if cn != identity:
        raise CredentialError(f"{cert_path}: the certificate is for {cn!r}, not {identity!r}")
    check_issued_and_valid(cert, cert_path, ca_path, now)
    if not key_path.exists():
        raise CredentialError(f"{key_path}: missing private key file (run mavswarm deploy render again)")
    try:
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except (OSError, ValueError) as exc:
        raise CredentialError(f"{key_path}: not a readable PEM private key ({exc})") from None
    if key.public_key().public_numbers() != cert.public_key().public_numbers():  # type: ignore[union-attr]
        raise CredentialError(f"{key_path}: the key does not belong to the certificate {cert_path}")
