"""What the registry publishes: current manifests, their refresh, and the DNS snapshot."""

from __future__ import annotations

import logging

from sqlalchemy import select

from openflame.protocol import dnssd
from openflame.protocol.publication import PublishedService, PublishedSet

from ..models import Organization, RegistryState, Service, ServiceCell
from .base import RegistryError, StoreBase

log = logging.getLogger("openflame.registry")


class PublicationMixin(StoreBase):
    def manifest(self, service_id: str) -> tuple[bytes, str, float] | None:
        """The current manifest document of a live service: (bytes, sha256, expires_at)."""
        now = self.clock()
        with self._read() as s:
            svc = s.scalar(select(Service).where(Service.service_id == service_id))
        if svc is None or svc.deregistered_at is not None or svc.lease_expires_at <= now or svc.manifest_doc is None:
            return None
        return svc.manifest_doc, svc.manifest_sha256 or "", svc.manifest_expires_at or now

    def refresh_manifests(self, all_services: bool = False) -> int:
        """Re-sign manifests that expire within the refresh window (or all, after a key rotation)."""
        now = self.clock()
        limit = now + self.settings.manifest_refresh_seconds
        count = 0
        with self._write() as s:
            q = select(Service).where(Service.deregistered_at.is_(None), Service.manifest_doc.is_not(None))
            if not all_services:
                q = q.where(Service.manifest_expires_at < limit)
            for svc in s.scalars(q.with_for_update()):
                try:
                    with s.begin_nested():  # one service that can no longer be signed blocks no other
                        self._sign(s, svc, s.get(Organization, svc.org_id), now)
                    count += 1
                except RegistryError as e:
                    log.warning("service %s is no longer signed: %s", svc.service_id, e.message)
                    svc.manifest_doc, svc.manifest_sha256 = None, None
        return count

    def next_generation(self) -> int:
        with self._write() as s:
            row = s.get(RegistryState, "generation")
            if row is None:
                row = RegistryState(key="generation", value="0")
                s.add(row)
            row.value = str(int(row.value) + 1)
            return int(row.value)

    def published_set(self) -> tuple[PublishedSet, float | None]:
        """The live services as DNS shows them, and the earliest lease expiry among them."""
        now = self.clock()
        generation = self.next_generation()
        with self._read() as s:
            rows = s.execute(
                select(
                    Service.id,
                    Service.service_id,
                    Service.host,
                    Service.port,
                    Service.manifest_sha256,
                    Service.version,
                    Service.lease_expires_at,
                )
                .where(Service.deregistered_at.is_(None), Service.lease_expires_at > now)
                .where(Service.manifest_sha256.is_not(None))  # unsigned (revoked key, lapsed domain): not published
                .order_by(Service.service_id)
            ).all()
            cells: dict[int, list[str]] = {}
            if rows:
                for pk, cell in s.execute(
                    select(ServiceCell.service_pk, ServiceCell.cell)
                    .join(Service, Service.id == ServiceCell.service_pk)
                    .where(Service.deregistered_at.is_(None), Service.lease_expires_at > now)
                ):
                    cells.setdefault(pk, []).append(cell)
        services = tuple(
            PublishedService(
                dnssd.ServiceInstance(sid, host, port, self._manifest_url(sid), sha, version),
                tuple(sorted(cells.get(pk, []))),
            )
            for pk, sid, host, port, sha, version, _ in rows
        )
        next_expiry = min((r[6] for r in rows), default=None)
        return PublishedSet(self.settings.apex, generation, services), next_expiry
