"""Self-registration: the node registers its service with a registry, renews the lease, and
deregisters on a clean shutdown (protocol section 14, node-signed requests).

A background thread runs the loop, so localization is served whatever the registry does:

* not registered: ``register`` (with the full service spec); on a network error or a 5xx, retry
  with exponential backoff (``backoff_initial_s`` doubling up to ``backoff_max_s``, with jitter);
  a 4xx (the registry refuses the spec or the key) is logged and retried at the longest backoff.
* registered: ``renew`` after ``renew_fraction`` of the lease the registry reported; a 404 (the
  registry forgot the service) means register again. When renewals fail until the lease has
  lapsed by the node's clock, the node registers afresh once the registry is back.
* ``stop()``: ``deregister`` (one try, short timeout), so the service leaves DNS at once.
"""

from __future__ import annotations

import logging
import random
import threading
import time
from typing import Any

import httpx
from pydantic import ValidationError

from openflame.protocol.api import NodeRequestOut, ServiceOut
from openflame.protocol.keys import SigningKey
from openflame.protocol.manifest import AccessPolicy, PrivacyPolicy
from openflame.protocol.registration import ServiceSpec, sign_node_request

from .config import NodeSettings, configured_coverage

log = logging.getLogger(__name__)


def service_spec(settings: NodeSettings, map_meta: Any, privacy: PrivacyPolicy, methods: list[str]) -> ServiceSpec:
    """The spec this node publishes: configured fields plus what the node knows (map, limits, policies)."""
    r = settings.registration
    if not settings.service_id:
        raise ValueError("registration needs service_id")
    coverage = configured_coverage(settings)
    a = settings.access
    caps = {
        "apis": ["openflame-localize/1"],
        "image_formats": ["image/jpeg", "image/png"],
        "max_image_bytes": settings.max_image_bytes,
        "max_pixels": settings.max_pixels,
        "confidence_methods": methods,
        **r.capabilities,
    }
    mp: dict[str, Any] = {"frame_id": map_meta.frame_id, "metric_scale": map_meta.metric_scale}
    if map_meta.geo_anchor is not None:
        mp["geo_anchor"] = map_meta.geo_anchor.model_dump(mode="json")
    if map_meta.up is not None:
        mp["up"] = map_meta.up.model_dump(mode="json")
    return ServiceSpec.model_validate(
        {
            "service_id": settings.service_id,
            "name": r.name or settings.service_id,
            "endpoint_url": r.endpoint_url,
            "coverage": coverage,
            "map": mp,
            "capabilities": caps,
            "access": AccessPolicy(mode=a.mode, token_issuer=a.issuer if a.mode == "token" else None).model_dump(
                exclude_none=True
            ),
            "privacy": privacy.model_dump(),
        }
    )


class Registrar:
    def __init__(self, settings: NodeSettings, spec: ServiceSpec, key: SigningKey | None = None) -> None:
        r = settings.registration
        if not r.registry_url:
            raise ValueError("registration.registry_url is not set")
        self.r = r
        self.spec = spec
        self.key = key or SigningKey.load(r.key_file)
        self.url = r.registry_url.rstrip("/") + "/v1/nodes/requests"
        self._stop = threading.Event()
        self._wake = threading.Event()  # set by stop() and update_spec(): the loop acts now
        self._spec_gen = self._published_gen = 0  # a spec newer than the one registered is registered next
        self._thread: threading.Thread | None = None
        self._client = httpx.Client(timeout=r.timeout_s)
        self.registered = False
        self.lease_expires_at = 0.0
        self.last_error: str | None = None
        self.service: ServiceOut | None = None  # what the registry last answered for this service
        self.counts = {"register": 0, "renew": 0, "deregister": 0, "errors": 0, "updates": 0}

    def status(self) -> dict[str, Any]:
        return {
            "registry": self.r.registry_url,
            "registered": self.registered,
            "lease_expires_at": self.lease_expires_at or None,
            "last_error": self.last_error,
            **self.counts,
        }

    def _send(self, action: str) -> httpx.Response:
        doc = sign_node_request(
            self.key, action, self.r.apex, self.spec.service_id, self.spec if action == "register" else None
        )
        return self._client.post(self.url, content=doc, headers={"Content-Type": "application/json"})

    def _lease_from(self, resp: httpx.Response) -> float:
        """The lease end the registry granted (its NodeRequestOut answer); the requested lease
        from now when the answer does not parse or names none."""
        try:
            service = NodeRequestOut.model_validate_json(resp.content).service
        except ValidationError:
            service = None
        if service is None:
            log.warning("registration: the registry's answer names no lease; assuming %.0f s", self.r.lease_s)
            return time.time() + self.r.lease_s
        self.service = service  # the node page shows its manifest (web.py)
        return float(service.lease_expires_at)

    def step(self) -> float:
        """One action of the loop; returns the seconds to wait before the next."""
        now = time.time()
        gen = self._spec_gen
        fresh = self.registered and now < self.lease_expires_at and gen == self._published_gen
        action = "renew" if fresh else "register"
        try:
            resp = self._send(action)
        except httpx.HTTPError as e:
            return self._failed(f"{action}: registry unreachable ({type(e).__name__}: {e})", transient=True)
        if resp.status_code == 200:
            if action == "register":
                self._published_gen = gen
            self.counts[action] += 1
            self.registered, self.last_error, self._backoff = True, None, self.r.backoff_initial_s
            self.lease_expires_at = self._lease_from(resp)
            wait = max(0.5, (self.lease_expires_at - time.time()) * self.r.renew_fraction)
            log.info("registration: %s ok, lease until %.0f, renewing in %.1f s", action, self.lease_expires_at, wait)
            return wait
        detail = resp.text[:300]
        if action == "renew" and resp.status_code == 404:
            self.registered = False  # the registry no longer knows the service: register again now
            self.last_error = f"renew: 404 {detail}"
            return 0.0
        return self._failed(f"{action}: HTTP {resp.status_code} {detail}", transient=resp.status_code >= 500)

    def _failed(self, msg: str, transient: bool) -> float:
        self.counts["errors"] += 1
        self.last_error = msg
        if time.time() >= self.lease_expires_at:
            self.registered = False
        b = getattr(self, "_backoff", self.r.backoff_initial_s)
        wait = b if transient else self.r.backoff_max_s
        self._backoff = min(b * 2, self.r.backoff_max_s)
        log.warning("registration: %s; retrying in %.1f s", msg, wait)
        return wait * random.uniform(0.8, 1.2)

    def update_spec(self, spec: ServiceSpec) -> None:
        """Publish a changed spec (a new map version in service, a new geo anchor): the loop
        registers again at once, so the registry issues the next manifest version."""
        self.spec = spec
        self._spec_gen += 1
        self.counts["updates"] += 1
        self._wake.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                wait = self.step()
            except Exception as e:  # never let the loop die: the node keeps serving and keeps trying
                log.exception("registration step failed")
                wait = self._failed(f"internal error: {e}", transient=True)
            self._wake.wait(wait)
            self._wake.clear()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="openflame-registrar", daemon=True)
        self._thread.start()

    def stop(self, deregister: bool = True) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=self.r.timeout_s + 5)
        if deregister and self.registered:
            try:
                resp = self._send("deregister")
                if resp.status_code == 200:
                    self.counts["deregister"] += 1
                    log.info("registration: deregistered %s", self.spec.service_id)
                else:
                    log.warning("registration: deregister got HTTP %s %s", resp.status_code, resp.text[:200])
            except httpx.HTTPError as e:
                log.warning("registration: deregister failed (%s); the lease will lapse", e)
            self.registered = False
        self._client.close()
