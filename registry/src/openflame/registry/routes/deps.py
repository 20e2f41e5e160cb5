"""What every route needs: the app's store, settings and publication worker, the caller's
principal (bearer token) and its authorization, and the error responses of the OpenAPI."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Header, Request

from openflame.protocol.api import ErrorOut

from ..publication import PublicationWorker
from ..ratelimit import RateLimited
from ..settings import RegistrySettings
from ..store import Principal, RegistryError, RegistryStore, hash_secret

#: The error answers routes document (every one has the ErrorOut body).
ERRORS = {s: {"model": ErrorOut} for s in (400, 401, 403, 404, 409, 413, 422)}


def store(request: Request) -> RegistryStore:
    return request.app.state.store


def settings(request: Request) -> RegistrySettings:
    return request.app.state.settings


def worker(request: Request) -> PublicationWorker:
    return request.app.state.worker


Store = Annotated[RegistryStore, Depends(store)]
Settings = Annotated[RegistrySettings, Depends(settings)]
Worker = Annotated[PublicationWorker, Depends(worker)]


def principal(
    request: Request, st: Store, cfg: Settings, authorization: Annotated[str | None, Header()] = None
) -> Principal:
    if not authorization or not authorization.startswith("Bearer "):
        raise RegistryError(401, "unauthorized", "send 'Authorization: Bearer <token>'")
    token = authorization[7:].strip()
    p = st.authenticate(token)
    if p is None and cfg.admin_token_hash and hmac.compare_digest(hash_secret(token), cfg.admin_token_hash):
        p = Principal("env", None, frozenset({"admin"}))
    if p is None:
        raise RegistryError(401, "unauthorized", "unknown or revoked token")
    if p.org_id is not None:  # one organization's burst cannot slow the others down
        wait = request.app.state.org_buckets.take(f"org:{p.org_id}")
        if wait > 0:
            raise RateLimited(wait, "this organization")
    return p


def _admin(p: Annotated[Principal, Depends(principal)]) -> Principal:
    if not p.is_admin:
        raise RegistryError(403, "forbidden", "this needs an operator token")
    return p


def _org_reader(p: Annotated[Principal, Depends(principal)]) -> Principal:
    if p.org_id is None or "read" not in p.scopes:
        raise RegistryError(403, "forbidden", "this needs an organization token with the 'read' scope")
    return p


def _org_writer(p: Annotated[Principal, Depends(principal)]) -> Principal:
    if p.org_id is None or "write" not in p.scopes:
        raise RegistryError(403, "forbidden", "this needs an organization token with the 'write' scope")
    return p


Admin = Annotated[Principal, Depends(_admin)]
Reader = Annotated[Principal, Depends(_org_reader)]
Writer = Annotated[Principal, Depends(_org_writer)]
