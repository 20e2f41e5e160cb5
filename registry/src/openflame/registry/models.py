"""Tables (SQLAlchemy 2). Times are UTC epoch seconds (floats): portable across both backends.

The PostGIS backend also has ``services.coverage_geog`` (geography(MultiPolygon, 4326) with a
GiST index), created by the migration on PostgreSQL only and written by the data layer with
explicit SQL, so the ORM mapping stays the same on both backends.
"""

from __future__ import annotations

from sqlalchemy import (
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column


class Base(DeclarativeBase):
    pass


class Organization(Base):
    __tablename__ = "organizations"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    slug: Mapped[str] = mapped_column(String(63), unique=True)
    name: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[float] = mapped_column(Float)


class ApiToken(Base):
    __tablename__ = "api_tokens"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    token_id: Mapped[str] = mapped_column(String(32), unique=True)
    org_id: Mapped[int | None] = mapped_column(ForeignKey("organizations.id", ondelete="CASCADE"), nullable=True)
    secret_hash: Mapped[str] = mapped_column(String(64))
    scopes: Mapped[str] = mapped_column(String(200))
    label: Mapped[str] = mapped_column(String(200), default="")
    created_at: Mapped[float] = mapped_column(Float)
    revoked_at: Mapped[float | None] = mapped_column(Float, nullable=True)


class Domain(Base):
    __tablename__ = "domains"
    __table_args__ = (UniqueConstraint("org_id", "name"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    org_id: Mapped[int] = mapped_column(ForeignKey("organizations.id", ondelete="CASCADE"))
    name: Mapped[str] = mapped_column(String(253), index=True)
    method: Mapped[str] = mapped_column(String(16))
    token: Mapped[str] = mapped_column(String(64))
    status: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[float] = mapped_column(Float)
    verified_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    # Proofs are rechecked (docs/registry.md, "Domain proofs"): last check, and when a failing
    # proof lapses (status 'lapsing' until then, 'lapsed' after).
    checked_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    lapses_at: Mapped[float | None] = mapped_column(Float, nullable=True)


class NodeKey(Base):
    __tablename__ = "node_keys"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    org_id: Mapped[int] = mapped_column(ForeignKey("organizations.id", ondelete="CASCADE"))
    keyid: Mapped[str] = mapped_column(String(64), unique=True)
    public_hex: Mapped[str] = mapped_column(String(64))
    label: Mapped[str] = mapped_column(String(200), default="")
    created_at: Mapped[float] = mapped_column(Float)
    revoked_at: Mapped[float | None] = mapped_column(Float, nullable=True)


class Service(Base):
    __tablename__ = "services"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    service_id: Mapped[str] = mapped_column(String(63), unique=True)
    org_id: Mapped[int] = mapped_column(ForeignKey("organizations.id", ondelete="CASCADE"))
    node_key_id: Mapped[int | None] = mapped_column(ForeignKey("node_keys.id", ondelete="SET NULL"), nullable=True)
    spec_json: Mapped[str] = mapped_column(Text)
    host: Mapped[str] = mapped_column(String(253))
    port: Mapped[int] = mapped_column(Integer)
    min_lon: Mapped[float] = mapped_column(Float)
    min_lat: Mapped[float] = mapped_column(Float)
    max_lon: Mapped[float] = mapped_column(Float)
    max_lat: Mapped[float] = mapped_column(Float)
    area_m2: Mapped[float] = mapped_column(Float)
    precision_used: Mapped[int] = mapped_column(Integer)
    version: Mapped[int] = mapped_column(Integer)
    lease_expires_at: Mapped[float] = mapped_column(Float, index=True)
    created_at: Mapped[float] = mapped_column(Float)
    updated_at: Mapped[float] = mapped_column(Float)
    deregistered_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    manifest_doc: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    manifest_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    manifest_expires_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    #: The registry's change counter when DNS-visible state of this service last changed
    #: (store/publication.py): the publisher hands over the services changed since its cursor.
    change_seq: Mapped[int] = mapped_column(Integer, default=0, server_default="0", index=True)
    # The coverage as validated at registration (shapely WKB): discovery never re-validates it.
    coverage_wkb: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    #: The coverage's building id, or None: the altitude-overlap check finds the
    #: organization's other services in the same building by it (store/levels.py).
    building_id: Mapped[str | None] = mapped_column(String(64), nullable=True)


Index("ix_services_bbox", Service.min_lon, Service.max_lon, Service.min_lat, Service.max_lat)
Index("ix_services_org_building", Service.org_id, Service.building_id)


class ServiceCell(Base):
    __tablename__ = "service_cells"
    service_pk: Mapped[int] = mapped_column(ForeignKey("services.id", ondelete="CASCADE"), primary_key=True)
    cell: Mapped[str] = mapped_column(String(12), primary_key=True, index=True)


class Nonce(Base):
    __tablename__ = "nonces"
    keyid: Mapped[str] = mapped_column(String(64), primary_key=True)
    nonce: Mapped[str] = mapped_column(String(64), primary_key=True)
    seen_at: Mapped[float] = mapped_column(Float, index=True)


class RegistryState(Base):
    __tablename__ = "registry_state"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)
