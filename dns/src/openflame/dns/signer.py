"""Offline DNSSEC signing of the publisher's zones: NSEC chains and RRSIGs, with a signature cache.

CoreDNS's ``file`` plugin serves a pre-signed zone as it is (NSEC only; it drops NSEC3), so the
publisher signs each zone when it writes it. A real NSEC chain gives real NXDOMAIN proofs, and a
record changed in a file without re-signing fails validation (unlike CoreDNS's online signing,
whose "black lies" also broke validation at empty non-terminals; docs/dns.md#dnssec).

Each zone keeps a cache: RRset (owner, type, TTL, rdata texts) -> its RRSIG lines and their
expiry. A change re-signs only the RRsets whose text changed (a changed TXT, the NSEC records of
its neighbours, the SOA), so one change costs a handful of Ed25519 signatures. A restarted
publisher reads the cache back from the signed file (:func:`signatures_from_text`).

Everything is built here from the zone-file lines the publisher renders
(``<owner>. <ttl> IN <type> <rdata>``): the RFC 4034 canonical wire form of the types the
publisher writes in bulk (PTR, SRV, TXT, NSEC) is encoded directly; the rest (SOA, NS, A, AAAA,
DS, DNSKEY; a few per zone) goes through dnspython.

The signed lines are written compactly (docs/dns.md, "Zone files"): each owner once, relative to
the zone's ``$ORIGIN``, its NSEC first and then every RRSIG of its RRsets on lines that begin with
a blank (RFC 1035 §5.1: the previous record's owner), the signer name as ``@``.
"""

from __future__ import annotations

import base64
import hashlib
import pickle
import queue
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime

import dns.name
import dns.rdata
import dns.rdataclass
import dns.rdatatype

from .keys import ALGORITHM, ZoneKey

DAY = 86_400
#: Signatures start this long before the signing time (clock skew of validators).
INCEPTION_SKEW = 3600
_TYPE_CODE: dict[str, int] = {}


def type_code(rtype: str) -> int:
    code = _TYPE_CODE.get(rtype)
    if code is None:
        code = _TYPE_CODE[rtype] = int(dns.rdatatype.from_text(rtype))
    return code


def name_wire(name: str) -> bytes:
    """Canonical (lower-case, uncompressed) wire form of an absolute name, with or without the dot."""
    name = name.rstrip(".").lower()
    if not name:
        return b"\0"
    out = bytearray()
    for label in name.split("."):
        b = label.encode("ascii")
        out.append(len(b))
        out += b
    out.append(0)
    return bytes(out)


def _txt_strings(text: str) -> list[bytes]:
    """The character strings of TXT presentation text the publisher wrote (quoted, \\" \\\\ \\DDD)."""
    out: list[bytes] = []
    i, n = 0, len(text)
    while i < n:
        if text[i] == " ":
            i += 1
            continue
        if text[i] != '"':
            raise ValueError(f"TXT text {text[:40]!r}: expected a quoted string")
        i += 1
        buf = bytearray()
        while text[i] != '"':
            c = text[i]
            if c == "\\":
                if text[i + 1].isdigit():
                    buf.append(int(text[i + 1 : i + 4]))
                    i += 4
                    continue
                buf += text[i + 1].encode()
                i += 2
                continue
            buf += c.encode()
            i += 1
        i += 1
        out.append(bytes(buf))
    return out


def rdata_wire(rtype: str, text: str) -> bytes:
    """RFC 4034 §6.2 canonical wire form of one rdata given in presentation text."""
    if rtype == "PTR" or rtype == "NS":
        return name_wire(text)
    if rtype == "SRV":
        prio, weight, port, target = text.split()
        return struct.pack(">HHH", int(prio), int(weight), int(port)) + name_wire(target)
    if rtype == "TXT":
        return b"".join(bytes([len(s)]) + s for s in _txt_strings(text))
    rd = dns.rdata.from_text(dns.rdataclass.IN, type_code(rtype), text, origin=dns.name.root)
    return rd.to_digestable(dns.name.root)


def _bitmap(codes: Iterable[int]) -> bytes:
    windows: dict[int, bytearray] = {}
    for c in sorted(set(codes)):
        w = windows.setdefault(c >> 8, bytearray(32))
        w[(c & 0xFF) >> 3] |= 0x80 >> (c & 7)
    out = bytearray()
    for w, bits in sorted(windows.items()):
        last = max(i for i, b in enumerate(bits) if b)
        out += bytes([w, last + 1]) + bits[: last + 1]
    return bytes(out)


def canonical_key(owner: str) -> tuple[bytes, ...]:
    """Sort key for RFC 4034 §6.1 canonical name order (labels compared from the right)."""
    return tuple(owner.rstrip(".").lower().encode().split(b".")[::-1])


def _time_text(t: int) -> str:
    return datetime.fromtimestamp(t, UTC).strftime("%Y%m%d%H%M%S")


def _parse_time(s: str) -> int:
    return int(datetime.strptime(s, "%Y%m%d%H%M%S").replace(tzinfo=UTC).timestamp())


RRsetKey = tuple[str, str, int, tuple[str, ...]]  # owner, type, ttl, sorted rdata texts


@dataclass
class SignatureCache:
    """RRSIG lines of one zone's RRsets, by RRset; entries not used by the last signing are dropped."""

    # -> (RRSIG lines without their owner, each beginning with a blank; expiry of the earliest)
    entries: dict[RRsetKey, tuple[tuple[str, ...], int]] = field(default_factory=dict)
    loaded: bool = False  # read back from the file on disk (or known to be empty)


def _rrsig_line(ttl: object, fields: str, signature_b64: str) -> str:
    """An RRSIG as the signed part writes it: without its owner (the line follows the owner's NSEC),
    the signer (always the zone's origin) as ``@``. ``fields``: type covered to key tag."""
    return f" {ttl} IN RRSIG {fields} @ {signature_b64}"


def relative_name(name: str, origin: str) -> str:
    """``name`` (absolute, without its final dot) as written under ``$ORIGIN origin.``."""
    if name == origin:
        return "@"
    if name.endswith(origin) and name[-len(origin) - 1] == ".":
        return name[: -len(origin) - 1]
    return name + "."


def absolute_name(name: str, origin: str) -> str:
    """A name as written under ``$ORIGIN origin.``, absolute, with its final dot."""
    if name == "@":
        return origin + "."
    return name if name.endswith(".") else f"{name}.{origin}."


def expand_lines(text: str) -> Iterator[str]:
    """The records of a zone file the publisher wrote, one line each in full form:
    ``<owner>. <ttl> IN <type> <rdata>``, the owner absolute and on every line (a file writes each
    owner once, relative to its ``$ORIGIN``). Names inside the rdata stay as written. Comments,
    directives and blank lines are left out."""
    origin = "."
    prev = ""
    for line in text.splitlines():
        if not line or line[0] == ";":
            continue
        if line[0] == "$":
            if line.startswith("$ORIGIN "):
                origin = line[8:].strip()
            continue
        if line[0] in " \t":
            if prev:
                yield prev + " " + line.lstrip(" \t")
            continue
        sp = line.find(" ")
        if sp <= 0:
            continue
        owner = line[:sp]
        if owner == "@":
            owner = origin
        elif not owner.endswith("."):
            owner = f"{owner}.{origin}"
        prev = owner
        yield owner + line[sp:]


def signatures_from_text(text: str, origin: str, tags: Sequence[int]) -> SignatureCache:
    """The signature cache of a signed zone file the publisher wrote, keyed by its RRsets.

    Only RRsets signed by every key in ``tags`` with ``origin`` as the signer are kept; anything
    else is simply signed again. Reads the compact form and the full one (older publishers)."""
    rrsets: dict[tuple[str, str], list[str]] = {}
    ttls: dict[tuple[str, str], int] = {}
    sigs: dict[tuple[str, str], list[tuple[int, int, str]]] = {}
    signer_names = ("@", origin + ".")
    for line in expand_lines(text):
        parts = line.split(" ", 4)
        if len(parts) != 5:
            continue
        owner, ttl, _cls, rtype, rdata = parts
        if rtype == "RRSIG":
            f = rdata.split(" ", 8)
            if len(f) != 9 or f[7] not in signer_names:
                continue
            tail = _rrsig_line(ttl, " ".join(f[:7]), f[8])
            sigs.setdefault((owner, f[0]), []).append((int(f[6]), _parse_time(f[4]), tail))
        else:
            if rtype == "NSEC":  # the next name as the publisher renders it: absolute
                nxt, _, bitmap = rdata.partition(" ")
                rdata = f"{absolute_name(nxt, origin)} {bitmap}"
            rrsets.setdefault((owner, rtype), []).append(rdata)
            ttls[(owner, rtype)] = int(ttl)
    cache = SignatureCache(loaded=True)
    want = set(tags)
    for k, lines in sigs.items():
        if k not in rrsets or {t for t, _, _ in lines} != want:
            continue
        key = (k[0].rstrip("."), k[1], ttls[k], tuple(sorted(rrsets[k])))
        cache.entries[key] = (tuple(line for _, _, line in sorted(lines)), min(e for _, e, _ in lines))
    return cache


@dataclass(frozen=True)
class SignedZone:
    lines: list[str]  # DNSKEY, NSEC and RRSIG lines to append to the body (compact: see the module)
    resign_after: int  # when the earliest signature needs renewing
    signatures_made: int


class ZoneSigner:
    """Signs zones with the operator's keys (every key signs every RRset; one key is the usual case).

    ``validity_days``: how long a new signature is valid (plus a per-zone jitter of up to a day,
    so zones signed together do not all expire together); ``refresh_days``: a signature with
    less than this left is made again."""

    def __init__(
        self,
        keys: Sequence[ZoneKey],
        *,
        validity_days: float = 14,
        refresh_days: float = 7,
        dnskey_ttl: int = 3600,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if not keys:
            raise ValueError("a signer needs at least one key")
        if refresh_days >= validity_days:
            raise ValueError("signatures must be refreshed before they expire (refresh < validity)")
        self.keys = list(keys)
        self.tags = tuple(k.tag for k in self.keys)
        self._signers = [(k.tag, k.private_key()) for k in self.keys]
        self.validity = int(validity_days * DAY)
        self.refresh = int(refresh_days * DAY)
        self.dnskey_ttl = dnskey_ttl
        self.clock = clock
        self._wire_cache: dict[tuple[str, str], bytes] = {}
        self._bitmaps: dict[tuple[str, ...], tuple[str, bytes]] = {}
        self._names: dict[str, bytes] = {}
        self._keys: dict[str, tuple[bytes, ...]] = {}
        self._last_origin = ("", b"")

    def _wire(self, rtype: str, text: str) -> bytes:
        k = (rtype, text)
        w = self._wire_cache.get(k)
        if w is None:
            w = rdata_wire(rtype, text)
            if len(self._wire_cache) > 500_000:
                self._wire_cache.clear()
            self._wire_cache[k] = w
        return w

    def _sign_rrset(
        self, origin: str, owner: str, rtype: str, ttl: int, rdatas: Sequence[str], times: tuple[int, int, str]
    ) -> list[str]:
        inception, expiration, when = times
        code = type_code(rtype)
        labels = owner.count(".") + 1 if owner else 0
        wires = sorted(self._wire(rtype, t) for t in rdatas)
        rr_head = self._name_wire(owner) + struct.pack(">HHI", code, 1, ttl)
        body = b"".join(rr_head + struct.pack(">H", len(w)) + w for w in wires)
        signer_w = self._origin_wire(origin)
        out = []
        for tag, priv in self._signers:
            head = struct.pack(">HBBIIIH", code, int(ALGORITHM), labels, ttl, expiration, inception, tag)
            sig = priv.sign(head + signer_w + body)
            fields = f"{rtype} {int(ALGORITHM)} {labels} {ttl} {when} {tag}"
            out.append(_rrsig_line(ttl, fields, base64.b64encode(sig).decode()))
        return out

    def _nsec_types(self, rtypes: tuple[str, ...]) -> tuple[str, bytes]:
        """Type bitmap of an NSEC (the types at the owner, RRSIG and NSEC): text and wire, cached."""
        hit = self._bitmaps.get(rtypes)
        if hit is None:
            codes = sorted({type_code(t) for t in rtypes} | {46, 47})
            hit = self._bitmaps[rtypes] = (" ".join(dns.rdatatype.to_text(c) for c in codes), _bitmap(codes))
        return hit

    def _name_wire(self, name: str) -> bytes:
        w = self._names.get(name)
        if w is None:
            if len(self._names) > 500_000:
                self._names.clear()
            w = self._names[name] = name_wire(name)
        return w

    def _canonical_key(self, name: str) -> tuple[bytes, ...]:
        k = self._keys.get(name)
        if k is None:
            if len(self._keys) > 500_000:
                self._keys.clear()
            k = self._keys[name] = canonical_key(name)
        return k

    def _origin_wire(self, origin: str) -> bytes:
        if self._last_origin[0] != origin:
            self._last_origin = (origin, name_wire(origin))
        return self._last_origin[1]

    def sign(self, origin: str, lines: Sequence[str], cache: SignatureCache, now: float | None = None) -> SignedZone:
        """Sign one zone given its unsigned lines (SOA included), at ``now`` (default: the
        signer's clock). Updates ``cache`` in place."""
        now = int(self.clock() if now is None else now)
        jitter = int.from_bytes(hashlib.sha256(origin.encode()).digest()[:4], "big") % DAY
        inception, expiration = now - INCEPTION_SKEW, now + self.validity + jitter
        times = (inception, expiration, f"{_time_text(expiration)} {_time_text(inception)}")
        rrsets: dict[tuple[str, str], list[str]] = {}
        ttls: dict[tuple[str, str], int] = {}
        for line in lines:
            owner, ttl, _cls, rtype, rdata = line.split(" ", 4)
            owner = owner[:-1]
            k = (owner, rtype)
            rrsets.setdefault(k, []).append(rdata)
            ttls[k] = int(ttl)
        soa = rrsets.get((origin, "SOA"))
        if not soa:
            raise ValueError(f"zone {origin} has no SOA")
        f = soa[0].split()
        neg_ttl = min(ttls[(origin, "SOA")], int(f[6]))
        extra = [f"@ {self.dnskey_ttl} IN DNSKEY {k.dnskey.to_text()}" for k in self.keys]
        rrsets[(origin, "DNSKEY")] = [k.dnskey.to_text() for k in self.keys]
        ttls[(origin, "DNSKEY")] = self.dnskey_ttl
        # Zone cuts (NS below the origin) and the names below them (glue): not signed, glue not chained.
        types: dict[str, list[str]] = {}
        for owner, rtype in rrsets:
            types.setdefault(owner, []).append(rtype)
        cuts = {o for o, ts in types.items() if "NS" in ts and o != origin}
        suffix = "." + origin

        def occluded(name: str) -> bool:
            if not cuts:
                return False
            n = name
            while n != origin and n.endswith(suffix):
                n = n.split(".", 1)[1]
                if n in cuts:
                    return True
            return False

        names = sorted((o for o in types if not occluded(o)), key=self._canonical_key)
        nsec_lines: dict[str, str] = {}
        nsec_next: dict[str, tuple[str, bytes]] = {}  # owner -> (next name, type bitmap): the wire when signed
        cut = len(origin) + 1
        for i, owner in enumerate(names):
            nxt = names[(i + 1) % len(names)]
            bitmap_text, bitmap_wire = self._nsec_types(tuple(types[owner]))
            text = f"{nxt}. {bitmap_text}"
            nsec_next[owner] = (nxt, bitmap_wire)
            rrsets[(owner, "NSEC")] = [text]
            ttls[(owner, "NSEC")] = neg_ttl
            # Relative names (relative_name, inlined: with two calls per owner a signed move at 100k
            # measured slower, CPU median 33-47 ms against 29 ms, noisy); the origin's NSEC follows
            # its DNSKEY lines, so its owner is left out.
            if owner.endswith(suffix):
                rel_owner = owner[:-cut]
            else:
                rel_owner = "" if owner == origin else relative_name(owner, origin)
            rel_next = nxt[:-cut] if nxt.endswith(suffix) else relative_name(nxt, origin)
            nsec_lines[owner] = f"{rel_owner} {neg_ttl} IN NSEC {rel_next} {bitmap_text}"
        kept: dict[RRsetKey, tuple[tuple[str, ...], int]] = {}
        sigs_of: dict[str, list[str]] = {}
        made = 0
        earliest = expiration
        for (owner, rtype), rdatas in rrsets.items():
            if owner not in types or occluded(owner) or (owner in cuts and rtype not in ("DS", "NSEC")):
                continue
            key = (owner, rtype, ttls[(owner, rtype)], (rdatas[0],) if len(rdatas) == 1 else tuple(sorted(rdatas)))
            hit = cache.entries.get(key)
            if hit is None or hit[1] - now < self.refresh:
                if rtype == "NSEC" and ("NSEC", rdatas[0]) not in self._wire_cache:
                    nxt, bitmap_wire = nsec_next[owner]
                    self._wire_cache[("NSEC", rdatas[0])] = self._name_wire(nxt) + bitmap_wire
                sig_lines = self._sign_rrset(origin, owner, rtype, key[2], rdatas, times)
                hit = (tuple(sig_lines), expiration)
                made += 1
            kept[key] = hit
            earliest = min(earliest, hit[1])
            got = sigs_of.get(owner)
            if got is None:
                sigs_of[owner] = list(hit[0])
            else:
                got.extend(hit[0])
        # Each owner once: its NSEC, then the signatures of all its RRsets (owner left out).
        for owner in names:
            extra.append(nsec_lines[owner])
            extra.extend(sigs_of.get(owner, ()))
        cache.entries = kept
        cache.loaded = True
        return SignedZone(extra, earliest - self.refresh, made)


# Signing many zones on every core (the publisher's first publication, a key change): worker
# processes (`python -m openflame.dns.signer`, so nothing of the caller's main module runs in
# them) each hold a ZoneSigner made from the same key files, and receive zones to sign over a
# pipe. Ed25519 signatures are deterministic, so a zone signed in a worker is byte for byte the
# zone signed in the publisher.


def _send(stream, obj: object) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(struct.pack(">Q", len(data)) + data)
    stream.flush()


def _recv(stream) -> object:
    head = stream.read(8)
    if len(head) < 8:
        raise EOFError("signing worker closed its pipe")
    (n,) = struct.unpack(">Q", head)
    data = stream.read(n)
    if len(data) < n:
        raise EOFError("signing worker closed its pipe")
    return pickle.loads(data)  # our own child process, not outside input


def _worker_main() -> None:
    """A signing worker: the signer's settings, then zones until the pipe closes."""
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    keys, validity_days, refresh_days, dnskey_ttl = _recv(stdin)
    signer = ZoneSigner(keys, validity_days=validity_days, refresh_days=refresh_days, dnskey_ttl=dnskey_ttl)
    while True:
        try:
            origin, lines, cache, now = _recv(stdin)
        except EOFError:
            return
        _send(stdout, (signer.sign(origin, lines, cache, now), cache))


def sign_many(
    signer: ZoneSigner, jobs: Sequence[tuple[str, Sequence[str], SignatureCache]], now: float, processes: int
) -> list[tuple[SignedZone, SignatureCache]]:
    """Sign several zones at ``now`` in ``processes`` worker processes; the results in the order of
    ``jobs``, each with its updated cache. Raises RuntimeError if a worker fails."""
    init = (signer.keys, signer.validity / DAY, signer.refresh / DAY, signer.dnskey_ttl)
    todo: queue.SimpleQueue[int] = queue.SimpleQueue()
    for i in range(len(jobs)):
        todo.put(i)
    results: list[tuple[SignedZone, SignatureCache] | None] = [None] * len(jobs)
    errors: list[str] = []

    def feed() -> None:
        cmd = [sys.executable, "-c", "from openflame.dns.signer import _worker_main; _worker_main()"]
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        try:
            _send(proc.stdin, init)
            while not errors:
                try:
                    i = todo.get_nowait()
                except queue.Empty:
                    break
                origin, lines, cache = jobs[i]
                _send(proc.stdin, (origin, list(lines), cache, now))
                results[i] = _recv(proc.stdout)  # type: ignore[assignment]
        except (OSError, EOFError, pickle.PickleError) as e:
            errors.append(f"signing worker {proc.pid}: {e}")
        finally:
            proc.stdin.close()
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    threads = [threading.Thread(target=feed, daemon=True) for _ in range(max(1, min(processes, len(jobs))))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors or any(r is None for r in results):
        raise RuntimeError("; ".join(errors) or "a signing worker stopped")
    return results  # type: ignore[return-value]
