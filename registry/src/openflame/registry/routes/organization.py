"""An organization's own routes: its tokens, its domain proofs and its node keys."""

from __future__ import annotations

from fastapi import APIRouter, Response
from starlette.concurrency import run_in_threadpool

from openflame.protocol.api import (
    DomainCreate,
    DomainOut,
    NodeKeyCreate,
    NodeKeyOut,
    TokenCreate,
    TokenInfo,
    TokenOut,
)
from openflame.server.asgi import NO_STORE

from .. import challenges
from ..store import RegistryError
from .deps import ERRORS, Reader, Settings, Store, Worker, Writer

router = APIRouter(prefix="/v1/org", tags=["organization"], responses=ERRORS)


@router.get("/tokens", response_model=list[TokenInfo])
def list_tokens(p: Reader, st: Store) -> list[TokenInfo]:
    return [
        TokenInfo(
            token_id=t.token_id, scopes=t.scopes.split(), label=t.label, created_at=t.created_at,
            revoked=t.revoked_at is not None,
        )
        for t in st.list_tokens(p.org_id)
    ]


@router.post("/tokens", response_model=TokenOut, status_code=201)
def create_token(body: TokenCreate, p: Writer, st: Store, response: Response) -> TokenOut:
    """A new token, shown once: the answer is never stored by a cache (``Cache-Control: no-store``)."""
    response.headers.update(NO_STORE)
    token, token_id = st.create_token(p.org_id, set(body.scopes), body.label)
    return TokenOut(token=token, token_id=token_id, scopes=sorted(body.scopes))


@router.delete("/tokens/{token_id}", status_code=204)
def revoke_token(token_id: str, p: Writer, st: Store) -> Response:
    st.revoke_token(token_id, p.org_id)
    return Response(status_code=204)


def _domain_out(d) -> DomainOut:
    if d.method == "dns-01":
        ch = {"type": "TXT", "name": challenges.dns_record_name(d.name), "value": d.token}
    else:
        ch = {"type": "http", "url": challenges.http_url(d.name, d.token, {}), "body": d.token}
    covers = "domain and subdomains" if d.method == "dns-01" else "this host only"
    return DomainOut(
        name=d.name, method=d.method, status=d.status, challenge=ch, covers=covers, checked_at=d.checked_at,
        lapses_at=d.lapses_at,
    )  # fmt: skip


async def check_challenge(d, cfg) -> None:
    """Run the domain's challenge (bounded: see challenges.py); raises ChallengeFailed."""
    if d.method == "dns-01":
        await challenges.check_dns(d.name, d.token, cfg.challenge_resolvers)
    else:
        await challenges.check_http(d.name, d.token, cfg.challenge_http_overrides, cfg.challenge_resolvers)


@router.post("/domains", response_model=DomainOut, status_code=201)
def add_domain(body: DomainCreate, p: Writer, st: Store) -> DomainOut:
    return _domain_out(st.add_domain(p.org_id, body.name, body.method))


@router.post("/domains/{name}/verify", response_model=DomainOut)
async def verify_domain(name: str, p: Writer, st: Store, cfg: Settings, w: Worker) -> DomainOut:
    # Async: a slow or hostile domain holds no worker thread while its check runs (bounded).
    d = await run_in_threadpool(st.domain_challenge, p.org_id, name)
    if d.status == "verified":
        return _domain_out(d)
    try:
        await check_challenge(d, cfg)
    except challenges.ChallengeFailed as e:
        raise RegistryError(409, "challenge_failed", str(e)) from e
    d = await run_in_threadpool(st.mark_verified, p.org_id, name)
    w.notify()  # services waiting on this domain may now sign
    return _domain_out(d)


@router.get("/domains", response_model=list[DomainOut])
def list_domains(p: Reader, st: Store) -> list[DomainOut]:
    return [_domain_out(d) for d in st.list_domains(p.org_id)]


@router.post("/node-keys", response_model=NodeKeyOut, status_code=201)
def enroll_key(body: NodeKeyCreate, p: Writer, st: Store) -> NodeKeyOut:
    st.enroll_key(p.org_id, body.public_hex, body.label)
    return NodeKeyOut.of(body.public_hex.lower(), body.label, False)


@router.get("/node-keys", response_model=list[NodeKeyOut])
def list_keys(p: Reader, st: Store) -> list[NodeKeyOut]:
    return [NodeKeyOut.of(k.public_hex, k.label, k.revoked_at is not None) for k in st.list_keys(p.org_id)]


@router.delete("/node-keys/{keyid}", status_code=204)
def revoke_key(keyid: str, p: Writer, st: Store) -> Response:
    st.revoke_key(p.org_id, keyid)
    return Response(status_code=204)
