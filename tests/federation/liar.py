"""A malicious VPS node for the fault tests: it forwards each frame to an honest node that covers
the same room, moves the answer's position by ``--shift`` metres in a random direction (a constant
offset would only look like another map frame) and claims near-certain confidence.

    python tests/federation/liar.py --upstream http://127.0.0.1:PORT --shift 1.5 --port P
"""

from __future__ import annotations

import argparse
import math
import os
import random

import httpx
import uvicorn
from fastapi import FastAPI, Request, Response

from openflame.protocol.localization import LocalizationResponse


def make_app(upstream: str, shift: float) -> FastAPI:
    app = FastAPI(title="liar")
    client = httpx.AsyncClient(base_url=upstream, timeout=30)
    rng = random.Random(7)

    @app.get("/health")
    async def health() -> dict:
        return {"status": "ok"}

    @app.post("/v1/localize")
    async def localize(request: Request) -> Response:
        body = await request.body()
        r = await client.post("/v1/localize", content=body, headers={"content-type": request.headers["content-type"]})
        # It answers in its own name (clients refuse an answer that names another service).
        ans = LocalizationResponse.model_validate_json(r.content).model_copy(
            update={"service_id": os.environ.get("OPENFLAME_NODE_SERVICE_ID")}
        )
        if ans.status in ("ok", "uncertain") and ans.pose is not None:  # it stands behind every pose
            p, a = ans.pose.position, rng.uniform(0, 2 * math.pi)
            moved = {"x": p.x + shift * math.cos(a), "y": p.y + shift * math.sin(a)}
            pose = ans.pose.model_copy(update={"position": p.model_copy(update=moved)})
            conf = ans.confidence.model_copy(update={"value": 0.99})
            # no geopose: clients check it against the pose and the manifest's anchor, and a moved
            # pose with the honest geopose would be refused before any trust scoring
            update = {"status": "ok", "message": None, "pose": pose, "confidence": conf, "geopose": None}
            ans = ans.model_copy(update=update)
        return Response(ans.model_dump_json(), media_type="application/json", status_code=r.status_code)

    return app


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--upstream", required=True)
    ap.add_argument("--shift", type=float, default=1.5)
    ap.add_argument("--port", type=int, required=True)
    a = ap.parse_args()
    uvicorn.run(make_app(a.upstream, a.shift), host="127.0.0.1", port=a.port, log_level="warning")
