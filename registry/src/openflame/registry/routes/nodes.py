"""Node-signed requests (docs/protocol.md §14): a node registers, renews and deregisters its own
service with a request signed by its enrolled key."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

from fastapi import APIRouter, Request

from openflame.protocol.api import NodeRequestOut
from openflame.protocol.keys import PublicKey
from openflame.protocol.registration import MAX_NODE_REQUEST_BYTES, NodeRequestRejected, verify_node_request

from ..store import RegistryError
from .deps import ERRORS, Settings, Store, Worker

router = APIRouter(prefix="/v1/nodes", tags=["nodes"], responses=ERRORS)
_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {
                "schema": {"type": "object", "description": "a signed node request envelope (docs/protocol.md)"}
            }
        },
    }
}


@router.post("/requests", response_model=NodeRequestOut, openapi_extra=_BODY)
async def node_request(request: Request, st: Store, cfg: Settings, w: Worker) -> NodeRequestOut:
    body = await request.body()
    if len(body) > MAX_NODE_REQUEST_BYTES:
        raise RegistryError(413, "too_large", f"node request exceeds {MAX_NODE_REQUEST_BYTES} bytes")

    def lookup(keyid: str) -> PublicKey | None:
        nk = st.node_key(keyid)
        return None if nk is None else PublicKey(nk.public_hex)

    try:
        req, keyid = verify_node_request(
            body,
            registry=cfg.apex,
            lookup_key=lookup,
            nonce_seen=st.nonce_seen,
            now=datetime.fromtimestamp(st.clock(), UTC),
            skew=timedelta(seconds=cfg.clock_skew_seconds),
        )
    except NodeRequestRejected as e:
        status = 401 if e.reason in ("unknown_key", "bad_signature", "stale", "replay") else 422
        status = 413 if e.reason == "too_large" else status
        raise RegistryError(status, e.reason, e.message) from e
    nk = st.node_key(keyid)
    if req.action == "register":
        assert req.service is not None
        v = st.register_service(nk.org_id, req.service, via_node_key_id=nk.id)
    elif req.action == "renew":
        v = st.renew(nk.org_id, req.service_id)
    else:
        st.deregister(nk.org_id, req.service_id)
        v = None
    w.notify()
    return NodeRequestOut(action=req.action, service=v)
