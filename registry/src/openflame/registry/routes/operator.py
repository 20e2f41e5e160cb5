"""The operator's routes: organizations and their first tokens, token revocation."""

from __future__ import annotations

from fastapi import APIRouter, Response

from openflame.protocol.api import OrgCreate, OrgOut, TokenCreate, TokenOut
from openflame.server.asgi import NO_STORE

from .deps import ERRORS, Admin, Store

router = APIRouter(prefix="/v1/admin", tags=["operator"], responses=ERRORS)


@router.post("/organizations", response_model=OrgOut, status_code=201)
def create_org(body: OrgCreate, _p: Admin, st: Store) -> OrgOut:
    org = st.create_org(body.slug, body.name)
    return OrgOut(slug=org.slug, name=org.name, created_at=org.created_at)


@router.get("/organizations", response_model=list[OrgOut])
def list_orgs(_p: Admin, st: Store) -> list[OrgOut]:
    return [OrgOut(slug=o.slug, name=o.name, created_at=o.created_at) for o in st.list_orgs()]


@router.post("/organizations/{slug}/tokens", response_model=TokenOut, status_code=201)
def admin_create_token(slug: str, body: TokenCreate, _p: Admin, st: Store, response: Response) -> TokenOut:
    """A new token, shown once: the answer is never stored by a cache (``Cache-Control: no-store``)."""
    response.headers.update(NO_STORE)
    org = st.org_by_slug(slug)
    token, token_id = st.create_token(org.id, set(body.scopes), body.label)
    return TokenOut(token=token, token_id=token_id, scopes=sorted(body.scopes))


@router.delete("/tokens/{token_id}", status_code=204)
def admin_revoke_token(token_id: str, _p: Admin, st: Store) -> Response:
    st.revoke_token(token_id, None)
    return Response(status_code=204)
