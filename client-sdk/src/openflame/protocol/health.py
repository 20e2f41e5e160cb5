"""The ``GET /health`` answers of the node and the registry (docs/protocol.md §22): what an
operator's monitor, a container health check (deploy/healthcheck.py) and the testbed read of a
running server. Both servers build them (``openflame.node.server``,
``openflame.registry.routes.health``); the TypeScript twin, health.ts, checks them in a browser or
a Node monitor. tests/vectors/health_bodies.json holds both languages to the same bodies.

Strict, unknown fields refused. ``publication.dns`` is the DNS publisher's own report: present
only when the registry's publisher gives one (the DNS part's does; a registry without a publisher
plug-in, or with one that reports nothing, leaves the key out; the route writes only the keys set).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from .manifest import PrivacyPolicy


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


# ---------------------------------------------------------------- the node


class MapHealth(_Body):
    """The map in service."""

    version: int | None = Field(ge=1, description="the map version in service (null: an unversioned map)")
    frame_id: str
    metric_scale: bool
    images: int = Field(ge=0)
    points3D: int = Field(ge=0)  # noqa: N815 (COLMAP's name)


class RegistrarStatus(_Body):
    """The node's registrar: whether its lease with the registry is held, and its request counts
    (``register`` is spelled ``register_`` in Python: BaseModel has a ``register``)."""

    model_config = ConfigDict(serialize_by_alias=True)

    registry: str
    registered: bool
    lease_expires_at: float | None = Field(description="Unix seconds; null before the first lease")
    last_error: str | None
    register_: int = Field(ge=0, alias="register")
    renew: int = Field(ge=0)
    deregister: int = Field(ge=0)
    errors: int = Field(ge=0)
    updates: int = Field(ge=0, description="changed specs handed to the registrar (a new map version or anchor)")


class AdmissionStatus(_Body):
    """Admission control of ``/v1/localize`` (docs/node-guide.md): its caps, the requests in it
    now, and the refusals so far by reason."""

    inflight: int = Field(ge=0, description="requests localized at once, at most")
    queued: int = Field(ge=0, description="requests waiting for a place, at most")
    per_client: int = Field(ge=0)
    wait_s: float = Field(ge=0)
    running: int = Field(ge=0)
    waiting: int = Field(ge=0)
    refused: dict[str, int]


class NodeHealth(_Body):
    """The node's ``GET /health``."""

    status: Literal["ok"]
    map: MapHealth
    conf: str = Field(description="the feature configuration of the map in service")
    place_gate: float | None = Field(description="the place-recognition gate (null: none)")
    confidence_method: str
    masking: str | None
    access: str = Field(description="public | token")
    privacy: PrivacyPolicy
    registration: RegistrarStatus | None = Field(description="null: the node registers with no registry")
    admission: AdmissionStatus


# ---------------------------------------------------------------- the registry


class SkippedService(_Body):
    """A live service left out of DNS publication, and why."""

    service_id: str
    reason: str


class DnsPublicationStatus(_Body):
    """The DNS part's publisher: the zones it serves and the change it has published up to."""

    zones: int = Field(ge=0)
    services: int = Field(ge=0)
    cursor: int | None
    skipped: list[SkippedService]
    legacy_pending: bool = Field(description="a version-1 zone still to be written")
    signed: bool = Field(description="DNSSEC: the zones are signed")


class PublicationStatus(_Body):
    """The registry's publication worker."""

    role: Literal["publisher", "standby"] = Field(description="publisher: this registry holds the publication lease")
    published: int = Field(ge=0, description="hand-overs to the publisher that succeeded")
    cursor: int | None
    generation: int | None
    services: int | None = Field(ge=0)
    last_error: str | None
    skipped: list[SkippedService]
    dns: DnsPublicationStatus | None = Field(default=None, description="absent without a publisher's report")


class RegistryHealth(_Body):
    """The registry's ``GET /health``."""

    status: Literal["ok"]
    publication: PublicationStatus
    organizations: int = Field(ge=0)
    services_live: int = Field(ge=0)
