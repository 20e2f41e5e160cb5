"""Fan-out: one camera frame to several services at once (docs/protocol.md §11).

``POST <endpoint>/v1/localize`` as ``multipart/form-data`` with the ``image`` part and the
``request`` JSON (a :class:`~openflame.protocol.localization.LocalizationRequest`). The request
carries the intrinsics, the frame's timestamp and an id; the GPS fix only when the caller asks
(``share_gps``): the VIO pose never leaves the device. Requests run concurrently under a cap;
each has its own deadline, so a slow or dead service never delays the answer beyond
``timeout_s``. A node that answers 503 or 429 with ``Retry-After`` (a busy node's admission
control, a rate limit) is not sent to again until that time has passed (:class:`Backoff`).
"""

from __future__ import annotations

import asyncio
import email.utils
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import httpx
import numpy as np
from pydantic import ValidationError

from openflame.protocol.localization import GpsFix, Intrinsics, LocalizationRequest, LocalizationResponse
from openflame.protocol.pose import CameraAxes


@dataclass(frozen=True)
class Frame:
    image: bytes
    intrinsics: Intrinsics | None  # None: a photo without EXIF (the node estimates the focal length)
    vio_pose: np.ndarray  # 4x4 camera-to-VIO, OpenCV camera axes
    timestamp: float
    content_type: str = "image/jpeg"
    gps: GpsFix | None = None


@dataclass(frozen=True)
class Target:
    service_id: str
    endpoint: str  # the manifest's endpoint.url
    token: str | None = None  # bearer token for access mode "token"


@dataclass(frozen=True)
class Reply:
    service_id: str
    response: LocalizationResponse | None
    error: str | None
    elapsed_ms: float
    retry_after_s: float | None = None  # the node asked to wait this long (503 / 429 with Retry-After)

    @property
    def ok(self) -> bool:
        return self.response is not None and self.response.status == "ok"


#: The longest wait a Retry-After is honoured for (a node asking for more is retried after this).
MAX_RETRY_AFTER_S = 300.0


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """Seconds to wait from a ``Retry-After`` header (RFC 9110 10.2.3: delay-seconds or an
    HTTP-date), at most :data:`MAX_RETRY_AFTER_S`; None when absent or unreadable."""
    if not value:
        return None
    v = value.strip()
    if v.isdigit():
        return min(float(v), MAX_RETRY_AFTER_S)
    try:
        when = email.utils.parsedate_to_datetime(v)
    except (TypeError, ValueError, IndexError):
        return None
    if when.tzinfo is None:
        return None
    wait = when.timestamp() - (time.time() if now is None else now)
    return None if math.isnan(wait) else min(max(wait, 0.0), MAX_RETRY_AFTER_S)


class Backoff:
    """Services that asked to wait: by service id, the monotonic time before which no frame is
    sent to them (the fan-out answers such a target at once, with no request)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self._until: dict[str, float] = {}

    def remaining(self, service_id: str) -> float:
        left = self._until.get(service_id, 0.0) - self.clock()
        if left <= 0:
            self._until.pop(service_id, None)
            return 0.0
        return left

    def record(self, service_id: str, seconds: float) -> None:
        self._until[service_id] = max(self._until.get(service_id, 0.0), self.clock() + seconds)


def build_request(
    frame: Frame, request_id: str, camera_axes: CameraAxes = "opencv", *, share_gps: bool = False
) -> LocalizationRequest:
    return LocalizationRequest(
        intrinsics=frame.intrinsics,
        gps=frame.gps.horizontal() if share_gps and frame.gps is not None else None,
        timestamp=frame.timestamp,
        request_id=request_id,
        camera_axes=camera_axes,
    )


async def _one(
    http: httpx.AsyncClient,
    frame: Frame,
    t: Target,
    sem: asyncio.Semaphore,
    timeout_s: float,
    share_gps: bool,
    backoff: Backoff | None,
) -> Reply:
    t0 = time.perf_counter()
    wait = backoff.remaining(t.service_id) if backoff is not None else 0.0
    if wait > 0:
        return Reply(t.service_id, None, f"not sent: the node asked to retry later ({wait:.1f} s more)", 0.0, wait)
    req = build_request(frame, f"{t.service_id}-{frame.timestamp:.6f}", share_gps=share_gps)
    url = t.endpoint.rstrip("/") + "/v1/localize"
    headers = {"Authorization": f"Bearer {t.token}"} if t.token else {}

    async def go() -> Reply:
        async with sem:
            r = await http.post(
                url,
                files={"image": ("frame", frame.image, frame.content_type)},
                data={"request": req.model_dump_json(exclude_none=True)},
                headers=headers,
                timeout=timeout_s,
            )
        ms = (time.perf_counter() - t0) * 1e3
        if r.status_code in (429, 503):
            after = parse_retry_after(r.headers.get("retry-after"))
            if after is not None and backoff is not None:
                backoff.record(t.service_id, after)
            return Reply(t.service_id, None, f"HTTP {r.status_code}: {r.text[:200]}", ms, after)
        if r.status_code not in (200, 401):
            return Reply(t.service_id, None, f"HTTP {r.status_code}: {r.text[:200]}", ms)
        try:
            resp = LocalizationResponse.model_validate_json(r.content)
        except ValidationError as e:
            return Reply(t.service_id, None, f"invalid answer: {e.errors()[0]['msg']}", ms)
        if resp.service_id is not None and resp.service_id != t.service_id:
            return Reply(t.service_id, None, f"answer names service {resp.service_id!r}", ms)
        return Reply(t.service_id, resp, None, ms)

    try:
        # The deadline covers the wait for the cap too, so the whole fan-out ends by timeout_s.
        return await asyncio.wait_for(go(), timeout_s)
    except (TimeoutError, httpx.TimeoutException):
        return Reply(t.service_id, None, f"timeout after {timeout_s:.2f} s", (time.perf_counter() - t0) * 1e3)
    except httpx.HTTPError as e:
        return Reply(t.service_id, None, f"{type(e).__name__}: {e}", (time.perf_counter() - t0) * 1e3)


async def fan_out(
    http: httpx.AsyncClient,
    frame: Frame,
    targets: list[Target],
    *,
    timeout_s: float = 1.0,
    concurrency: int = 4,
    share_gps: bool = False,
    backoff: Backoff | None = None,
) -> list[Reply]:
    """Send ``frame`` to every target; one :class:`Reply` per target, in the targets' order.
    ``share_gps``: include the frame's GPS fix in the request (the node may then answer
    ``out_of_coverage`` early); off by default. ``backoff``: where a 503 / 429's ``Retry-After``
    is kept; a target still waiting gets a Reply with ``retry_after_s`` and no request."""
    if concurrency < 1:
        raise ValueError("concurrency must be >= 1")
    sem = asyncio.Semaphore(concurrency)
    return list(await asyncio.gather(*(_one(http, frame, t, sem, timeout_s, share_gps, backoff) for t in targets)))
