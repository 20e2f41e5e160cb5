"""Scans from the node's Scan page (docs/node-guide.md "The Scan page"): a phone records frames with
their WebXR poses and GPS fixes, uploads them here one frame per request, and the node builds a new
map from them in a background job (:func:`openflame.node.build.build_from_capture`), which the
page polls. The served map is never replaced: each scan's map goes to ``<scans>/<id>/map``.

Routes (every one needs a write token, as the waypoint writes do, web.py):

- ``POST /v1/scans``: a new scan; answers its id.
- ``PUT /v1/scans/{id}/frames/{index}``: one frame, the JPEG as the body and its pose and
  intrinsics as JSON in the ``X-OpenFLAME-Frame`` header. Re-sending an index replaces that frame,
  so a retry re-sends only what ``GET`` says is missing.
- ``PUT /v1/scans/{id}/gps``: the GPS fixes (JSON, replaces the previous ones).
- ``POST /v1/scans/{id}/build``: starts the build; ``GET /v1/scans/{id}`` says which frames are
  held and how the build goes.

Each scan is a folder in nerfstudio's layout: ``images/NNNNN.jpg``, ``frames/NNNNN.json`` (the
frame's entry of ``transforms.json``: ``transform_matrix`` camera-to-world with OpenGL camera
axes, as WebXR's viewer pose is, and the frame's intrinsics) and, at build time,
``transforms.json``. A frame counts once its JSON is in place; both files are written to a
temporary name and renamed, so a refused or cut-off upload leaves nothing. Caps: frames per scan
(``scan.max_frames``), bytes per frame (``scan.max_frame_bytes``, checked before reading past it)
and per scan (``scan.max_scan_bytes``), scans kept (``scan.max_scans``); past a cap the answer is
413 (a count: 409 for scans).
"""

from __future__ import annotations

import json
import logging
import os
import re
import secrets
import shutil
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from fastapi import FastAPI, Request, Response
from fastapi.responses import JSONResponse
from pydantic import ValidationError

from openflame.protocol.api import ErrorOut, validation_error
from openflame.protocol.scans import SCAN_ID_PATTERN, FrameStored, GpsStored, ScanFrame, ScanGps, ScanJob, ScanStatus
from openflame.server.asgi import error_response

from .config import NodeSettings
from .waypoints import WaypointError
from .web import read_bounded

log = logging.getLogger(__name__)

SCAN_RE = re.compile(SCAN_ID_PATTERN)
MAX_HEADER = 4096
MAX_GPS_BYTES = 1_000_000


class ScanStore:
    """The scans on disk and their build jobs (one build at a time)."""

    def __init__(self, root: Path, settings: NodeSettings, conf: str) -> None:
        self.root, self.s, self.conf = root, settings.scan, conf
        self.lock = threading.Lock()
        self.jobs: dict[str, dict[str, Any]] = {}
        self.building: str | None = None

    def path(self, sid: str) -> Path:
        if not SCAN_RE.fullmatch(sid) or not (self.root / sid / "scan.json").is_file():
            raise WaypointError(404, "not_found", f"no scan {sid[:32]!r} on this node")
        return self.root / sid

    def create(self) -> str:
        with self.lock:
            self.root.mkdir(parents=True, exist_ok=True)
            held = [p for p in self.root.iterdir() if (p / "scan.json").is_file()]
            if len(held) >= self.s.max_scans:
                raise WaypointError(409, "too_many_scans", f"this node keeps at most {self.s.max_scans} scans")
            sid = secrets.token_hex(8)
            d = self.root / sid
            (d / "images").mkdir(parents=True)
            (d / "frames").mkdir()
            _write_atomic(d / "scan.json", json.dumps({"id": sid, "created": time.time()}).encode())
            return sid

    def frames(self, d: Path) -> dict[int, int]:
        """Index -> JPEG bytes of the frames held (those whose JSON is in place)."""
        out = {}
        for p in (d / "frames").glob("*.json"):
            if p.stem.isdigit() and (img := d / "images" / f"{p.stem}.jpg").is_file():
                out[int(p.stem)] = img.stat().st_size
        return out

    def put_frame(self, sid: str, index: int, meta: ScanFrame, jpeg: bytes) -> FrameStored:
        d = self.path(sid)
        if not 0 <= index < self.s.max_frames:
            raise WaypointError(
                413, "too_many_frames", f"frame index {index} is past this node's {self.s.max_frames} frames per scan"
            )
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR) if jpeg[:3] == b"\xff\xd8\xff" else None
        if img is None:
            raise WaypointError(422, "bad_image", "the frame body is not a JPEG image")
        if img.shape[:2] != (meta.h, meta.w):
            raise WaypointError(
                422, "bad_image", f"the JPEG is {img.shape[1]}x{img.shape[0]}, the header says {meta.w}x{meta.h}"
            )
        with self.lock:
            if self.building == sid or self.jobs.get(sid, {}).get("state") == "done":
                raise WaypointError(409, "built", "this scan is being built or was built: start a new scan")
            held = self.frames(d)
            total = sum(held.values()) - held.get(index, 0) + len(jpeg)
            if total > self.s.max_scan_bytes:
                raise WaypointError(
                    413, "scan_too_large", f"the scan would hold {total} bytes, at most {self.s.max_scan_bytes}"
                )
            name = f"{index:05d}"
            entry = {"file_path": f"images/{name}.jpg", **meta.model_dump(exclude_none=True)}
            (d / "frames" / f"{name}.json").unlink(missing_ok=True)  # not counted while replaced
            _write_atomic(d / "images" / f"{name}.jpg", jpeg)
            _write_atomic(d / "frames" / f"{name}.json", json.dumps(entry).encode())
            held[index] = len(jpeg)
        return FrameStored(index=index, frames=len(held), bytes=sum(held.values()))

    def put_gps(self, sid: str, gps: ScanGps) -> int:
        d = self.path(sid)
        _write_atomic(d / "gps.json", gps.model_dump_json().encode())
        return len(gps.fixes)

    def status(self, sid: str) -> ScanStatus:
        d = self.path(sid)
        held = self.frames(d)
        gps = d / "gps.json"
        with self.lock:  # the build thread adds keys to its job: copied whole, never mid-change
            job = dict(self.jobs[sid]) if sid in self.jobs else None
        if job is None and (d / "job.json").is_file():
            job = json.loads((d / "job.json").read_text())
        return ScanStatus.model_validate({
            "id": sid, "frames": sorted(held), "bytes": sum(held.values()),
            "gps_fixes": len(json.loads(gps.read_text())["fixes"]) if gps.is_file() else 0,
            "limits": {"max_frames": self.s.max_frames, "max_frame_bytes": self.s.max_frame_bytes,
                       "max_scan_bytes": self.s.max_scan_bytes},
            "job": job or {"state": "recording"},
        })  # fmt: skip

    def start_build(self, sid: str) -> ScanJob:
        d = self.path(sid)
        with self.lock:
            if self.building is not None:
                raise WaypointError(409, "busy", f"scan {self.building} is being built: try again when it is done")
            if self.jobs.get(sid, {}).get("state") == "done":
                raise WaypointError(409, "built", "this scan was built")
            held = sorted(self.frames(d))
            if len(held) < 2:
                raise WaypointError(409, "too_few_frames", f"the scan holds {len(held)} frames: at least 2 are needed")
            self.building = sid
            job = {"state": "building", "stage": "queued", "frames": len(held), "started": time.time()}
            self.jobs[sid] = job
            answer = ScanJob.model_validate(job)  # before the thread changes it
        threading.Thread(target=self._build, args=(sid, d, held, job), name=f"scan-{sid}", daemon=True).start()
        return answer

    def _build(self, sid: str, d: Path, held: list[int], job: dict[str, Any]) -> None:
        from .build import build_from_capture

        handler = _StageHandler(job, threading.get_ident())
        logging.getLogger("openflame").addHandler(handler)
        try:
            frames = [json.loads((d / "frames" / f"{i:05d}.json").read_text()) for i in held]
            first = frames[0]
            doc = {
                "camera_model": "PINHOLE",
                **{k: first[k] for k in ("fl_x", "fl_y", "cx", "cy", "w", "h")},
                "frames": frames,
            }
            _write_atomic(d / "transforms.json", json.dumps(doc).encode())
            out, tmp = d / "map", d / "map.building"
            shutil.rmtree(tmp, ignore_errors=True)
            job["stage"] = "importing"
            build_from_capture(tmp, d, self.conf, capture_format="nerfstudio", work_dir=d / "work",
                               max_frames=self.s.max_frames)  # fmt: skip
            shutil.rmtree(out, ignore_errors=True)
            os.replace(tmp, out)
            shutil.rmtree(d / "work", ignore_errors=True)
            meta = json.loads((out / "metadata.json").read_text()) if (out / "metadata.json").is_file() else {}
            with self.lock:
                job.update(state="done", stage="done", map=str(out), images=meta.get("num_images"),
                               points3D=meta.get("num_points3D"))  # fmt: skip
        except Exception as e:  # a failed build is the job's answer, never the server's
            log.warning("scan %s: the build failed: %s", sid, e)
            with self.lock:
                job.update(state="failed", stage="failed", error=f"{type(e).__name__}: {str(e)[:500]}")
        finally:
            logging.getLogger("openflame").removeHandler(handler)
            with self.lock:
                job["finished"] = time.time()
                _write_atomic(d / "job.json", json.dumps(job).encode())
                self.building = None


class _StageHandler(logging.Handler):
    """The build thread's last log line, as the job's stage (what the page shows)."""

    def __init__(self, job: dict[str, Any], thread: int) -> None:
        super().__init__(logging.INFO)
        self.job, self.thread = job, thread

    def emit(self, record: logging.LogRecord) -> None:
        if record.thread == self.thread:
            self.job["stage"] = record.getMessage()[:200]


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def install(app: FastAPI, settings: NodeSettings) -> None:
    """Add ``/scan`` (the page) and ``/v1/scans`` (needs web.install first: its write check)."""
    may_write = getattr(app.state, "may_write", None)
    maps = getattr(app.state, "maps", None)
    if may_write is None or maps is None or not settings.scan.enabled:
        return
    bundle = maps.localizer.bundle
    root = Path(getattr(bundle, "root", bundle.path))
    scans = Path(settings.scan.dir) if settings.scan.dir else root.with_name(root.name + ".scans")
    conf = settings.scan.conf or getattr(bundle.meta, "conf_name", None) or "sift"
    store = ScanStore(scans, settings, conf)
    app.state.scans = store
    refused = {s: {"model": ErrorOut, "description": "refused"} for s in (401, 403, 404, 409, 413, 422)}

    def err(e: WaypointError) -> JSONResponse:
        return error_response(e.status, ErrorOut(error=e.code, message=e.message))

    if settings.web.enabled:
        from openflame.server.webpages import assets_dir, content_security_policy, serve_page

        page_root = assets_dir("openflame.node", settings.web.assets_dir)
        csp = content_security_policy(settings.web.tile_url)

        @app.get("/scan", include_in_schema=False)
        def scan_page() -> Any:
            return serve_page(page_root, "scan.html", csp)

    keys = {"response_model_exclude_unset": True}  # a job's keys are its state's (protocol/scans.py)

    @app.post("/v1/scans", tags=["scans"], status_code=201, responses=refused, response_model=ScanStatus, **keys)
    def create_scan(request: Request) -> Any:
        """A new scan (a write token); answers its id and the caps."""
        if (r := may_write(request)) is not None:
            return r
        try:
            sid = store.create()
        except WaypointError as e:
            return err(e)
        return store.status(sid)

    @app.get("/v1/scans/{scan_id}", tags=["scans"], responses=refused, response_model=ScanStatus, **keys)
    def scan_status(scan_id: str, request: Request, response: Response) -> Any:
        """The frames held and the build job's state (``recording``, ``building``, ``done``, ``failed``)."""
        if (r := may_write(request)) is not None:
            return r
        try:
            answer = store.status(scan_id)
        except WaypointError as e:
            return err(e)
        response.headers["Cache-Control"] = "no-store"
        return answer

    @app.put("/v1/scans/{scan_id}/frames/{index}", tags=["scans"], responses=refused, response_model=FrameStored)
    async def put_frame(scan_id: str, index: int, request: Request) -> Any:
        """One frame: the JPEG as the body, its pose and intrinsics in ``X-OpenFLAME-Frame``."""
        if (r := may_write(request)) is not None:
            return r
        try:
            store.path(scan_id)
            if index < 0 or index >= settings.scan.max_frames:
                raise WaypointError(413, "too_many_frames", f"frame index {index} is past this node's "
                                    f"{settings.scan.max_frames} frames per scan")  # fmt: skip
            header = request.headers.get("x-openflame-frame", "")
            if not header or len(header) > MAX_HEADER:
                raise WaypointError(
                    422, "bad_frame", f"the X-OpenFLAME-Frame header (JSON, at most {MAX_HEADER} bytes) is needed"
                )
            try:
                meta = ScanFrame.model_validate_json(header)
            except ValidationError as e:
                return error_response(422, validation_error(list(e.errors())))
            jpeg = await read_bounded(request, settings.scan.max_frame_bytes)
            return store.put_frame(scan_id, index, meta, jpeg)
        except WaypointError as e:
            return err(e)

    @app.put("/v1/scans/{scan_id}/gps", tags=["scans"], responses=refused, response_model=GpsStored)
    async def put_gps(scan_id: str, request: Request) -> Any:
        """The scan's GPS fixes (``{"fixes": [{t, lat, lon, accuracy_m, alt?}]}``), kept with the scan."""
        if (r := may_write(request)) is not None:
            return r
        try:
            store.path(scan_id)
            raw = await read_bounded(request, MAX_GPS_BYTES)
            try:
                gps = ScanGps.model_validate_json(raw)
            except ValidationError as e:
                return error_response(422, validation_error(list(e.errors())))
            return GpsStored(gps_fixes=store.put_gps(scan_id, gps))
        except WaypointError as e:
            return err(e)

    @app.post(
        "/v1/scans/{scan_id}/build", tags=["scans"], status_code=202, responses=refused, response_model=ScanJob, **keys
    )
    def build_scan(scan_id: str, request: Request) -> Any:
        """Build a map from the scan's frames in the background; poll ``GET /v1/scans/{id}``."""
        if (r := may_write(request)) is not None:
            return r
        try:
            return store.start_build(scan_id)
        except WaypointError as e:
            return err(e)
