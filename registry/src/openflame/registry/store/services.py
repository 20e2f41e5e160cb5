"""Services: coverage checks, registration, leases, manifests signed, views."""

from __future__ import annotations

import json
from datetime import UTC, datetime

import shapely
from shapely.geometry import MultiPolygon, Polygon
from sqlalchemy import delete, func, select, text
from sqlalchemy.orm import Session

from openflame.protocol import coverage as cov
from openflame.protocol import covering, dnssd
from openflame.protocol.api import ServiceOut
from openflame.protocol.manifest import MAX_MANIFEST_BYTES, ServiceManifest
from openflame.protocol.registration import ServiceSpec
from openflame.protocol.signing import manifest_digest, sign_manifest
from openflame.protocol.timefmt import format_time

from ..models import NodeKey, Organization, Service, ServiceCell
from .base import RegistryError, StoreBase
from .levels import check_levels


class ServicesMixin(StoreBase):
    def _check_coverage(self, s: Session, spec: ServiceSpec) -> tuple[MultiPolygon, float]:
        geom = spec.coverage.shape()
        mp = geom if isinstance(geom, MultiPolygon) else MultiPolygon([geom]) if isinstance(geom, Polygon) else geom
        if self.postgis:
            valid, reason, area = s.execute(
                text(
                    "SELECT ST_IsValid(g), ST_IsValidReason(g), ST_Area(g::geography) "
                    "FROM (SELECT ST_GeomFromText(:wkt, 4326) AS g) q"
                ),
                {"wkt": mp.wkt},
            ).one()
            if not valid:
                raise RegistryError(422, "bad_coverage", f"coverage is not valid: {reason}")
        else:
            area = cov.coverage_area_m2(mp)
        if area > self.settings.max_coverage_area_m2:
            raise RegistryError(
                422,
                "coverage_too_large",
                f"coverage is {area:,.0f} m2; this registry allows at most "
                f"{self.settings.max_coverage_area_m2:,.0f} m2",
            )
        return mp, float(area)

    def _manifest_url(self, service_id: str) -> str:
        return f"{self.settings.public_url.rstrip('/')}/v1/manifests/{service_id}"

    def _sign(self, s: Session, svc: Service, org: Organization, now: float) -> None:
        """Issue the next manifest version for ``svc`` (inside the caller's transaction)."""
        spec = ServiceSpec.model_validate_json(svc.spec_json)
        domain = self._domain_for_host(s, org.id, spec.host)
        if domain is None:
            raise RegistryError(
                403,
                "domain_not_verified",
                f"endpoint host {spec.host!r} is not under a verified domain of {org.slug!r}",
            )
        nk = s.get(NodeKey, svc.node_key_id) if svc.node_key_id is not None else None
        if nk is None:
            raise RegistryError(422, "no_node_key", "the service has no node key: enroll one and name it")
        if nk.revoked_at is not None:
            raise RegistryError(422, "node_key_revoked", f"node key {nk.keyid} is revoked: bind a new one")
        node_hex = nk.public_hex
        svc.version += 1
        manifest = ServiceManifest.from_dict(
            {
                "_type": "openflame/service-manifest",
                "spec_version": "1.0",
                "service_id": svc.service_id,
                "version": svc.version,
                "issued": format_time(datetime.fromtimestamp(now, UTC)),
                "expires": format_time(datetime.fromtimestamp(now + self.settings.manifest_ttl_seconds, UTC)),
                "registry": self.settings.apex,
                "organization": {"domain": domain, "name": org.name},
                "endpoint": {"url": spec.endpoint_url},
                "node_key": {"keytype": "ed25519", "scheme": "ed25519", "keyval": {"public": node_hex}},
                "coverage": spec.coverage.model_dump(mode="json", exclude_none=True),
                "map": spec.map.model_dump(mode="json", exclude_none=True),
                "capabilities": spec.capabilities.model_dump(mode="json"),
                "access": spec.access.model_dump(mode="json", exclude_none=True),
                "privacy": spec.privacy.model_dump(mode="json"),
            }
        )
        doc = sign_manifest(manifest, [self.keys.current()])
        if len(doc) > MAX_MANIFEST_BYTES:  # never sign what no client accepts
            raise RegistryError(
                422, "manifest_too_large",
                f"the manifest would be {len(doc):,} bytes; clients accept at most {MAX_MANIFEST_BYTES:,} "
                "(a simpler coverage polygon, fewer vertices, makes it smaller)",
            )  # fmt: skip
        svc.manifest_doc, svc.manifest_sha256 = doc, manifest_digest(doc)
        svc.manifest_expires_at = now + self.settings.manifest_ttl_seconds

    def register_service(
        self, org_id: int, spec: ServiceSpec, node_keyid: str | None = None, via_node_key_id: int | None = None
    ) -> ServiceOut:
        """Create or update a service and issue its manifest; the lease starts now."""
        now = self.clock()
        with self._write() as s:
            org = s.get(Organization, org_id)
            mp, area = self._check_coverage(s, spec)
            try:
                covered = covering.cover_polygon(mp, self.settings.precision, self.settings.max_publish_cells)
            except covering.CoveringError as e:
                raise RegistryError(422, "bad_coverage", str(e)) from e
            try:
                dnssd.ServiceInstance(
                    spec.service_id, spec.host, spec.port, self._manifest_url(spec.service_id), "0" * 64
                )
            except dnssd.RecordError as e:
                raise RegistryError(422, "bad_endpoint", str(e)) from e
            except ValueError as e:  # urllib's port parsing: 'https://h:99999/' passes ServiceSpec's URL check
                raise RegistryError(422, "bad_endpoint", f"endpoint_url: {e}") from e
            key_pk = via_node_key_id
            if key_pk is None and node_keyid is not None:
                nk = s.scalar(select(NodeKey).where(NodeKey.keyid == node_keyid))
                if nk is None or nk.org_id != org_id or nk.revoked_at is not None:
                    raise RegistryError(
                        403, "bad_node_key", f"node key {node_keyid!r} is not enrolled by this organization"
                    )
                key_pk = nk.id
            svc = s.scalar(select(Service).where(Service.service_id == spec.service_id).with_for_update())
            if svc is not None and svc.org_id != org_id:  # service ids are global; say no more than that
                raise RegistryError(409, "unavailable", f"service id {spec.service_id!r} is not available")
            building = check_levels(
                s, org_id, spec.service_id, spec.coverage.model_dump(mode="json", exclude_none=True), self.postgis
            )
            minx, miny, maxx, maxy = mp.bounds
            if svc is None:
                n = s.scalar(
                    select(func.count()).select_from(Service).where(
                        Service.org_id == org_id, Service.deregistered_at.is_(None)
                    )
                )
                if (n or 0) >= self.settings.max_services_per_org:
                    raise RegistryError(
                        409, "too_many_services",
                        f"this organization has {n} services, the most this registry allows "
                        f"(max_services_per_org = {self.settings.max_services_per_org})",
                    )  # fmt: skip
                svc = Service(service_id=spec.service_id, org_id=org_id, version=0, created_at=now)
                s.add(svc)
            svc.node_key_id = key_pk if key_pk is not None else svc.node_key_id
            svc.spec_json = spec.model_dump_json()
            svc.host, svc.port = spec.host, spec.port
            svc.min_lon, svc.min_lat, svc.max_lon, svc.max_lat = minx, miny, maxx, maxy
            svc.area_m2, svc.precision_used = area, covered.precision
            svc.coverage_wkb = shapely.to_wkb(mp)
            svc.building_id = building
            svc.lease_expires_at = now + self.settings.lease_seconds
            svc.updated_at, svc.deregistered_at = now, None
            s.flush()
            self._sign(s, svc, org, now)
            s.execute(delete(ServiceCell).where(ServiceCell.service_pk == svc.id))
            s.add_all([ServiceCell(service_pk=svc.id, cell=c) for c in covered.cells])
            if self.postgis:
                s.execute(
                    text("UPDATE services SET coverage_geog = ST_GeogFromText(:wkt) WHERE id = :id"),
                    {"wkt": f"SRID=4326;{mp.wkt}", "id": svc.id},
                )
            s.flush()
            return self._view(s, svc, org)

    def _owned(self, s: Session, org_id: int, service_id: str, lock: bool = False) -> Service:
        q = select(Service).where(Service.service_id == service_id)
        svc = s.scalar(q.with_for_update() if lock else q)
        # Another organization's service answers exactly as a missing one: its existence is not told.
        if svc is None or svc.deregistered_at is not None or svc.org_id != org_id:
            raise RegistryError(404, "not_found", f"no service {service_id!r}")
        return svc

    def renew(self, org_id: int, service_id: str) -> ServiceOut:
        now = self.clock()
        with self._write() as s:
            svc = self._owned(s, org_id, service_id, lock=True)
            svc.lease_expires_at = now + self.settings.lease_seconds
            svc.updated_at = now
            return self._view(s, svc, s.get(Organization, org_id))

    def deregister(self, org_id: int, service_id: str) -> None:
        """Stop publishing a service. The row stays (a tombstone), so a later re-registration
        continues its version numbers and clients never see a rollback."""
        with self._write() as s:
            svc = self._owned(s, org_id, service_id, lock=True)
            svc.deregistered_at = svc.updated_at = self.clock()
            s.execute(delete(ServiceCell).where(ServiceCell.service_pk == svc.id))

    def get_service(self, org_id: int, service_id: str) -> ServiceOut:
        with self._read() as s:
            svc = self._owned(s, org_id, service_id)
            return self._view(s, svc, s.get(Organization, org_id))

    def list_services(self, org_id: int) -> list[ServiceOut]:
        with self._read() as s:
            org = s.get(Organization, org_id)
            rows = s.scalars(
                select(Service)
                .where(Service.org_id == org_id, Service.deregistered_at.is_(None))
                .order_by(Service.service_id)
            )
            return [self._view(s, r, org) for r in rows]

    def _views(self, s: Session, rows: list[Service]) -> list[ServiceOut]:
        """Views of many services with two extra queries in all (organizations, cell counts)."""
        org_ids = {r.org_id for r in rows}
        orgs = {o.id: o for o in s.scalars(select(Organization).where(Organization.id.in_(org_ids)))}
        counts: dict[int, int] = {}
        pks = [r.id for r in rows]
        for i in range(0, len(pks), 500):
            q = (
                select(ServiceCell.service_pk, func.count())
                .where(ServiceCell.service_pk.in_(pks[i : i + 500]))
                .group_by(ServiceCell.service_pk)
            )
            counts.update({pk: int(n) for pk, n in s.execute(q)})
        return [self._view(s, r, orgs[r.org_id], counts.get(r.id, 0)) for r in rows]

    def _view(self, s: Session, svc: Service, org: Organization, cells: int | None = None) -> ServiceOut:
        n = cells
        if n is None:
            n = s.scalar(select(func.count()).select_from(ServiceCell).where(ServiceCell.service_pk == svc.id)) or 0
        return ServiceOut(
            service_id=svc.service_id,
            organization=org.slug,
            version=svc.version,
            live=svc.deregistered_at is None and svc.lease_expires_at > self.clock(),
            lease_expires_at=svc.lease_expires_at,
            manifest_url=self._manifest_url(svc.service_id),
            manifest_sha256=svc.manifest_sha256,
            host=svc.host,
            port=svc.port,
            precision=svc.precision_used,
            cells=int(n),
            area_m2=svc.area_m2,
            spec=json.loads(svc.spec_json),
        )
