"""HTTP discovery: the services at the DNS query cells, or near a point beyond the DNS bound."""

from __future__ import annotations

import math

import shapely
from sqlalchemy import func, select, text

from openflame.protocol import covering
from openflame.protocol.api import ServiceOut
from openflame.protocol.registration import ServiceSpec

from ..models import Organization, Service, ServiceCell
from .base import StoreBase


class DiscoveryMixin(StoreBase):
    def discover_cells(self, cells: list[str] | tuple[str, ...], limit: int | None = None) -> list[ServiceOut]:
        """Live services published at any of ``cells``: exactly what DNS answers for them.

        With ``limit``, at most ``limit + 1`` are returned (by service id), so the caller can
        tell that the answer was cut."""
        now = self.clock()
        with self._read() as s:
            pks = set()
            for i in range(0, len(cells), 500):
                pks.update(s.scalars(select(ServiceCell.service_pk).where(ServiceCell.cell.in_(cells[i : i + 500]))))
            if not pks:
                return []
            rows = list(
                s.scalars(
                    select(Service)
                    .where(Service.id.in_(pks), Service.deregistered_at.is_(None), Service.lease_expires_at > now,
                           Service.manifest_sha256.is_not(None))
                    .order_by(Service.service_id)
                    .limit(None if limit is None else limit + 1)
                )
            )
            return self._views(s, rows)

    def discover_near(self, lat: float, lon: float, radius_m: float, limit: int | None = None) -> list[ServiceOut]:
        """Live services whose coverage comes within ``radius_m`` (spatial index; any radius).

        With ``limit``, at most ``limit + 1`` are returned (by service id)."""
        now = self.clock()
        with self._read() as s:
            if self.postgis:
                ids = list(
                    s.scalars(
                        text(
                            "SELECT id FROM services WHERE deregistered_at IS NULL AND lease_expires_at > :now AND "
                            "ST_DWithin(coverage_geog, ST_GeogFromText(:pt), :r) ORDER BY service_id"
                            + ("" if limit is None else " LIMIT :lim")
                        ),
                        {
                            "now": now,
                            "pt": f"SRID=4326;POINT({lon} {lat})",
                            "r": covering.effective_radius_m(radius_m),
                            "lim": None if limit is None else limit + 1,
                        },
                    )
                )
                rows = []
                for i in range(0, len(ids), 500):
                    rows += s.scalars(select(Service).where(Service.id.in_(ids[i : i + 500])))
                rows.sort(key=lambda r: r.service_id)
            else:
                # Box prefilter on the indexed bbox columns, then the exact test with shapely.
                dlat = covering.effective_radius_m(radius_m) / 110_000.0
                q = select(Service).where(
                    Service.deregistered_at.is_(None),
                    Service.lease_expires_at > now,
                    Service.min_lat <= lat + dlat,
                    Service.max_lat >= lat - dlat,
                )
                dlon = dlat / math.cos(math.radians(min(abs(lat) + dlat, 89.0)))
                if abs(lon) + dlon < 180.0:  # where the box would wrap, filter by latitude only
                    q = q.where(Service.min_lon <= lon + dlon, Service.max_lon >= lon - dlon)
                rows = []
                for r in s.scalars(q.order_by(Service.service_id)):
                    # The coverage as validated at registration: never parsed or validated again.
                    shape = (
                        shapely.from_wkb(r.coverage_wkb)
                        if r.coverage_wkb is not None
                        else ServiceSpec.model_validate_json(r.spec_json).coverage.shape()
                    )
                    if covering.coverage_meets_circle(shape, lat, lon, radius_m):
                        rows.append(r)
                        if limit is not None and len(rows) > limit:
                            break
            return self._views(s, rows)

    def counts(self) -> dict[str, int]:
        now = self.clock()
        with self._read() as s:
            return {
                "organizations": s.scalar(select(func.count()).select_from(Organization)) or 0,
                "services_live": s.scalar(
                    select(func.count())
                    .select_from(Service)
                    .where(Service.deregistered_at.is_(None), Service.lease_expires_at > now,
                           Service.manifest_sha256.is_not(None))
                )
                or 0,
            }
