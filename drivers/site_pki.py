"""A site's private key infrastructure: one CA, one certificate and key per identity.

Every Zenoh session of a hardened site (daemon, mocap bridge, operators, viewers, router)
holds a certificate signed by the site CA whose subject common name (CN) is its identity;
Zenoh's mutual TLS makes each side present one, and its access control matches the CN
(``cert_common_names``) of the link a message arrives on. Keys are ECDSA P-256 (what
rustls, Zenoh's TLS, accepts), certificates are X.509 v3 with both the server and the client
extended key usage (a Zenoh session may be either end of a link), signed with SHA-256.

Private material (keys, passwords) is written with mode 0600 from the first byte: the file
is created with that mode, never created readable and narrowed afterwards.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

CA_DAYS = 3650  # the CA outlives the leaf certificates it signs
LEAF_DAYS = 825  # the longest leaf lifetime common TLS stacks accept
PRIVATE_MODE = 0o600
PUBLIC_MODE = 0o644


@dataclass(frozen=True)
class Identity:
    """A private key and its certificate (the CA is an Identity too)."""

    key: ec.EllipticCurvePrivateKey
    cert: x509.Certificate

    @property
    def common_name(self) -> str:
        return common_name(self.cert)

    def key_pem(self) -> bytes:
        return self.key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )

    def cert_pem(self) -> bytes:
        return self.cert.public_bytes(serialization.Encoding.PEM)


def common_name(cert: x509.Certificate) -> str:
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not attrs:
        raise ValueError("certificate has no subject common name")
    return str(attrs[0].value)


def load_cert(path: str | Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(Path(path).read_bytes())


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _key_usage(**allowed: bool) -> x509.KeyUsage:
    names = ("digital_signature", "content_commitment", "key_encipherment", "data_encipherment",
             "key_agreement", "key_cert_sign", "crl_sign", "encipher_only", "decipher_only")
    return x509.KeyUsage(**{n: allowed.get(n, False) for n in names})


def make_ca(name: str, *, days: int = CA_DAYS) -> Identity:
    """A self-signed CA that may sign leaf certificates only (path length 0)."""
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name),
                         x509.NameAttribute(NameOID.ORGANIZATION_NAME, "asfm site")])
    now = _now()
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))  # tolerate small clock skew between machines
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(key_cert_sign=True, crl_sign=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return Identity(key, cert)


def issue(ca: Identity, name: str, *, hosts: tuple[str, ...] = (), days: int = LEAF_DAYS) -> Identity:
    """A leaf certificate for identity ``name`` (its CN), valid for TLS server and client use.

    ``hosts`` (DNS names or IP addresses) go into the subjectAltName: the names other
    sessions use to reach this one when it listens (Zenoh checks them on connect). A
    certificate needs at least one SAN to parse as a server certificate, so ``name`` itself is
    always listed as a DNS name.
    """
    key = ec.generate_private_key(ec.SECP256R1())
    sans: list[x509.GeneralName] = [x509.DNSName(name)]
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    now = _now()
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca.cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(min(now + dt.timedelta(days=days), ca.cert.not_valid_after_utc))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(digital_signature=True, key_agreement=True), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                              ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()),
                       critical=False)
        .sign(ca.key, hashes.SHA256())
    )
    return Identity(key, cert)


def new_password() -> str:
    """A random password of URL-safe characters (never ':', the credentials file's separator)."""
    return secrets.token_urlsafe(24)


def write_private(path: str | Path, data: bytes | str) -> Path:
    """Write ``data`` to a file readable by its owner only (0600 from creation on)."""
    path = Path(path)
    raw = data.encode() if isinstance(data, str) else data
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, PRIVATE_MODE)
    os.fchmod(fd, PRIVATE_MODE)  # an existing file keeps its old mode through O_CREAT
    with os.fdopen(fd, "wb") as f:
        f.write(raw)
    return path


def write_public(path: str | Path, data: bytes | str) -> Path:
    path = Path(path)
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    os.chmod(path, PUBLIC_MODE)
    return path
