"""The node's one token check (docs/protocol.md §16): an access token from the configured issuer
(``access.issuer_keys``, audience ``service_id``), verified the same way for ``/v1/localize``
(server.py), the map data and waypoint reads, and every write route (waypoints, the map's
geo-registration, scans). A refusal says why in ``WWW-Authenticate`` (RFC 6750) the same way
everywhere: ``error`` is ``invalid_request`` for a missing token, ``invalid_token`` otherwise, and
``error_description`` is the reason (``missing``, ``expired``, ...). The body is the route's own
kind: a ``LocalizationResponse`` of status ``unauthorized`` for ``/v1/localize``, an ErrorOut
(§17) ``unauthorized`` elsewhere, both with the message ``<reason>: <detail>``."""

from __future__ import annotations

from typing import Any

from fastapi import Request
from fastapi.responses import JSONResponse

from openflame.protocol.access import AccessDenied, bearer_token, verify_token
from openflame.protocol.api import ErrorOut
from openflame.protocol.keys import PublicKey
from openflame.server.asgi import error_response

from .config import NodeSettings


def challenge(e: AccessDenied) -> dict[str, str]:
    """The ``WWW-Authenticate`` header of a refused token."""
    err = "invalid_request" if e.reason == "missing" else "invalid_token"
    return {"WWW-Authenticate": f'Bearer error="{err}", error_description="{e.reason}"'}


def _denied(status: int, code: str, message: str, bearer_error: str) -> JSONResponse:
    return error_response(
        status, ErrorOut(error=code, message=message),
        {"WWW-Authenticate": f'Bearer error="{bearer_error}", error_description="{code}"'},
    )  # fmt: skip


def unauthorized(e: AccessDenied) -> JSONResponse:
    """401 ErrorOut ``unauthorized`` for a refused token (the routes other than /v1/localize)."""
    return error_response(401, ErrorOut(error="unauthorized", message=f"{e.reason}: {e.message}"), challenge(e))


class NodeTokens:
    """The node's issuer keys and access settings, and the checks the routes ask."""

    def __init__(self, settings: NodeSettings) -> None:
        self.settings = settings
        self.access = settings.access
        self.keys = [PublicKey(k) for k in self.access.issuer_keys]
        #: Whether the node accepts writes at all (it needs issuer keys and a service id).
        self.writes = bool(self.keys and settings.service_id)

    def verify(self, request: Request) -> dict[str, Any]:
        """The claims of the request's bearer token (raises AccessDenied)."""
        access = self.access
        return verify_token(
            bearer_token(request.headers.get("authorization")), self.keys, audience=self.settings.service_id or "",
            issuer=access.issuer, leeway_s=access.leeway_s, max_lifetime_s=access.max_token_lifetime_s,
        )  # fmt: skip

    def may_read(self, request: Request) -> JSONResponse | None:
        """None, or the refusal of a read of a token map's data without a valid token."""
        if self.access.mode != "token":
            return None
        try:
            self.verify(request)
        except AccessDenied as e:
            return unauthorized(e)
        return None

    def may_write(self, request: Request) -> JSONResponse | None:
        """None, or the refusal of a write: no writes on this node (403), no valid token (401), or
        a token whose ``scope`` lacks ``access.write_scope`` (403)."""
        access = self.access
        if not self.writes:
            return error_response(
                403, ErrorOut(error="forbidden", message="this node accepts no waypoint writes: it needs service_id "
                              "and access.issuer_keys (docs/node-guide.md, waypoints)"),
            )  # fmt: skip
        try:
            claims = self.verify(request)
        except AccessDenied as e:
            return unauthorized(e)
        scopes = str(claims.get("scope") or "").split()
        if access.write_scope not in scopes:
            have = " ".join(scopes) or "(none)"
            msg = f"the token's scope {have!r} lacks {access.write_scope!r}"
            return _denied(403, "insufficient_scope", msg, "insufficient_scope")
        return None
