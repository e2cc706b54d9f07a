"""HTTPS for the phone link: the user's own certificate, or a self-signed one made once.

Phone browsers give geolocation and motion sensors only to secure pages, so the endpoint
always serves HTTPS unless the settings turn TLS off (behind a TLS-terminating proxy).
The generated certificate is an EC P-256 key with the pairing host names and addresses
in its subjectAltName; its SHA-256 fingerprint is shown at start so that the user can
check it on the phone's certificate warning.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import ssl
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

CERT_NAME = "phone-link-cert.pem"
KEY_NAME = "phone-link-key.pem"


@dataclass(frozen=True, slots=True)
class CertificateFiles:
    """Where the certificate and key are, whether we just made them, and the fingerprint."""

    cert_path: Path
    key_path: Path
    generated: bool
    sha256_fingerprint: str


def _san_entries(hosts: list[str]) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = []
    seen: set[str] = set()
    for host in ["localhost", "127.0.0.1", "::1", *hosts]:
        if not host or host in seen:
            continue
        seen.add(host)
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return names


def generate_self_signed(
    cert_path: Path, key_path: Path, hosts: list[str], valid_days: int
) -> None:
    """Write a new self-signed EC P-256 certificate and its key (mode 0600)."""
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "rooflander phone link")])
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(days=1))
        .not_valid_after(now + dt.timedelta(days=valid_days))
        .add_extension(x509.SubjectAlternativeName(_san_entries(hosts)), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH]), critical=False
        )
        .sign(key, hashes.SHA256())
    )
    cert_path.parent.mkdir(parents=True, exist_ok=True)
    key_path.parent.mkdir(parents=True, exist_ok=True)
    key_bytes = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    key_path.touch(mode=0o600, exist_ok=True)
    key_path.chmod(0o600)
    key_path.write_bytes(key_bytes)
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def fingerprint_sha256(cert_path: Path) -> str:
    """The certificate's SHA-256 fingerprint as colon-separated hex (as browsers show it)."""
    cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    digest = cert.fingerprint(hashes.SHA256())
    return ":".join(f"{b:02X}" for b in digest)


def ensure_certificate(
    cert_file: str | None,
    key_file: str | None,
    tls_dir: Path,
    hosts: list[str],
    valid_days: int,
) -> CertificateFiles:
    """The user's certificate if given, else the one in ``tls_dir`` (made on first start)."""
    if cert_file is not None and key_file is not None:
        cert_path, key_path = Path(cert_file).expanduser(), Path(key_file).expanduser()
        if not cert_path.exists() or not key_path.exists():
            raise FileNotFoundError(f"TLS certificate {cert_path} or key {key_path} not found")
        return CertificateFiles(cert_path, key_path, False, fingerprint_sha256(cert_path))
    cert_path, key_path = tls_dir / CERT_NAME, tls_dir / KEY_NAME
    generated = False
    if not cert_path.exists() or not key_path.exists():
        generate_self_signed(cert_path, key_path, hosts, valid_days)
        generated = True
    return CertificateFiles(cert_path, key_path, generated, fingerprint_sha256(cert_path))


def server_ssl_context(files: CertificateFiles) -> ssl.SSLContext:
    """A TLS server context (TLS 1.2 or newer) for aiohttp's TCPSite."""
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    ctx.load_cert_chain(str(files.cert_path), str(files.key_path))
    return ctx
