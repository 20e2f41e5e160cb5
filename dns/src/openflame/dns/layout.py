"""Where a published service's records go: the zones of an apex (shards, the version-1 zone)
and each service's place in them (its instance shard, the zones of its PTRs). No record text and
no files here; :class:`openflame.dns.zones.ZonePublisher` composes this with the rest."""

from __future__ import annotations

import hashlib
import re

from openflame.protocol import dnssd, geocell
from openflame.protocol.dnssd import SERVICE_TYPE
from openflame.protocol.publication import PublishedService

_URL_RE = re.compile(r"^https?://[!-~]+$")
_SHA_RE = re.compile(r"^[0-9a-f]{64}$")
_CELL_RE = re.compile(r"^[0-9b-hjkmnp-z]{1,12}$")
_BROWSE_PREFIX = SERVICE_TYPE + "."


def _service_digest(svc: PublishedService) -> str:
    """A digest of everything a service's records are rendered from. A new field of the instance
    or the service changes the protocol's source, and with it the saved state's fingerprint."""
    i = svc.instance
    text = (
        f"{i.service_id}\0{i.host}\0{i.port!r}\0{i.manifest_url}\0{i.manifest_sha256}\0{i.manifest_version!r}"
        f"\0{svc.cells!r}"
    )
    if i.level_hint is not None:  # absent: the digest of a service without levels is what it was
        text += f"\0{i.level_hint.txt_strings()!r}"
    return hashlib.blake2b(text.encode(), digest_size=12).hexdigest()


def _canonical_cells(cells: tuple[str, ...]) -> tuple[str, ...]:
    """A service's cells sorted and without repeats (as the registry hands them, almost always)."""
    if type(cells) is not tuple or list(cells) != sorted(set(cells)):
        return tuple(sorted(set(cells)))
    return cells


def legacy_instance_zone(apex: str) -> str:
    """The zone of the version-1 instance names (``<id>._openflame._tcp.<apex>``)."""
    return f"{SERVICE_TYPE}.{apex}"


# Kept for callers of version 1: the old name of :func:`legacy_instance_zone`.
instance_zone = legacy_instance_zone


def shard_origin(prefix: str, apex: str) -> str:
    """The zone of a shard: the DNS name of its geohash prefix (``dr`` -> ``r.d.<apex>``)."""
    return geocell.cell_to_name(prefix, apex)


class _Entry:
    """One published service as this publisher lays it out."""

    __slots__ = ("digest", "dropped", "ptr_cells", "shard_zone", "svc", "target", "zones")

    def __init__(
        self,
        svc: PublishedService,
        shard_zone: str,
        target: str,
        ptr_cells: dict[str, tuple[str, ...]],
        dropped: int,
        digest: str | None = None,
    ) -> None:
        self.svc = svc
        self.digest = digest if digest is not None else _service_digest(svc)
        self.shard_zone = shard_zone  # where its SRV/TXT live
        self.target = target  # its instance name (version 2), without the dot
        self.ptr_cells = ptr_cells  # zone -> cells whose PTR lives there
        self.dropped = dropped  # cells inside delegated prefixes
        self.zones = frozenset((shard_zone, *ptr_cells))  # every zone it has records in


class ZoneLayout:
    """The layout half of a publisher (a mixin of :class:`~openflame.dns.zones.ZonePublisher`,
    which sets ``apex``, ``k``, ``settings``, ``legacy_zone``, ``_shards``, ``_shard_by_index``,
    ``_served``, ``_delegated``, ``_delegated_lengths``, ``_apex_suffix`` and ``_long_apex``)."""

    def _enum_shards(self, prefix: str) -> None:
        if prefix in self._delegated:
            return
        if len(prefix) == self.k:
            self._shards[prefix] = shard_origin(prefix, self.apex)
            return
        for c in geocell.ALPHABET:
            self._enum_shards(prefix + c)

    def origins(self) -> list[str]:
        """Every zone this publisher serves: the apex, the shards not delegated away, the version-1 zone."""
        extra = [self.legacy_zone] if self.legacy_zone else []
        return [self.apex, *sorted(self._shards.values()), *extra]

    def zone_of(self, name: str) -> str:
        """The served zone that holds ``name`` (longest matching origin)."""
        name = name.rstrip(".").lower()
        while True:
            if name in self._served:
                return name
            if "." not in name:
                return self.apex
            name = name.split(".", 1)[1]

    def _cell_zone(self, cell: str) -> str | None:
        """The zone of a cell's PTR, or None when the cell lies in a prefix delegated away."""
        for n in self._delegated_lengths:
            if cell[:n] in self._delegated:
                return None
        if len(cell) >= self.k:
            return self._shards[cell[: self.k]]
        return self.apex

    def instance_shard(self, service_id: str) -> str | None:
        """The first shard of the id's hash sequence (:func:`dnssd.instance_shard`) that this
        publisher serves (a shard inside a prefix delegated to another registry is passed over)."""
        # Attempt 0 inline (the same arithmetic as the protocol's, checked by a test).
        n = int.from_bytes(hashlib.sha256(service_id.encode()).digest()[:4], "big") >> (32 - 5 * self.k)
        s = self._shard_by_index[n]
        if s is not None:
            return s
        for attempt in range(1, 64):
            s = dnssd.instance_shard(service_id, self.k, attempt)
            if s in self._shards:
                return s
        return None

    def _entry(self, svc: PublishedService) -> _Entry | str:
        """Lay one service out, or say why it cannot be rendered. Cheap checks only (no dnspython),
        but everything that reaches a zone file is checked here: the renderer never writes a line
        CoreDNS would refuse, whatever the registry handed over."""
        try:
            inst = svc.instance
            sid = inst.service_id
            if not isinstance(sid, str) or not dnssd.SERVICE_ID_RE.fullmatch(sid):
                return f"service id {str(sid)[:80]!r} is not one DNS label of [a-z0-9-]"
            host = inst.host
            if not isinstance(host, str) or not dnssd.HOST_RE.fullmatch(host):
                return f"endpoint host {str(host)[:80]!r} is not a DNS name of letters, digits, hyphens and dots"
            if type(inst.port) is not int or not 1 <= inst.port <= 65535:
                return f"port {inst.port!r} is outside 1..65535"
            url = inst.manifest_url
            if not isinstance(url, str) or not _URL_RE.fullmatch(url) or len(url) > 251:
                return f"manifest url {str(url)[:80]!r} is not a printable absolute http(s) URL of at most 251 bytes"
            if not isinstance(inst.manifest_sha256, str) or not _SHA_RE.fullmatch(inst.manifest_sha256):
                return "manifest sha256 is not 64 lower-case hex characters"
            ver = inst.manifest_version
            if ver is not None and (type(ver) is not int or not 0 <= ver < 10**240):
                return f"manifest version {str(ver)[:40]!r} is not a non-negative integer"
            if inst.level_hint is not None:
                try:
                    hint = inst.level_hint.txt_strings()
                except (TypeError, ValueError) as e:
                    return f"level hint is not rendered: {e}"
                if not all(dnssd.level_hint_string_ok(h) for h in hint):
                    return f"level hint {str(hint)[:80]!r} is not the protocol's alt= / lvl= form"
            cells = _canonical_cells(svc.cells)
            for c in cells:
                if not isinstance(c, str) or not _CELL_RE.fullmatch(c):
                    return f"cell {str(c)[:20]!r} is not a lower-case geohash of 1 to 12 characters"
        except (TypeError, AttributeError) as e:
            return f"not a published service: {e}"
        return self._layout(svc, sid, cells)

    def _layout(
        self,
        svc: PublishedService,
        sid: str,
        cells: tuple[str, ...],
        digest: str | None = None,
        shard_zone: str | None = None,
    ) -> _Entry | str:
        """Where a service's records go (no checks of its values: :meth:`_entry` made them).
        ``shard_zone``: its instance shard's zone, when already known (a restart's saved state)."""
        if shard_zone is None:
            shard = self.instance_shard(sid)
            if shard is None:
                return "every shard of its id lies in a delegated prefix"
            shard_zone = self._shards[shard]
        target = f"{sid}.{SERVICE_TYPE}.{shard_zone}"
        if len(target) > 253 or (self._long_apex and cells and len(self._browse(max(cells, key=len))) > 253):
            return "its names are longer than 253 characters under this apex"
        ptr: dict[str, list[str]] = {}
        dropped = 0
        k, shards = self.k, self._shards
        for c in cells:
            if self._delegated_lengths:
                z = self._cell_zone(c)
            else:
                z = shards[c[:k]] if len(c) >= k else self.apex
            if z is None:
                dropped += 1  # the other registry answers for this cell; a record here would be occluded
                continue
            ptr.setdefault(z, []).append(c)
        return _Entry(svc, shard_zone, target, {z: tuple(cs) for z, cs in ptr.items()}, dropped, digest)

    def _browse(self, cell: str) -> str:
        return _BROWSE_PREFIX + ".".join(cell[::-1]) + self._apex_suffix
