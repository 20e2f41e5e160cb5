"""Operator-managed DNSSEC keys: Ed25519 (algorithm 15) combined signing keys in BIND's file format.

The publisher signs every zone it writes with these keys (offline signing with NSEC chains,
:mod:`openflame.dns.signer`), and publishes a DS record for every child zone it delegates to
itself, computed from the same keys, so a validator follows the chain from the apex down to a
cell and to an instance. CoreDNS serves the signed files as they are.

The files are what ``dnssec-keygen -a ED25519 -f KSK`` writes: ``K<apex>.+015+<tag>.key`` (the
DNSKEY record) and ``K<apex>.+015+<tag>.private`` (mode 0600).
"""

from __future__ import annotations

import base64
import warnings
from dataclasses import dataclass
from pathlib import Path

from cryptography.utils import CryptographyDeprecationWarning

# dnspython's DSA support warns at import with current cryptography; we never use DSA.
with warnings.catch_warnings():
    warnings.simplefilter("ignore", CryptographyDeprecationWarning)
    import dns.dnssec
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

import dns.exception
import dns.name
import dns.rdata
import dns.rdataclass
import dns.rdatatype
import dns.rdtypes.ANY.DNSKEY
import dns.rdtypes.ANY.DS
from openflame.common.files import write_atomic

ALGORITHM = dns.dnssec.Algorithm.ED25519
SEP_FLAGS = 257  # zone key + secure entry point: one combined key signs everything


class KeyFileError(ValueError):
    """A DNSSEC key file is missing or malformed."""


@dataclass(frozen=True)
class ZoneKey:
    base: Path  # path without .key / .private
    dnskey: dns.rdtypes.ANY.DNSKEY.DNSKEY

    @property
    def tag(self) -> int:
        return dns.dnssec.key_id(self.dnskey)

    def ds(self, zone: str) -> dns.rdtypes.ANY.DS.DS:
        """The DS record a parent publishes for ``zone`` signed by this key (SHA-256 digest)."""
        return dns.dnssec.make_ds(dns.name.from_text(zone.rstrip(".") + "."), self.dnskey, "SHA256")

    def private_key(self) -> Ed25519PrivateKey:
        """The signing half, read from ``<base>.private`` (BIND's v1.3 format)."""
        path = self.base.with_name(self.base.name + ".private")
        try:
            text = path.read_text(encoding="ascii")
        except (OSError, UnicodeDecodeError) as e:
            raise KeyFileError(f"cannot read {path}: {e}") from e
        fields = dict(
            (k.strip(), v.strip()) for k, _, v in (ln.partition(":") for ln in text.splitlines()) if v.strip()
        )
        if not fields.get("Algorithm", "").startswith(str(int(ALGORITHM))):
            raise KeyFileError(f"{path}: not an Ed25519 (algorithm 15) key")
        try:
            seed = base64.b64decode(fields["PrivateKey"], validate=True)
            key = Ed25519PrivateKey.from_private_bytes(seed)
        except (KeyError, ValueError) as e:
            raise KeyFileError(f"{path}: no valid PrivateKey: {e}") from e
        raw = key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
        if raw != self.dnskey.key:
            raise KeyFileError(f"{path} does not match {self.base.name}.key")
        return key


def generate_key(key_dir: str | Path, apex: str) -> ZoneKey:
    """Create a new Ed25519 key for ``apex`` in ``key_dir``; never overwrites an existing key."""
    key_dir = Path(key_dir)
    private = Ed25519PrivateKey.generate()
    dnskey = dns.dnssec.make_dnskey(private.public_key(), ALGORITHM, flags=SEP_FLAGS)
    tag = dns.dnssec.key_id(dnskey)
    owner = apex.rstrip(".").lower() + "."
    base = key_dir / f"K{owner}+{int(ALGORITHM):03d}+{tag:05d}"
    pub_path, priv_path = base.with_name(base.name + ".key"), base.with_name(base.name + ".private")
    if pub_path.exists() or priv_path.exists():
        raise KeyFileError(f"{base} exists already; refusing to overwrite a key")
    seed = private.private_bytes(
        serialization.Encoding.Raw, serialization.PrivateFormat.Raw, serialization.NoEncryption()
    )
    priv_text = (
        "Private-key-format: v1.3\n"
        f"Algorithm: {int(ALGORITHM)} (ED25519)\n"
        f"PrivateKey: {base64.b64encode(seed).decode()}\n"
    )
    # The private part first: a key whose .key exists is taken as usable.
    write_atomic(priv_path, priv_text.encode(), mode=0o600)
    write_atomic(pub_path, f"{owner} IN DNSKEY {dnskey.to_text()}\n".encode(), mode=0o644)
    return ZoneKey(base, dnskey)


def load_key(base: str | Path) -> ZoneKey:
    """Read the public half of a key (``base`` with or without ``.key``) and check the private half exists."""
    base = Path(base)
    if base.suffix in (".key", ".private"):
        base = base.with_suffix("")
    pub_path, priv_path = base.with_name(base.name + ".key"), base.with_name(base.name + ".private")
    if not priv_path.is_file():
        raise KeyFileError(f"{priv_path} is missing (the publisher needs the private key to sign)")
    try:
        text = pub_path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as e:
        raise KeyFileError(f"cannot read {pub_path}: {e}") from e
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith(";")]
    if len(lines) != 1:
        raise KeyFileError(f"{pub_path} must hold exactly one DNSKEY record")
    parts = lines[0].split()
    try:
        i = [p.upper() for p in parts].index("DNSKEY")
        rdata = dns.rdata.from_text(dns.rdataclass.IN, dns.rdatatype.DNSKEY, " ".join(parts[i + 1 :]))
    except (ValueError, dns.exception.DNSException) as e:
        raise KeyFileError(f"{pub_path}: not a DNSKEY record: {e}") from e
    if not rdata.flags & 0x0100:
        raise KeyFileError(f"{pub_path}: the DNSKEY lacks the zone-key flag")
    return ZoneKey(base, rdata)


def find_keys(key_dir: str | Path) -> list[ZoneKey]:
    """Every key (``K*.key`` with its ``.private``) in ``key_dir``, sorted by file name."""
    key_dir = Path(key_dir)
    if not key_dir.is_dir():
        raise KeyFileError(f"key directory {key_dir} does not exist")
    keys = [load_key(p) for p in sorted(key_dir.glob("K*.key"))]
    if not keys:
        raise KeyFileError(f"no K*.key files in {key_dir} (create one with `openflame dns keygen`)")
    return keys
