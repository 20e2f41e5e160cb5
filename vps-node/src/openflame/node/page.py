"""The node page (docs/node-guide.md "The node page"): ``/`` and its assets, ``GET /v1/node``
(the service as the page shows it), ``GET /v1/map`` (statistics and the map cameras) and
``GET /v1/map/points`` (the 3D points, binary). ``/`` and ``/v1/node`` are public (they say what
the manifest says); the map data is read by whoever may use the map (:mod:`.tokens`).

The pages themselves (vps-node/web) are built at build time into this package's ``pages/``
(``npm run build`` at the repository root) and served from there, or from ``web.assets_dir``;
they load nothing from any other host.
"""

from __future__ import annotations

import json
import threading
import time
from datetime import UTC, datetime
from typing import Any

import httpx
import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import Response

from openflame.protocol.api import ErrorOut
from openflame.protocol.nodeinfo import POINTS_LAYOUT, MapInfo, NodeInfo
from openflame.server.webpages import assets_dir, content_security_policy, serve_page

from .config import NodeSettings, configured_coverage
from .privacy import manifest_policy
from .waypoints import WaypointStore

#: The manifest the node page shows: fetched from the registry at most this often, this large.
MANIFEST_TTL_S, MANIFEST_MAX_BYTES, MANIFEST_TIMEOUT_S = 300.0, 262_144, 3.0


class MapData:
    """What the page draws from the loaded bundle, computed once on first use: the points (thinned
    evenly to ``max_points``) with their colours, and each map image's camera."""

    def __init__(self, bundle: Any, max_points: int) -> None:
        self.bundle, self.max_points = bundle, max_points
        self._lock = threading.Lock()
        self._points: bytes | None = None
        self._count = 0
        self._cameras: list[dict[str, Any]] | None = None

    def points(self) -> tuple[bytes, int]:
        with self._lock:
            if self._points is None:
                xyz = np.asarray(self.bundle.xyz, np.float64).reshape(-1, 3)
                idx = np.arange(len(xyz))
                if len(idx) > self.max_points:
                    idx = np.linspace(0, len(xyz) - 1, self.max_points).round().astype(np.int64)
                ids = self.bundle.point_ids[idx]
                rgb = np.array([self.bundle.rec.points3D[int(i)].color for i in ids], np.uint8).reshape(-1, 3)
                self._points = xyz[idx].astype("<f4").tobytes() + rgb.tobytes()
                self._count = len(idx)
            return self._points, self._count

    def cameras(self) -> list[dict[str, Any]]:
        with self._lock:
            if self._cameras is None:
                cams = []
                rec = self.bundle.rec
                for m in self.bundle.images:
                    img = rec.image(m.image_id)
                    T = img.cam_from_world()
                    Rcw, tcw = np.asarray(T.rotation.matrix()), np.asarray(T.translation)
                    cam = rec.cameras[img.camera_id]
                    K = np.asarray(cam.calibration_matrix())
                    cams.append(
                        {
                            "name": m.name, "width": int(cam.width), "height": int(cam.height),
                            "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
                            "R": (Rcw.T).reshape(-1).round(6).tolist(), "t": (-Rcw.T @ tcw).round(5).tolist(),
                        }
                    )  # fmt: skip
                self._cameras = cams
            return self._cameras


class ManifestCache:
    """The service's signed manifest as the registry serves it (URL from the last registration
    answer), fetched on demand, bounded in bytes and time, kept for a while."""

    def __init__(self, registrar: Any) -> None:
        self.registrar = registrar
        self._lock = threading.Lock()
        self._at = 0.0
        self._value: dict[str, Any] | None = None
        self._error: str | None = None

    def get(self) -> tuple[dict[str, Any] | None, str | None]:
        service = getattr(self.registrar, "service", None) if self.registrar is not None else None
        if service is None:
            return None, None if self.registrar is None else "not registered yet"
        with self._lock:
            ttl = MANIFEST_TTL_S if self._value is not None else 10.0
            if time.time() - self._at > ttl or (self._value or {}).get("version", -1) < service.version:
                self._value, self._error = self._fetch(service.manifest_url)
                self._at = time.time()
            return self._value, self._error

    @staticmethod
    def _fetch(url: str) -> tuple[dict[str, Any] | None, str | None]:
        try:
            with httpx.Client(timeout=MANIFEST_TIMEOUT_S, follow_redirects=False) as c, c.stream("GET", url) as r:
                if r.status_code != 200:
                    return None, f"the registry answered {r.status_code} for {url}"
                buf = b""
                for chunk in r.iter_bytes():
                    buf += chunk
                    if len(buf) > MANIFEST_MAX_BYTES:
                        return None, f"the manifest at {url} is larger than {MANIFEST_MAX_BYTES} bytes"
            signed = json.loads(buf)["signed"]
            return {
                "url": url, "version": signed.get("version"), "organization": signed.get("organization"),
                "expires": signed.get("expires"), "registry": signed.get("registry"),
            }, None  # fmt: skip
        except (httpx.HTTPError, ValueError, KeyError, TypeError) as e:
            return None, f"the manifest could not be read from {url}: {type(e).__name__}"


def install_page(
    app: FastAPI,
    settings: NodeSettings,
    bundle: Any,
    registrar: Any,
    may_read: Any,
    store: WaypointStore,
    writes: bool,
) -> None:
    """``/``, its assets, ``/v1/node``, ``/v1/map`` and ``/v1/map/points``."""
    access = settings.access
    served: dict[str, Any] = {"bundle": bundle, "data": MapData(bundle, settings.web.max_points)}

    def current() -> tuple[Any, MapData]:
        """The bundle in service (a hot swap may have replaced the one the node started with)."""
        maps = getattr(app.state, "maps", None)
        b = maps.localizer.bundle if maps is not None else bundle
        if served["bundle"] is not b:
            served.update(bundle=b, data=MapData(b, settings.web.max_points))
        return served["bundle"], served["data"]

    manifests = ManifestCache(registrar)
    root = assets_dir("openflame.node", settings.web.assets_dir)
    csp = content_security_policy(settings.web.tile_url)
    refused = {s: {"model": ErrorOut, "description": "refused"} for s in (401, 403)}

    @app.get("/", include_in_schema=False)
    def page() -> Response:
        return serve_page(root, "index.html", csp)

    @app.get("/web/{name}", include_in_schema=False)
    def asset(name: str) -> Response:
        return serve_page(root, name, csp)

    @app.get("/v1/node", tags=["node page"], response_model=NodeInfo)
    def node_info() -> NodeInfo:
        """The service as the node page shows it: names, coverage, map statistics, access, retention."""
        manifest, manifest_error = manifests.get()
        meta = current()[0].meta
        org = (manifest or {}).get("organization")
        return NodeInfo.model_validate({
            "service_id": settings.service_id,
            "name": settings.registration.name or settings.service_id,
            "organization": org,
            "endpoint_url": settings.registration.endpoint_url,
            "coverage": configured_coverage(settings),
            "map": _map_summary(meta),
            "access": {"mode": access.mode, "issuer": access.issuer, "write_scope": access.write_scope,
                       "waypoint_writes": writes},
            "privacy": manifest_policy(settings.privacy).model_dump(),
            "limits": {"max_image_bytes": settings.max_image_bytes, "max_pixels": settings.max_pixels},
            "registration": registrar.status() if registrar is not None else None,
            "manifest": manifest, "manifest_error": manifest_error,
            "tiles": {"url": settings.web.tile_url, "attribution": settings.web.tile_attribution},
            "waypoints": {"count": len(store.document().waypoints), "revision": store.document().revision,
                          "max": settings.waypoints.max_waypoints, "geojson": meta.geo_anchor is not None
                          and meta.metric_scale},
        })  # fmt: skip

    @app.get("/v1/map", tags=["node page"], responses=refused, response_model=MapInfo)
    def map_info(request: Request) -> Any:
        """Map statistics and the map images' cameras (camera-to-map, OpenCV axes)."""
        if (r := may_read(request)) is not None:
            return r
        b, data = current()
        meta = b.meta
        _, n = data.points()
        xyz = np.asarray(b.xyz).reshape(-1, 3)
        lo, hi = (xyz.min(axis=0), xyz.max(axis=0)) if len(xyz) else (np.zeros(3), np.zeros(3))
        return MapInfo.model_validate({
            **_map_summary(meta),
            "bounds": {"min": lo.round(4).tolist(), "max": hi.round(4).tolist()},
            "points": {"url": "/v1/map/points", "count": n, "total": len(xyz), "layout": POINTS_LAYOUT},
            "cameras": data.cameras(),
        })  # fmt: skip

    @app.get("/v1/map/points", tags=["node page"], responses={200: {"content": {"application/octet-stream": {}}}})
    def map_points(request: Request) -> Response:
        """The 3D points: ``count`` float32 xyz triples (little-endian), then ``count`` uint8 RGB triples."""
        if (r := may_read(request)) is not None:
            return r
        blob, n = current()[1].points()
        return Response(
            blob, media_type="application/octet-stream",
            headers={"X-OpenFLAME-Points": str(n), "Cache-Control": "private, max-age=60"},
        )  # fmt: skip


def _map_summary(meta: Any) -> dict[str, Any]:
    feats = (meta.conf or {}).get("features", {})
    retrieval = (meta.conf or {}).get("retrieval", {})
    return {
        "frame_id": meta.frame_id,
        "conf": meta.conf_name,
        "features": feats.get("name"),
        "retrieval": retrieval.get("name"),
        "masking": ((meta.conf or {}).get("masking") or {}).get("name"),
        "metric_scale": meta.metric_scale,
        "geo_anchor": meta.geo_anchor.model_dump(mode="json") if meta.geo_anchor is not None else None,
        "geo_accuracy_m": getattr(meta, "geo_accuracy_m", None),
        "version": getattr(meta, "version", None),
        "up": meta.up.model_dump(mode="json") if meta.up is not None else None,
        "source": meta.source,
        "created": meta.created,
        "created_utc": datetime.fromtimestamp(meta.created, UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "images": meta.num_images,
        "points3D": meta.num_points3D,
    }
