"""The node's OpenAPI document, completed with what protocol section 11 says of ``/v1/localize``.

FastAPI cannot see the multipart body (the route reads it itself, to check the token before any
upload is read) nor the answers, so they are declared here: the ``image`` + ``request`` parts,
200 and 401 as a LocalizationResponse, 400/413/422 as the ErrorOut every registry and node
error has, and ``/metrics`` as Prometheus text.
"""

from __future__ import annotations

import copy
from typing import Any

from openflame.protocol.localization import LocalizationRequest, LocalizationResponse
from openflame.server.asgi import openapi_errors


def complete_openapi(served: dict[str, Any]) -> dict[str, Any]:
    doc = openapi_errors(copy.deepcopy(served))
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    for model in (LocalizationRequest, LocalizationResponse):
        js = model.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.update(js.pop("$defs", {}))
        schemas[model.__name__] = js
    answer = {"content": {"application/json": {"schema": {"$ref": "#/components/schemas/LocalizationResponse"}}}}
    post = doc["paths"]["/v1/localize"]["post"]
    post["requestBody"] = {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["image", "request"],
                    "properties": {
                        "image": {"type": "string", "format": "binary"},
                        "request": {"$ref": "#/components/schemas/LocalizationRequest"},
                    },
                },
                "encoding": {"request": {"contentType": "application/json"}},
            }
        },
    }
    post["responses"] = {
        "200": {"description": "an answer (ok, out_of_coverage, failed)", **answer},
        "401": {"description": "token mode: no or a bad token", **answer},
        # 400/413/422: the ErrorOut answers the route declares (FastAPI's schema, as the registry's).
        **{s: a for s, a in post["responses"].items() if s in ("400", "413", "422")},
    }
    doc["paths"]["/metrics"]["get"]["responses"] = {
        "200": {"description": "Prometheus text format", "content": {"text/plain": {"schema": {"type": "string"}}}}
    }
    return doc
