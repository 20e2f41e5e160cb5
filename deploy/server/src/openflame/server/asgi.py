"""What the registry and the node share as HTTP servers: the request-body limit and the handlers
that give every error the one :class:`~openflame.protocol.api.ErrorOut` shape.

Only the servers use this module; it imports FastAPI and Starlette lazily, so the client SDK does
not need them.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from openflame.protocol.api import ErrorOut, status_error, validation_error

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


class BodyTooLarge(Exception):
    """Raised from ``receive`` when a request body passes the limit. A route that catches broad
    exceptions around reading the body must let this one through (``except BodyTooLarge: raise``)."""


class BodyLimit:
    """Refuse request bodies over ``max_bytes`` with 413, whether or not Content-Length is sent:
    a declared length over the limit is refused before a byte is read, a chunked body as soon as
    the bytes received pass it (so nothing over the limit is ever spooled to memory or disk)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for k, v in scope.get("headers", []):
            if k == b"content-length" and v.isdigit() and int(v) > self.max_bytes:
                await _too_large(send, self.max_bytes)
                return
        seen = 0
        started = False

        async def limited() -> Message:
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes:
                    raise BodyTooLarge
            return msg

        async def watched(msg: Message) -> None:
            nonlocal started
            started = started or msg["type"] == "http.response.start"
            await send(msg)

        try:
            await self.app(scope, limited, watched)
        except BodyTooLarge:
            if not started:
                await _too_large(send, self.max_bytes)


class SecurityHeaders:
    """Every answer, whatever route or handler (or middleware) wrote it, carries
    ``X-Content-Type-Options: nosniff``; one that sets no ``Cache-Control`` of its own gets
    ``Cache-Control: no-store`` (an API answer may carry a secret or a caller's data, and none is
    meant for a shared cache; answers that are meant to be cached, the pages' assets, say so
    themselves). Install it last, so that it wraps the others."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def headed(msg: Message) -> None:
            if msg["type"] == "http.response.start":
                headers = list(msg.get("headers", []))
                names = {k.lower() for k, _ in headers}
                if b"x-content-type-options" not in names:
                    headers.append((b"x-content-type-options", b"nosniff"))
                if b"cache-control" not in names:
                    headers.append((b"cache-control", b"no-store"))
                msg = {**msg, "headers": headers}
            await send(msg)

        await self.app(scope, receive, headed)


#: The header of an answer that carries a secret (a new token): never stored by any cache.
NO_STORE = {"Cache-Control": "no-store"}


async def _too_large(send: Send, limit: int) -> None:
    err = ErrorOut(error="too_large", message=f"request body exceeds the limit of {limit} bytes")
    body = err.model_dump_json(exclude_none=True).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": 413, "headers": headers})
    await send({"type": "http.response.body", "body": body})


def error_response(status: int, error: ErrorOut, headers: dict[str, str] | None = None) -> Any:
    """A JSONResponse carrying ``error``."""
    from fastapi.responses import JSONResponse

    return JSONResponse(error.model_dump(mode="json", exclude_none=True), status_code=status, headers=headers)


def install_error_handlers(app: Any) -> None:
    """Starlette's own refusals (an unknown route or method, a JSON body that is not UTF-8) and
    FastAPI's validation errors, in the ErrorOut shape rather than FastAPI's ``{"detail": ...}``."""
    from fastapi.exceptions import RequestValidationError
    from starlette.exceptions import HTTPException as StarletteHTTPException

    async def _http_error(_r: Any, e: StarletteHTTPException) -> Any:
        return error_response(e.status_code, status_error(e.status_code, str(e.detail)), e.headers)

    async def _validation(_r: Any, e: RequestValidationError) -> Any:
        return error_response(422, validation_error(list(e.errors())))

    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation)


def openapi_errors(doc: dict[str, Any]) -> dict[str, Any]:
    """Declare ErrorOut in an OpenAPI document and point FastAPI's generated 422 answers
    (``HTTPValidationError``, a shape these servers never send) at it, so a client generated from
    either server's document sees one error type."""
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    if "ErrorOut" not in schemas:  # FastAPI put it there already when a route declares it (the usual way)
        js = ErrorOut.model_json_schema(ref_template=ERROR_REF.replace("ErrorOut", "{model}"))
        schemas.update(js.pop("$defs", {}))
        schemas["ErrorOut"] = js
    fastapis = "#/components/schemas/HTTPValidationError"
    for ops in doc.get("paths", {}).values():
        for op in ops.values():
            for answer in op.get("responses", {}).values() if isinstance(op, dict) else ():
                content = answer.get("content", {}).get("application/json", {})
                if content.get("schema", {}).get("$ref") == fastapis:
                    content["schema"] = {"$ref": ERROR_REF}
    if fastapis not in str(doc.get("paths")):
        schemas.pop("HTTPValidationError", None)
        schemas.pop("ValidationError", None)
    return doc


def openapi_rate_limited(doc: dict[str, Any]) -> dict[str, Any]:
    """Declare the 429 answer (ErrorOut, ``Retry-After``) on every operation: a rate limit in front
    of the routes may refuse any of them."""
    answer = {
        "description": "Too many requests (rate_limited); retry after Retry-After seconds",
        "headers": {"Retry-After": {"description": "seconds to wait", "schema": {"type": "integer"}}},
        "content": {"application/json": {"schema": {"$ref": ERROR_REF}}},
    }
    for ops in doc.get("paths", {}).values():
        for op in ops.values():
            if isinstance(op, dict) and "responses" in op:
                op["responses"].setdefault("429", answer)
    return openapi_errors(doc)


def complete_openapi_with(app: Any, complete: Callable[[dict[str, Any]], dict[str, Any]]) -> None:
    """Serve ``complete(FastAPI's generated document)`` as the app's OpenAPI, built once."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            from fastapi.openapi.utils import get_openapi

            doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            app.openapi_schema = complete(doc)
        return app.openapi_schema

    app.openapi = openapi


#: Where :func:`openapi_errors` puts the ErrorOut schema.
ERROR_REF = "#/components/schemas/ErrorOut"
