"""The text of a zone's records: one line per record (``<owner>. <ttl> IN <type> <rdata>``), the
records from the settings (NS, glue, DS, referrals), each zone's sorted body and its SOA, and the
compact form the files are written in."""

from __future__ import annotations

import re
from collections.abc import Iterable

import dns.exception
import dns.name
import dns.rdata
import dns.rdataclass
import dns.rdatatype
from openflame.protocol import dnssd, geocell
from openflame.protocol.dnssd import CELL_TTL, INSTANCE_TTL, NEGATIVE_TTL, SERVICE_TYPE

from .layout import _BROWSE_PREFIX
from .settings import NameServer, SettingsError

_PLAIN_URL_RE = re.compile(r"^[!#-\[\]-~]+$")  # no '"' or '\\': nothing to escape in TXT


def _txt(inst: dnssd.ServiceInstance, txtvers: str) -> str:
    """TXT rdata text; the common case (nothing to escape) without the protocol's general path."""
    url = inst.manifest_url
    if not _PLAIN_URL_RE.fullmatch(url):
        return inst.txt_text(txtvers)
    if inst.level_hint is not None:
        return inst.txt_text(txtvers)
    ver = "" if inst.manifest_version is None else f' "ver={inst.manifest_version}"'
    return f'"txtvers={txtvers}" "url={url}" "sha256={inst.manifest_sha256}"{ver}'


def compact_lines(lines: Iterable[str], origin: str) -> list[str]:
    """Full-form record lines (``<owner>. <ttl> IN <type> <rdata>``) as the file writes them: the
    owner relative to ``$ORIGIN`` (``@`` for the origin), and left out, the line beginning with a
    blank (RFC 1035 §5.1), when it is the previous line's. Names inside the rdata are unchanged.
    A third fewer bytes in a signed zone with the signer's compact lines; every master-file
    parser reads it (CoreDNS, dnspython, NSD, BIND)."""
    full = origin + "."
    tail = "." + full
    n = len(tail)
    out: list[str] = []
    append = out.append
    prev = None
    for ln in lines:
        sp = ln.find(" ")
        owner = ln[:sp]
        if owner == prev:
            append(ln[sp:])
            continue
        prev = owner
        if owner.endswith(tail):
            append(owner[:-n] + ln[sp:])
        elif owner == full:
            append("@" + ln[sp:])
        else:
            append(ln)  # not under the origin (never rendered): as it is
    return out


def _line(owner: str, ttl: int, rdtype: str, rdata: str) -> str:
    return f"{owner}. {ttl} IN {rdtype} {rdata}"


def _rdata_text(rdtype: str, text: str, where: str) -> str:
    """Parse settings-given rdata with dnspython and give its canonical text."""
    try:
        rd = dns.rdata.from_text(
            dns.rdataclass.IN, dns.rdatatype.from_text(rdtype), text, origin=dns.name.root, relativize=False
        )
    except (dns.exception.DNSException, ValueError) as e:
        raise SettingsError(f"{where}: {rdtype} {text!r} is not a valid record: {e}") from e
    return rd.to_text()


class ZoneRecords:
    """The record-text half of a publisher (a mixin of :class:`~openflame.dns.zones.ZonePublisher`;
    the version-1 zone's body is :meth:`~openflame.dns.legacy.LegacyZone._legacy_lines`)."""

    def _ns_lines(self, owner: str, servers: Iterable[NameServer]) -> list[str]:
        return [_line(owner, self.settings.ns_ttl, "NS", ns.name + ".") for ns in servers]

    def _glue(self, servers: Iterable[NameServer], zones: dict[str, list[str]]) -> None:
        for ns in servers:
            for addr in ns.addresses:
                rdtype = "AAAA" if ":" in addr else "A"
                zones[self.zone_of(ns.name)].append(_line(ns.name, self.settings.ns_ttl, rdtype, addr))

    def _static_lines(self) -> dict[str, list[str]]:
        """Records that come from the settings and keys, not from services: NS, glue, DS, referrals."""
        s = self.settings
        zones: dict[str, list[str]] = {o: self._ns_lines(o, s.nameservers) for o in self._served}
        self._glue(s.nameservers, zones)
        # The apex delegates to its own child zones (same servers) and, when signing, vouches for
        # them with DS. The version-1 zone is delegated without DS: it is served unsigned.
        for origin in self.origins()[1:]:
            zones[self.apex].extend(self._ns_lines(origin, s.nameservers))
            if origin != self.legacy_zone:
                for key in self.keys:
                    zones[self.apex].append(_line(origin, s.ns_ttl, "DS", key.ds(origin).to_text()))
        for d in s.delegations:
            owner = geocell.cell_to_name(d.prefix, self.apex)
            parent = self.zone_of(owner.split(".", 1)[1])
            zones[parent].extend(self._ns_lines(owner, d.nameservers))
            for ds in d.ds:
                zones[parent].append(_line(owner, s.ns_ttl, "DS", _rdata_text("DS", ds, f"delegation {d.prefix!r}")))
            self._glue(d.nameservers, zones)
        return zones

    def _lines(self, origin: str) -> list[str]:
        """The body of one zone (everything but the SOA), sorted."""
        lines = list(self._static[origin])
        if origin == self.legacy_zone:
            return self._legacy_lines(lines)
        legacy = self._legacy.written if self.legacy_zone else {}
        browse, suffix = _BROWSE_PREFIX, self._apex_suffix + ". " + str(CELL_TTL) + " IN PTR "
        for sid in self._members[origin]:
            e = self._entries[sid]
            if e.shard_zone == origin:
                inst = e.svc.instance
                head = f"{e.target}. {INSTANCE_TTL} IN "
                lines.append(f"{head}SRV 0 0 {inst.port} {inst.host}.")
                lines.append(head + "TXT " + _txt(inst, dnssd.TXT_VERSION))
            cells = e.ptr_cells.get(origin)
            if cells:
                ptr = suffix + e.target + "."
                lines.extend(browse + ".".join(c[::-1]) + ptr for c in cells)
                if sid in legacy:
                    old = f"{suffix}{sid}.{SERVICE_TYPE}{self._apex_suffix}."
                    lines.extend(browse + ".".join(c[::-1]) + old for c in cells)
        lines.sort()
        return lines

    def _soa(self, origin: str, serial: int) -> str:
        s = self.settings
        primary = s.nameservers[0].name
        return _line(
            origin,
            s.soa_ttl,
            "SOA",
            f"{primary}. {s.rname}. {serial} {s.refresh} {s.retry} {s.expire} {NEGATIVE_TTL}",
        )
