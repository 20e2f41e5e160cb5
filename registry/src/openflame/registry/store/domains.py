"""Domain ownership: challenges, proofs, and which verified domain a host lies under."""

from __future__ import annotations

import secrets

from sqlalchemy import select
from sqlalchemy.orm import Session

from .. import challenges
from ..models import Domain
from .base import DOMAIN_RE, RegistryError, StoreBase


class DomainsMixin(StoreBase):
    def add_domain(self, org_id: int, name: str, method: str) -> Domain:
        name = name.strip().rstrip(".").lower()
        if not DOMAIN_RE.match(name):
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

    def verify_domain(self, org_id: int, name: str) -> Domain:
        name = name.strip().rstrip(".").lower()
        with self._read() as s:
            row = s.scalar(select(Domain).where(Domain.org_id == org_id, Domain.name == name))
        if row is None:
            raise RegistryError(404, "not_found", f"no challenge for {name!r}: add the domain first")
        if row.status == "verified":
            return row
        try:
            if row.method == "dns-01":
                challenges.check_dns(name, row.token, self.settings.challenge_resolvers)
            else:
                challenges.check_http(name, row.token, self.settings.challenge_http_overrides)
        except challenges.ChallengeFailed as e:
            raise RegistryError(409, "challenge_failed", str(e)) from e
        with self._write() as s:
            other = s.scalar(
                select(Domain).where(Domain.name == name, Domain.status == "verified", Domain.org_id != org_id)
            )
            if other is not None:
                raise RegistryError(409, "domain_taken", f"{name!r} is verified by another organization")
            row = s.get(Domain, row.id)
            row.status, row.verified_at = "verified", self.clock()
            return row

    def list_domains(self, org_id: int) -> list[Domain]:
        with self._read() as s:
            return list(s.scalars(select(Domain).where(Domain.org_id == org_id).order_by(Domain.name)))

    @staticmethod
    def _domain_for_host(s: Session, org_id: int, host: str) -> str | None:
        names = s.scalars(select(Domain.name).where(Domain.org_id == org_id, Domain.status == "verified"))
        matches = [d for d in names if host == d or host.endswith("." + d)]
        return max(matches, key=len) if matches else None
