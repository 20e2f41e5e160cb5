"""A self-signed certificate for the DoH front on a developer's machine (localhost, 127.0.0.1,
::1). Production uses the operator's own certificate (docs/dns.md, "DNS over HTTPS")."""

from __future__ import annotations

import base64
import datetime as dt
import hashlib
import ipaddress
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from openflame.common.files import write_atomic

CERT_NAME, KEY_NAME = "doh-cert.pem", "doh-key.pem"


def ensure_local_cert(directory: Path, days: int = 397) -> tuple[Path, Path]:
    """``(cert, key)`` in ``directory``, made once (P-256, valid ``days``) and kept after that;
    remade when the certificate has expired or expires within a day."""
    directory.mkdir(parents=True, exist_ok=True)
    cert_path, key_path = directory / CERT_NAME, directory / KEY_NAME
    now = dt.datetime.now(dt.UTC)
    if cert_path.is_file() and key_path.is_file():
        try:
            c = x509.load_pem_x509_certificate(cert_path.read_bytes())
            if c.not_valid_after_utc > now + dt.timedelta(days=1):
                return cert_path, key_path
        except ValueError:
            pass  # unreadable: make a new one
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "OpenFLAME local DoH")])
    ips = [x509.IPAddress(ipaddress.ip_address(a)) for a in ("127.0.0.1", "::1")]
    san = x509.SubjectAlternativeName([x509.DNSName("localhost"), *ips])
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(san, critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .sign(key, hashes.SHA256())
    )
    write_atomic(
        key_path,
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()),
        mode=0o600,
    )
    write_atomic(cert_path, cert.public_bytes(serialization.Encoding.PEM))
    return cert_path, key_path


def spki_sha256_b64(cert_path: Path) -> str:
    """Base64 SHA-256 of the certificate's public key: what Chromium's
    ``--ignore-certificate-errors-spki-list`` takes to trust exactly this certificate."""
    c = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    spki = c.public_key().public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    return base64.b64encode(hashlib.sha256(spki).digest()).decode()
