"""What the explorer page draws: every live service with its coverage and published cells, and its
building and levels (the page groups services by building and stacks them by level)."""

from __future__ import annotations

import json

from sqlalchemy import select

from openflame.protocol.explorer import ExplorerService

from ..models import Domain, Organization, Service, ServiceCell
from .base import StoreBase
from .domains import domain_under


class ExplorerMixin(StoreBase):
    def explorer_services(
        self, limit: int, bbox: tuple[float, float, float, float] | None = None
    ) -> tuple[list[ExplorerService], bool]:
        """Live, published services (by service id), at most ``limit``, those whose coverage box
        meets ``bbox`` (min_lon, min_lat, max_lon, max_lat) when given; and whether more matched."""
        now = self.clock()
        with self._read() as s:
            q = select(Service).where(
                Service.deregistered_at.is_(None), Service.lease_expires_at > now, Service.manifest_sha256.is_not(None)
            )
            if bbox is not None:
                w, so, e, n = bbox
                q = q.where(Service.max_lon >= w, Service.min_lon <= e, Service.max_lat >= so, Service.min_lat <= n)
            rows = list(s.scalars(q.order_by(Service.service_id).limit(limit + 1)))
            truncated = len(rows) > limit
            rows = rows[:limit]
            orgs = {
                o.id: o for o in s.scalars(select(Organization).where(Organization.id.in_({r.org_id for r in rows})))
            }
            proven: dict[int, list[tuple[str, str]]] = {oid: [] for oid in orgs}
            for oid, name, method in s.execute(
                select(Domain.org_id, Domain.name, Domain.method).where(
                    Domain.org_id.in_(list(orgs)), Domain.status.in_(("verified", "lapsing"))
                )
            ):
                proven[oid].append((name, method))
            cells: dict[int, list[str]] = {r.id: [] for r in rows}
            pks = list(cells)
            for i in range(0, len(pks), 500):
                q2 = select(ServiceCell.service_pk, ServiceCell.cell).where(
                    ServiceCell.service_pk.in_(pks[i : i + 500])
                )
                for pk, cell in s.execute(q2):
                    cells[pk].append(cell)
            out = []
            for r in rows:
                spec = json.loads(r.spec_json)
                org = orgs[r.org_id]
                coverage = spec.get("coverage") or {}
                out.append(
                    ExplorerService.model_validate({
                        "service_id": r.service_id, "name": spec.get("name") or r.service_id,
                        "organization": {"slug": org.slug, "name": org.name,
                                         "domain": domain_under(proven[r.org_id], r.host)},
                        "coverage": spec.get("coverage"), "building": coverage.get("building"),
                        "levels": coverage.get("levels"), "precision": r.precision_used, "cells": sorted(cells[r.id]),
                        "version": r.version, "manifest_url": self._manifest_url(r.service_id),
                        "manifest_sha256": r.manifest_sha256, "lease_expires_at": r.lease_expires_at,
                        "host": r.host, "port": r.port,
                    })
                )  # fmt: skip
            return out, truncated
