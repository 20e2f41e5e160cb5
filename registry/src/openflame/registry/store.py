"""The data layer: every read and write of registry state goes through :class:`RegistryStore`.

One code path for both backends; where PostGIS can do better (validity, geodesic area,
distance queries on a GiST-indexed geography column), the branch is explicit and small.
Every public method is one transaction: it either happens whole or not at all.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import re
import secrets
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime

from shapely.geometry import MultiPolygon, Polygon
from sqlalchemy import Engine, delete, event, func, select, text, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from openflame.protocol import coverage as cov
from openflame.protocol import covering, dnssd
from openflame.protocol.keys import KeyFormatError, PublicKey
from openflame.protocol.manifest import ServiceManifest
from openflame.protocol.publication import PublishedService, PublishedSet
from openflame.protocol.registration import ServiceSpec
from openflame.protocol.signing import manifest_digest, sign_manifest
from openflame.protocol.timefmt import format_time

from . import challenges
from .db import is_postgis, make_engine
from .keystore import KeyStore
from .models import ApiToken, Domain, NodeKey, Nonce, Organization, RegistryState, Service, ServiceCell
from .settings import RegistrySettings

SLUG_RE = re.compile(r"^[a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?$")
DOMAIN_RE = re.compile(r"^(?=.{1,253}$)([a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?\.)+[a-z]([a-z0-9-]{0,61}[a-z0-9])?$")
SCOPES = frozenset({"admin", "read", "write"})


class RegistryError(Exception):
    """A refused operation: HTTP status, stable code, and a message saying what was wrong."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(message)
        self.status, self.code, self.message = status, code, message


@dataclass(frozen=True)
class Principal:
    token_id: str
    org_id: int | None  # None: the operator
    scopes: frozenset[str]

    @property
    def is_admin(self) -> bool:
        return "admin" in self.scopes


@dataclass(frozen=True)
class ServiceView:
    service_id: str
    organization: str
    version: int
    live: bool
    lease_expires_at: float
    manifest_url: str
    manifest_sha256: str | None
    host: str
    port: int
    precision: int
    cells: int
    area_m2: float
    spec: dict


def hash_secret(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


class RegistryStore:
    def __init__(self, settings: RegistrySettings, keys: KeyStore | None = None) -> None:
        self.settings = settings
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        self.engine: Engine = make_engine(settings.db_url)
        self.postgis = is_postgis(self.engine)
        if not self.postgis:
            # SQLite: writers take the write lock at BEGIN, so read-modify-write (version
            # bumps) cannot interleave; readers use a second engine with deferred BEGIN.
            self.read_engine: Engine = make_engine(settings.db_url)

            @event.listens_for(self.engine, "connect")
            def _autocommit(dbapi_conn, _rec) -> None:
                dbapi_conn.isolation_level = None

            @event.listens_for(self.engine, "begin")
            def _immediate(conn) -> None:
                conn.exec_driver_sql("BEGIN IMMEDIATE")
        else:
            self.read_engine = self.engine
        self.keys = keys or KeyStore(settings.key_dir)

    def close(self) -> None:
        self.engine.dispose()
        if self.read_engine is not self.engine:
            self.read_engine.dispose()

    @contextmanager
    def _write(self) -> Iterator[Session]:
        with Session(self.engine, expire_on_commit=False) as s, s.begin():
            yield s

    @contextmanager
    def _read(self) -> Iterator[Session]:
        with Session(self.read_engine, expire_on_commit=False) as s:
            yield s

    # ---------------------------------------------------------------- organizations, tokens

    def create_org(self, slug: str, name: str) -> Organization:
        if not SLUG_RE.match(slug):
            raise RegistryError(422, "bad_slug", "slug must be 1-63 of [a-z0-9-], not starting or ending with '-'")
        try:
            with self._write() as s:
                org = Organization(slug=slug, name=name, created_at=time.time())
                s.add(org)
                s.flush()
                return org
        except IntegrityError as e:
            raise RegistryError(409, "exists", f"organization {slug!r} exists") from e

    def list_orgs(self) -> list[Organization]:
        with self._read() as s:
            return list(s.scalars(select(Organization).order_by(Organization.slug)))

    def org_by_slug(self, slug: str) -> Organization:
        with self._read() as s:
            org = s.scalar(select(Organization).where(Organization.slug == slug))
        if org is None:
            raise RegistryError(404, "not_found", f"no organization {slug!r}")
        return org

    def create_token(self, org_id: int | None, scopes: set[str], label: str = "") -> tuple[str, str]:
        """A new API token: returns (token, token_id). Only the secret's hash is stored."""
        bad = set(scopes) - SCOPES
        if bad or not scopes:
            raise RegistryError(422, "bad_scope", f"scopes must be a non-empty subset of {sorted(SCOPES)}")
        if "admin" in scopes and org_id is not None:
            raise RegistryError(422, "bad_scope", "only operator tokens carry the 'admin' scope")
        token_id, secret = secrets.token_hex(8), secrets.token_urlsafe(32)
        with self._write() as s:
            s.add(
                ApiToken(
                    token_id=token_id,
                    org_id=org_id,
                    secret_hash=hash_secret(secret),
                    scopes=" ".join(sorted(scopes)),
                    label=label[:200],
                    created_at=time.time(),
                )
            )
        return f"oft_{token_id}_{secret}", token_id

    def authenticate(self, token: str) -> Principal | None:
        m = re.fullmatch(r"oft_([0-9a-f]{16})_([A-Za-z0-9_-]{43})", token)
        if m is None:
            return None
        token_id, secret = m.groups()
        with self._read() as s:
            row = s.scalar(select(ApiToken).where(ApiToken.token_id == token_id))
        if row is None or row.revoked_at is not None:
            return None
        if not hmac.compare_digest(row.secret_hash, hash_secret(secret)):
            return None
        return Principal(token_id, row.org_id, frozenset(row.scopes.split()))

    def revoke_token(self, token_id: str, org_id: int | None) -> None:
        """Revoke a token; an organization may revoke only its own (org_id None: the operator)."""
        with self._write() as s:
            row = s.scalar(select(ApiToken).where(ApiToken.token_id == token_id))
            if row is None or (org_id is not None and row.org_id != org_id):
                raise RegistryError(404, "not_found", f"no token {token_id!r}")
            row.revoked_at = row.revoked_at or time.time()

    def list_tokens(self, org_id: int | None) -> list[ApiToken]:
        with self._read() as s:
            q = select(ApiToken).order_by(ApiToken.created_at)
            q = q.where(ApiToken.org_id == org_id) if org_id is not None else q
            return list(s.scalars(q))

    # ---------------------------------------------------------------- domains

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
                    created_at=time.time(),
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
            row.status, row.verified_at = "verified", time.time()
            return row

    def list_domains(self, org_id: int) -> list[Domain]:
        with self._read() as s:
            return list(s.scalars(select(Domain).where(Domain.org_id == org_id).order_by(Domain.name)))

    @staticmethod
    def _domain_for_host(s: Session, org_id: int, host: str) -> str | None:
        names = s.scalars(select(Domain.name).where(Domain.org_id == org_id, Domain.status == "verified"))
        matches = [d for d in names if host == d or host.endswith("." + d)]
        return max(matches, key=len) if matches else None

    # ---------------------------------------------------------------- node keys

    def enroll_key(self, org_id: int, public_hex: str, label: str = "") -> str:
        try:
            key = PublicKey(public_hex.lower())
        except KeyFormatError as e:
            raise RegistryError(422, "bad_key", str(e)) from e
        try:
            with self._write() as s:
                s.add(
                    NodeKey(
                        org_id=org_id,
                        keyid=key.keyid,
                        public_hex=key.public_hex,
                        label=label[:200],
                        created_at=time.time(),
                    )
                )
        except IntegrityError as e:
            raise RegistryError(409, "exists", f"key {key.keyid} is already enrolled") from e
        return key.keyid

    def revoke_key(self, org_id: int, keyid: str) -> None:
        with self._write() as s:
            row = s.scalar(select(NodeKey).where(NodeKey.keyid == keyid, NodeKey.org_id == org_id))
            if row is None:
                raise RegistryError(404, "not_found", f"no node key {keyid!r} in this organization")
            row.revoked_at = row.revoked_at or time.time()

    def list_keys(self, org_id: int) -> list[NodeKey]:
        with self._read() as s:
            return list(s.scalars(select(NodeKey).where(NodeKey.org_id == org_id).order_by(NodeKey.created_at)))

    def node_key(self, keyid: str) -> NodeKey | None:
        with self._read() as s:
            row = s.scalar(select(NodeKey).where(NodeKey.keyid == keyid))
        return row if row is not None and row.revoked_at is None else None

    def nonce_seen(self, keyid: str, nonce: str, ts: datetime) -> bool:
        """Record a node request's nonce; True if it was there already (a replay)."""
        now = time.time()
        try:
            with self._write() as s:
                s.execute(delete(Nonce).where(Nonce.seen_at < now - 4 * self.settings.clock_skew_seconds - 60))
                s.add(Nonce(keyid=keyid, nonce=nonce, seen_at=now))
            return False
        except IntegrityError:
            return True

    # ---------------------------------------------------------------- services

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
        node_hex = None
        if svc.node_key_id is not None:
            nk = s.get(NodeKey, svc.node_key_id)
            node_hex = nk.public_hex if nk is not None else None
        if node_hex is None:
            raise RegistryError(422, "no_node_key", "the service has no node key: enroll one and name it")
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
        svc.manifest_doc, svc.manifest_sha256 = doc, manifest_digest(doc)
        svc.manifest_expires_at = now + self.settings.manifest_ttl_seconds

    def register_service(
        self, org_id: int, spec: ServiceSpec, node_keyid: str | None = None, via_node_key_id: int | None = None
    ) -> ServiceView:
        """Create or update a service and issue its manifest; the lease starts now."""
        now = time.time()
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
            if svc is not None and svc.org_id != org_id:
                raise RegistryError(403, "forbidden", f"service {spec.service_id!r} belongs to another organization")
            minx, miny, maxx, maxy = mp.bounds
            if svc is None:
                svc = Service(service_id=spec.service_id, org_id=org_id, version=0, created_at=now)
                s.add(svc)
            svc.node_key_id = key_pk if key_pk is not None else svc.node_key_id
            svc.spec_json = spec.model_dump_json()
            svc.host, svc.port = spec.host, spec.port
            svc.min_lon, svc.min_lat, svc.max_lon, svc.max_lat = minx, miny, maxx, maxy
            svc.area_m2, svc.precision_used = area, covered.precision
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
        if svc is None or svc.deregistered_at is not None:
            raise RegistryError(404, "not_found", f"no service {service_id!r}")
        if svc.org_id != org_id:
            raise RegistryError(403, "forbidden", f"service {service_id!r} belongs to another organization")
        return svc

    def renew(self, org_id: int, service_id: str) -> ServiceView:
        now = time.time()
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
            svc.deregistered_at = svc.updated_at = time.time()
            s.execute(delete(ServiceCell).where(ServiceCell.service_pk == svc.id))

    def get_service(self, org_id: int, service_id: str) -> ServiceView:
        with self._read() as s:
            svc = self._owned(s, org_id, service_id)
            return self._view(s, svc, s.get(Organization, org_id))

    def list_services(self, org_id: int) -> list[ServiceView]:
        with self._read() as s:
            org = s.get(Organization, org_id)
            rows = s.scalars(
                select(Service)
                .where(Service.org_id == org_id, Service.deregistered_at.is_(None))
                .order_by(Service.service_id)
            )
            return [self._view(s, r, org) for r in rows]

    def _views(self, s: Session, rows: list[Service]) -> list[ServiceView]:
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

    def _view(self, s: Session, svc: Service, org: Organization, cells: int | None = None) -> ServiceView:
        n = cells
        if n is None:
            n = s.scalar(select(func.count()).select_from(ServiceCell).where(ServiceCell.service_pk == svc.id)) or 0
        return ServiceView(
            service_id=svc.service_id,
            organization=org.slug,
            version=svc.version,
            live=svc.deregistered_at is None and svc.lease_expires_at > time.time(),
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

    # ---------------------------------------------------------------- manifests and publication

    def manifest(self, service_id: str) -> tuple[bytes, str, float] | None:
        """The current manifest document of a live service: (bytes, sha256, expires_at)."""
        now = time.time()
        with self._read() as s:
            svc = s.scalar(select(Service).where(Service.service_id == service_id))
        if svc is None or svc.deregistered_at is not None or svc.lease_expires_at <= now or svc.manifest_doc is None:
            return None
        return svc.manifest_doc, svc.manifest_sha256 or "", svc.manifest_expires_at or now

    def refresh_manifests(self, all_services: bool = False) -> int:
        """Re-sign manifests that expire within the refresh window (or all, after a key rotation)."""
        now = time.time()
        limit = now + self.settings.manifest_refresh_seconds
        count = 0
        with self._write() as s:
            q = select(Service).where(Service.deregistered_at.is_(None))
            if not all_services:
                q = q.where(Service.manifest_expires_at < limit)
            for svc in s.scalars(q.with_for_update()):
                self._sign(s, svc, s.get(Organization, svc.org_id), now)
                count += 1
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
        now = time.time()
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

    # ---------------------------------------------------------------- discovery

    def discover_cells(self, cells: list[str] | tuple[str, ...], limit: int | None = None) -> list[ServiceView]:
        """Live services published at any of ``cells``: exactly what DNS answers for them.

        With ``limit``, at most ``limit + 1`` are returned (by service id), so the caller can
        tell that the answer was cut."""
        now = time.time()
        with self._read() as s:
            pks = set()
            for i in range(0, len(cells), 500):
                pks.update(s.scalars(select(ServiceCell.service_pk).where(ServiceCell.cell.in_(cells[i : i + 500]))))
            if not pks:
                return []
            rows = list(
                s.scalars(
                    select(Service)
                    .where(Service.id.in_(pks), Service.deregistered_at.is_(None), Service.lease_expires_at > now)
                    .order_by(Service.service_id)
                    .limit(None if limit is None else limit + 1)
                )
            )
            return self._views(s, rows)

    def discover_near(self, lat: float, lon: float, radius_m: float, limit: int | None = None) -> list[ServiceView]:
        """Live services whose coverage comes within ``radius_m`` (spatial index; any radius).

        With ``limit``, at most ``limit + 1`` are returned (by service id)."""
        now = time.time()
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
                    shape = ServiceSpec.model_validate_json(r.spec_json).coverage.shape()
                    if covering.coverage_meets_circle(shape, lat, lon, radius_m):
                        rows.append(r)
                        if limit is not None and len(rows) > limit:
                            break
            return self._views(s, rows)

    def counts(self) -> dict[str, int]:
        now = time.time()
        with self._read() as s:
            return {
                "organizations": s.scalar(select(func.count()).select_from(Organization)) or 0,
                "services_live": s.scalar(
                    select(func.count())
                    .select_from(Service)
                    .where(Service.deregistered_at.is_(None), Service.lease_expires_at > now)
                )
                or 0,
            }

    def expire_leases_now(self, service_id: str) -> None:
        """Operator/test hook: end a lease immediately (as if the node stopped renewing)."""
        with self._write() as s:
            s.execute(update(Service).where(Service.service_id == service_id).values(lease_expires_at=time.time() - 1))
