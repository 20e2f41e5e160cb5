"""Domain ownership: challenges, proofs, and which verified domain a host lies under."""

from __future__ import annotations

import secrets

from sqlalchemy import select
from sqlalchemy.orm import Session

from ..models import Domain
from .base import DOMAIN_RE, RegistryError, StoreBase


class DomainsMixin(StoreBase):
    def add_domain(self, org_id: int, name: str, method: str) -> Domain:
        name = name.strip().rstrip(".").lower()
        if not DOMAIN_RE.fullmatch(name):
            raise RegistryError(422, "bad_domain", f"{name!r} is not a DNS domain name")
        if method not in ("dns-01", "http-01"):
            raise RegistryError(422, "bad_method", "method must be 'dns-01' or 'http-01'")
        with self._write() as s:
            row = s.scalar(select(Domain).where(Domain.org_id == org_id, Domain.name == name))
            if row is None:
                row = Domain(
                    org_id=org_id,
                    name=name,
                    method=method,
                    token=secrets.token_urlsafe(32),
                    status="pending",
                    created_at=self.clock(),
                )
                s.add(row)
            elif row.status != "verified":
                row.method = method
            s.flush()
            return row

    def domain_challenge(self, org_id: int, name: str) -> Domain:
        """The organization's challenge for ``name`` (404 when it never added the domain)."""
        name = name.strip().rstrip(".").lower()
        with self._read() as s:
            row = s.scalar(select(Domain).where(Domain.org_id == org_id, Domain.name == name))
        if row is None:
            raise RegistryError(404, "not_found", f"no challenge for {name!r}: add the domain first")
        return row

    def mark_verified(self, org_id: int, name: str) -> Domain:
        """Record a passed check (first proof or recheck)."""
        name = name.strip().rstrip(".").lower()
        now = self.clock()
        with self._write() as s:
            row = s.scalar(select(Domain).where(Domain.org_id == org_id, Domain.name == name))
            if row is None:
                raise RegistryError(404, "not_found", f"no challenge for {name!r}: add the domain first")
            other = s.scalar(
                select(Domain).where(Domain.name == name, Domain.status != "pending", Domain.org_id != org_id)
            )
            if other is not None and other.status != "lapsed":
                raise RegistryError(409, "domain_taken", f"{name!r} is verified by another organization")
            if row.status != "verified" and row.status != "lapsing":
                row.verified_at = now
            row.status, row.checked_at, row.lapses_at = "verified", now, None
            return row

    def due_rechecks(self, limit: int = 20) -> list[Domain]:
        """Proven domains whose last check is older than ``domain_recheck_seconds``."""
        cut = self.clock() - self.settings.domain_recheck_seconds
        with self._read() as s:
            q = (
                select(Domain)
                .where(Domain.status.in_(("verified", "lapsing")))
                .where((Domain.checked_at < cut) | Domain.checked_at.is_(None))
                .order_by(Domain.checked_at)
                .limit(limit)
            )
            return list(s.scalars(q))

    def record_failed_recheck(self, domain_id: int) -> Domain:
        """A recheck failed: the proof lapses ``domain_grace_seconds`` after the first failure; a
        lapsed domain's services lose their manifests (they leave DNS at the next publication)."""
        now = self.clock()
        with self._write() as s:
            row = s.get(Domain, domain_id)
            row.checked_at = now
            if row.status == "verified":
                row.status, row.lapses_at = "lapsing", now + self.settings.domain_grace_seconds
            elif row.status == "lapsing" and row.lapses_at is not None and now >= row.lapses_at:
                row.status = "lapsed"
                self._unpublish_unproven(s, row.org_id)
            return row

    def list_domains(self, org_id: int) -> list[Domain]:
        with self._read() as s:
            return list(s.scalars(select(Domain).where(Domain.org_id == org_id).order_by(Domain.name)))

    @staticmethod
    def _domain_for_host(s: Session, org_id: int, host: str) -> str | None:
        """The organization's proven domain the endpoint host lies under, or None. A dns-01
        proof covers the domain and every name under it; an http-01 proof only the exact host."""
        rows = s.execute(
            select(Domain.name, Domain.method).where(
                Domain.org_id == org_id, Domain.status.in_(("verified", "lapsing"))
            )
        ).all()
        return domain_under([(d, m) for d, m in rows], host)

    def _unpublish_unproven(self, s: Session, org_id: int) -> None:
        """Drop the manifests of the organization's services whose host no proven domain covers."""
        from ..models import Service

        for svc in s.scalars(select(Service).where(Service.org_id == org_id, Service.manifest_doc.is_not(None))):
            if self._domain_for_host(s, org_id, svc.host) is None:
                svc.manifest_doc, svc.manifest_sha256 = None, None


def domain_under(proven: list[tuple[str, str]], host: str) -> str | None:
    """Of (domain, method) proofs, the longest domain the endpoint host lies under, or None: a
    dns-01 proof covers the domain and every name under it, an http-01 proof only the exact host."""
    matches = [d for d, m in proven if host == d or (m == "dns-01" and host.endswith("." + d))]
    return max(matches, key=len) if matches else None
