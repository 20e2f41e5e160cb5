"""An organization's services: register or update (PUT), list, show, renew the lease, remove."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response

from openflame.protocol.api import ServiceOut
from openflame.protocol.registration import ServiceSpec

from ..store import RegistryError
from .deps import ERRORS, Reader, Store, Worker, Writer

router = APIRouter(prefix="/v1/org/services", tags=["services"], responses=ERRORS)


@router.put("/{service_id}", response_model=ServiceOut)
def put_service(
    service_id: str,
    spec: ServiceSpec,
    p: Writer,
    st: Store,
    w: Worker,
    node_keyid: Annotated[str | None, Query(description="enrolled node key to bind")] = None,
) -> ServiceOut:
    if spec.service_id != service_id:
        raise RegistryError(422, "invalid", "service_id in the path and the body differ")
    v = st.register_service(p.org_id, spec, node_keyid=node_keyid)
    w.notify()
    return v


@router.get("", response_model=list[ServiceOut])
def list_services(p: Reader, st: Store) -> list[ServiceOut]:
    return st.list_services(p.org_id)


@router.get("/{service_id}", response_model=ServiceOut)
def get_service(service_id: str, p: Reader, st: Store) -> ServiceOut:
    return st.get_service(p.org_id, service_id)


@router.post("/{service_id}/renew", response_model=ServiceOut)
def renew_service(service_id: str, p: Writer, st: Store, w: Worker) -> ServiceOut:
    v = st.renew(p.org_id, service_id)
    w.notify()
    return v


@router.delete("/{service_id}", status_code=204)
def delete_service(service_id: str, p: Writer, st: Store, w: Worker) -> Response:
    st.deregister(p.org_id, service_id)
    w.notify()
    return Response(status_code=204)
