"""Schemathesis against the registry's and the node's OpenAPI, on real servers (uvicorn on loopback).

Each operation gets at least ``MIN_CASES`` generated requests (positive and negative data, the
examples and coverage phases on top of the fuzzing phase), counted per operation and asserted.
Checks: no 5xx, the status code is documented, the content type and the body match the documented
response, documented headers are present, invalid input is rejected.

To reach past authentication and the "not found" answers, every case draws (through Hypothesis,
so it shrinks and replays) whether to keep the generated ``Authorization`` header or to send a
real token (operator, organization read-write or read-only, another organization), and whether to
replace a generated path parameter, query or body by a value that exists in the registry: the
organization's verified and pending domains, its enrolled and spare node keys, its live services,
a live manifest's ETag, a validly signed node request, a valid service description. Undeclared
query parameters and headers are added to every case as well, so that even operations without
parameters get distinct requests (and must ignore what they do not know).

Environment: ``OPENFLAME_FUZZ_EXAMPLES`` (fuzzing-phase examples per operation, default 200),
``OPENFLAME_FUZZ_POSTGIS=0`` to skip the PostGIS run, ``OPENFLAME_FUZZ_RANDOM=1`` for a random
(not derandomized) run.
"""

from __future__ import annotations

import json
import os
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis.checks import (
    content_type_conformance,
    negative_data_rejection,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from schemathesis.config import SchemathesisConfig
from schemathesis.core.failures import Failure, FailureGroup
from schemathesis.core.parameters import ParameterLocation
from schemathesis.generation import GenerationMode

from openflame.protocol.keys import SigningKey
from openflame.protocol.registration import ServiceSpec, sign_node_request
from openflame.registry.api import create_app
from openflame.registry.db import migrate
from openflame.registry.settings import RegistrySettings
from openflame.registry.store import RegistryStore
from openflame.testbed.onboarding import admin, enroll, make_org, prove_domain_dns, spec
from openflame.testbed.peers import TxtDnsServer, WellKnownServer
from tests.e2e.conftest import ThreadedServer

MIN_CASES = 200
EXAMPLES = int(os.environ.get("OPENFLAME_FUZZ_EXAMPLES", "200"))
FUZZ_SETTINGS = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=os.environ.get("OPENFLAME_FUZZ_RANDOM") != "1",
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large],
)
# The schema-examples phase cannot be combined with ``given`` (the steering below): coverage and fuzzing run.
FUZZ_CONFIG = SchemathesisConfig.from_dict({"phases": {"examples": {"enabled": False}}})
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
    response_headers_conformance,
    negative_data_rejection,
]
# Undeclared query parameters and headers (names that cannot collide with real ones).
JUNK_QUERY = st.dictionaries(
    st.from_regex(r"\Azz_[a-z]{1,6}\Z"), st.text(st.characters(codec="ascii", exclude_categories=["Cc"]), max_size=12)
)
JUNK_HEADERS = st.dictionaries(st.from_regex(r"\AX-Zz-[A-Za-z]{1,6}\Z"), st.from_regex(r"\A[!-~]{0,16}\Z"), max_size=3)

APEX = "vps.fuzz.openflame.example"
DOMAIN, PENDING, WEB, OTHER = "fuzz.example", "pending.example", "web.example", "other.example"
LAT, LON = 40.4433, -79.9436


# ---------------------------------------------------------------- the registry under test


@dataclass
class RegistryWorld:
    """A live registry with an operator, two organizations and their domains, keys and services."""

    url: str
    settings: RegistrySettings
    tokens: dict[str, str]  # who -> token
    key: SigningKey  # enrolled by 'fuzz', bound to its services
    stranger: SigningKey  # never enrolled
    spare_keyid: str  # enrolled by 'fuzz', revoked by the fuzzer at will
    other_keyid: str  # enrolled by 'other'
    spare_token_ids: dict[str, str]  # 'admin' / 'org' -> a token the fuzzer may revoke
    session: requests.Session = field(default_factory=requests.Session)
    counts: Counter = field(default_factory=Counter)
    statuses: dict[str, Counter] = field(default_factory=dict)
    sent_node_requests: list[dict] = field(default_factory=list)

    def etag(self, service_id: str) -> str | None:
        r = self.session.get(f"{self.url}/v1/manifests/{service_id}")
        return r.headers.get("ETag") if r.status_code == 200 else None


def start_registry(tmp: Path, database_url: str | None) -> Iterator[RegistryWorld]:
    dns, web = TxtDnsServer(), WellKnownServer()
    settings = RegistrySettings(
        data_dir=tmp / "registry",
        database_url=database_url,
        apex=APEX,
        public_url="http://registry.fuzz.openflame.example",
        lease_seconds=3600,
        debounce_seconds=0.2,
        sweep_seconds=1.0,
        challenge_resolvers=[dns.address],
        challenge_http_overrides={WEB: web.url},
        # No rate limits: the fuzzer sends hundreds of requests a second from one address, and
        # 429s would starve the deep paths this test must reach (the limits have their own tests
        # in tests/registry/test_hostile.py; the 429 answer is declared on every operation).
        rate_per_address=0,
        rate_per_org=0,
    )
    store = RegistryStore(settings)
    migrate(store.engine)
    server = ThreadedServer(create_app(settings, store))
    try:
        with httpx.Client(base_url=server.url, timeout=30) as c:
            adm = admin(store)
            org = make_org(c, adm, "fuzz")
            prove_domain_dns(c, org, dns, DOMAIN)
            assert c.post("/v1/org/domains", json={"name": PENDING}, headers=org).status_code == 201
            r = c.post("/v1/org/domains", json={"name": WEB, "method": "http-01"}, headers=org)
            assert r.status_code == 201, r.text
            key, spare = enroll(c, org), enroll(c, org)
            for sid in ("fuzz-stable", "fuzz-room"):
                r = c.put(
                    f"/v1/org/services/{sid}", json=spec(sid, DOMAIN), headers=org, params={"node_keyid": key.keyid}
                )
                assert r.status_code == 200, r.text
            reader = c.post("/v1/org/tokens", json={"scopes": ["read"]}, headers=org).json()["token"]
            spare_org = c.post("/v1/org/tokens", json={"label": "spare"}, headers=org).json()["token_id"]
            spare_admin = store.create_token(None, {"admin"}, "spare operator")[1]
            other = make_org(c, adm, "other")
            prove_domain_dns(c, other, dns, OTHER)
            other_key = enroll(c, other)
            r = c.put(
                "/v1/org/services/other-room",
                json=spec("other-room", OTHER, lat=LAT + 0.001),
                headers=other,
                params={"node_keyid": other_key.keyid},
            )
            assert r.status_code == 200, r.text
        tokens = {
            "admin": adm["Authorization"][7:],
            "org": org["Authorization"][7:],
            "reader": reader,
            "other": other["Authorization"][7:],
        }
        yield RegistryWorld(
            url=server.url,
            settings=settings,
            tokens=tokens,
            key=key,
            stranger=SigningKey.generate(),
            spare_keyid=spare.keyid,
            other_keyid=other_key.keyid,
            spare_token_ids={"admin": spare_admin, "org": spare_org},
        )
    finally:
        server.close()
        store.close()
        dns.close()
        web.close()


@pytest.fixture(scope="module", params=["sqlite", "postgis"])
def registry(request, tmp_path_factory) -> Iterator[RegistryWorld]:
    url = None
    if request.param == "postgis":
        if os.environ.get("OPENFLAME_FUZZ_POSTGIS") == "0":
            pytest.skip("OPENFLAME_FUZZ_POSTGIS=0")
        from openflame.testbed.postgis import PostgisCluster

        cluster = PostgisCluster()
        request.addfinalizer(cluster.stop)
        url = cluster.new_database()
    yield from start_registry(tmp_path_factory.mktemp(f"fuzz-{request.param}"), url)


@pytest.fixture(scope="module")
def registry_schema(registry: RegistryWorld):
    return schemathesis.openapi.from_url(f"{registry.url}/openapi.json", config=FUZZ_CONFIG)


def _pick(data, label: str, options: list[Any], keep_weight: int = 1) -> Any:
    """Hypothesis draws one of ``options`` or ``None`` (keep the generated value), ``keep_weight`` : 1 each."""
    i = data.draw(st.integers(0, len(options) + keep_weight - 1), label=label)
    return options[i] if i < len(options) else None


def steer_registry(world: RegistryWorld, case, data) -> set[str]:
    """Point part of the generated cases at things that exist, so that deeper code paths run.
    Returns the locations ('header', 'path', 'query', 'body') whose generated values were replaced."""
    steered: set[str] = set()
    op = case.operation
    path, method = op.path, op.method.upper()
    params = {p.name for p in op.iter_parameters()}
    if "authorization" in params:
        preferred = ["admin"] * 3 if path.startswith("/v1/admin/") else ["org"] * 3
        who = _pick(data, "who", [*preferred, "admin", "org", "reader", "other"], keep_weight=2)
        if who is not None:
            case.headers = {**(case.headers or {}), "authorization": f"Bearer {world.tokens[who]}"}
            steered.add("header")
    path_hints: dict[str, list[str]] = {
        "slug": ["fuzz", "other", "nobody"],
        "name": [DOMAIN, PENDING, WEB, OTHER, DOMAIN.upper() + "."],
        "keyid": [world.spare_keyid, world.other_keyid],
        "token_id": [world.spare_token_ids["admin" if path.startswith("/v1/admin/") else "org"]],
        "service_id": ["fuzz-room", "fuzz-stable", "other-room"],
    }
    if method == "DELETE" and "service_id" in params:
        path_hints["service_id"] = ["fuzz-room", "other-room"]  # fuzz-stable stays live
    for name, options in path_hints.items():
        if name in (case.path_parameters or {}):
            v = _pick(data, name, options, keep_weight=len(options))
            if v is not None:
                case.path_parameters[name] = v
                steered.add("path")
    if path == "/v1/org/services/{service_id}" and method == "PUT":
        if _pick(data, "valid spec", [True], keep_weight=1):
            sid = case.path_parameters["service_id"]
            host = _pick(data, "host", [OTHER, "elsewhere.example"], keep_weight=4) or DOMAIN
            case.body = spec(sid, host)
            port = data.draw(st.one_of(st.just(""), st.from_regex(r"\A:-?[0-9a-z]{0,6}\Z")), label="port")
            case.body["endpoint_url"] = f"https://vps.{host}{port}/"
            case.query = {**(case.query or {}), "node_keyid": world.key.keyid}
            steered |= {"body", "query"}
    if path == "/v1/org/domains" and method == "POST" and _pick(data, "domain", [True], keep_weight=1):
        name = data.draw(st.from_regex(r"\A([a-z0-9]{1,8}\.){1,3}[a-z]{2,6}\.?\Z"), label="domain name")
        case.body = {"name": name, "method": data.draw(st.sampled_from(["dns-01", "http-01"]), label="method")}
        steered.add("body")
    if path == "/v1/manifests/{service_id}" and _pick(data, "etag", [True], keep_weight=2):
        etag = world.etag("fuzz-stable")
        case.path_parameters["service_id"] = "fuzz-stable"
        steered.add("path")
        if etag:
            case.headers = {**(case.headers or {}), "if-none-match": etag}
            steered.add("header")
    if path == "/v1/discover" and _pick(data, "near", [True], keep_weight=1):
        case.query = {
            "lat": LAT + data.draw(st.floats(-1e-3, 1e-3), label="dlat"),
            "lon": LON + data.draw(st.floats(-1e-3, 1e-3), label="dlon"),
            "radius": data.draw(st.floats(0, 5000), label="radius"),
        }
        steered.add("query")
    if path == "/v1/nodes/requests":
        kind = _pick(data, "node request", ["renew", "register", "deregister", "stranger", "replay"], keep_weight=3)
        if kind == "replay" and world.sent_node_requests:
            case.body = world.sent_node_requests[-1]
            steered.add("body")
        elif kind is not None and kind != "replay":
            key = world.stranger if kind == "stranger" else world.key
            action = "renew" if kind == "stranger" else kind
            sid = "fuzz-stable" if action == "renew" else "fuzz-room"
            body = ServiceSpec.model_validate(spec(sid, DOMAIN)) if action == "register" else None
            case.body = json.loads(sign_node_request(key, action, APEX, sid, body))
            world.sent_node_requests.append(case.body)
            steered.add("body")
    junk_q, junk_h = data.draw(JUNK_QUERY, label="junk query"), data.draw(JUNK_HEADERS, label="junk headers")
    if junk_q:
        case.query = {**(case.query or {}), **junk_q}
    if junk_h:
        case.headers = {**(case.headers or {}), **junk_h}
    return steered


def checks_for(case, steered: set[str]) -> list:
    """All checks, less the negative-data one where the steering replaced the component that made a
    negative case negative (the request sent is then no longer the invalid one generated)."""
    meta = case.meta
    negative = {
        loc.value for loc, info in (meta.components.items() if meta else ()) if info.mode == GenerationMode.NEGATIVE
    }
    return [c for c in CHECKS if c is not negative_data_rejection or not (negative & steered)]


def _tally(world, case, response) -> None:
    """Count the call per operation and per status (the coverage report at the end reads these)."""
    world.counts[case.operation.label] += 1
    world.statuses.setdefault(case.operation.label, Counter())[response.status_code] += 1


REGISTRY = schemathesis.pytest.from_fixture("registry_schema")


@REGISTRY.parametrize()
@REGISTRY.given(data=st.data())
@FUZZ_SETTINGS
def test_registry_openapi(case, data, registry: RegistryWorld):
    checks = checks_for(case, steer_registry(registry, case, data))
    response = case.call_and_validate(base_url=registry.url, session=registry.session, checks=checks, timeout=60)
    _tally(registry, case, response)


def test_registry_cases_per_operation(registry: RegistryWorld, registry_schema):
    """Runs after the fuzz test of the same backend: every documented operation got its cases."""
    ops = {r.ok().label for r in registry_schema.get_all_operations()}
    assert len(ops) >= 20
    short = {op: registry.counts[op] for op in ops if registry.counts[op] < MIN_CASES}
    report(f"registry[{registry.settings.db_url.split(':')[0]}]", registry.counts, registry.statuses)
    assert not short, f"operations with fewer than {MIN_CASES} cases: {short}"
    # The steering reached the deep paths: successful answers from the operations that need real state.
    ok = {op for op, c in registry.statuses.items() if any(200 <= s < 300 for s in c)}
    for op in (
        "GET /v1/org/services/{service_id}",
        "POST /v1/org/services/{service_id}/renew",
        "PUT /v1/org/services/{service_id}",
        "POST /v1/nodes/requests",
        "GET /v1/manifests/{service_id}",
        "POST /v1/org/domains",
        "POST /v1/org/domains/{name}/verify",
        "DELETE /v1/org/node-keys/{keyid}",
    ):
        assert op in ok, f"{op}: no 2xx answer among {dict(registry.statuses.get(op, {}))}"


def report(name: str, counts: Counter, statuses: dict[str, Counter], **extra: Any) -> None:
    out = Path(os.environ.get("OPENFLAME_FUZZ_REPORT", "out/fuzz"))
    out.mkdir(parents=True, exist_ok=True)
    doc = {op: {"cases": counts[op], "statuses": dict(sorted(statuses.get(op, {}).items()))} for op in sorted(counts)}
    (out / f"{name}.json").write_text(json.dumps({"time": time.time(), "operations": doc, **extra}, indent=1))
    print(f"\n{name}: " + ", ".join(f"{op} {c}" for op, c in sorted(counts.items())))


# ---------------------------------------------------------------- the node under test


@dataclass
class NodeWorld:
    url: str
    images: dict[str, bytes]  # variant -> upload bytes
    sizes: dict[str, tuple[int, int]]  # variant -> (width, height) the header says
    served: dict  # the node's own OpenAPI document, as served
    write_token: str = ""  # a token from the node's issuer with the waypoint write scope
    inside: tuple[float, float, float] = (0.0, 0.0, 0.0)  # a map point (waypoints must lie near the map)
    session: requests.Session = field(default_factory=requests.Session)
    counts: Counter = field(default_factory=Counter)
    statuses: dict[str, Counter] = field(default_factory=dict)
    localize: Counter = field(default_factory=Counter)  # answer 'status' of the 200s


def _encode(rgb, fmt: str, **kw) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, fmt, **kw)
    return buf.getvalue()


def _png_header(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width`` x ``height`` and whose data is one empty IDAT (a pixel bomb's shape)."""
    import struct
    import zlib

    def chunk(kind: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b"")


@pytest.fixture(scope="module")
def node(tmp_path_factory) -> Iterator[NodeWorld]:
    """A node serving a small posed map of the synthetic room (6 rendered views, SIFT)."""
    import numpy as np

    from openflame.node.build import build_from_kapture
    from openflame.node.config import NodeSettings
    from openflame.node.server import create_app
    from tests.node.scenes import room_views, write_kapture

    root = tmp_path_factory.mktemp("fuzz-node")
    map_views, queries = room_views(n_map=6, n_query=2, people=False)
    write_kapture(root / "kapture", map_views)
    bundle = build_from_kapture(root / "map", root / "kapture", "sift", work_dir=root / "work")
    # A mapping view localizes (a fuzz test needs 'ok' answers to check, not accuracy); a held-out view may not.
    q = map_views[0].image
    small = np.ascontiguousarray(q[::2, ::2])
    rng = np.random.default_rng(0)
    jpeg = _encode(q, "JPEG", quality=90)
    images = {
        "jpeg": jpeg,
        "held-out-jpeg": _encode(queries[0].image, "JPEG", quality=90),
        "png-small": _encode(small, "PNG"),
        "gray-png": _encode(np.ascontiguousarray(small[..., 0]), "PNG"),
        "rgba-png": _encode(np.dstack([small, np.full(small.shape[:2], 200, np.uint8)]), "PNG"),
        "one-pixel": _encode(np.zeros((1, 1, 3), np.uint8), "PNG"),
        "noise-jpeg": _encode(rng.integers(0, 255, (64, 48, 3), dtype=np.uint8), "JPEG"),
        "truncated-jpeg": jpeg[: len(jpeg) // 3],
        "gif": _encode(small, "GIF"),
        "pixel-bomb": _png_header(20_000, 20_000),
        "empty": b"",
    }
    sizes = {k: (small.shape[1], small.shape[0]) for k in ("png-small", "gray-png", "rgba-png", "gif")}
    sizes |= {k: (q.shape[1], q.shape[0]) for k in ("jpeg", "held-out-jpeg", "truncated-jpeg")}
    sizes |= {"one-pixel": (1, 1), "noise-jpeg": (48, 64), "pixel-bomb": (20_000, 20_000), "empty": (640, 480)}
    from openflame.protocol.access import issue_token

    issuer = SigningKey.generate()
    settings = NodeSettings(
        map=bundle, service_id="fuzz-node", max_image_bytes=2 * 2**20, workers_threads=2,
        access={"issuer_keys": [issuer.public_key.public_hex], "issuer": "https://id.fuzz.example"},
        waypoints={"file": str(root / "waypoints.json")},
    )  # fmt: skip
    token = issue_token(issuer, "fuzz-node", issuer="https://id.fuzz.example", scope="waypoints:write", ttl_s=7200)
    server = ThreadedServer(create_app(settings))
    try:
        served = httpx.get(server.url + "/openapi.json").json()
        lo = httpx.get(server.url + "/v1/map").json()["bounds"]["min"]
        yield NodeWorld(url=server.url, images=images, sizes=sizes, served=served, write_token=token,
                        inside=tuple(lo))  # fmt: skip
    finally:
        server.close()


def node_contract(served: dict) -> dict:
    """The node's served OpenAPI, which declares protocol section 11 (openflame.node.openapi); the
    completion is idempotent, so it is applied again here to pin the contract the test checks."""
    from openflame.node.openapi import complete_openapi

    return complete_openapi(served)


@pytest.fixture(scope="module")
def node_contract_schema(node: NodeWorld):
    return schemathesis.openapi.from_dict(node_contract(node.served), config=FUZZ_CONFIG)


def steer_node(world: NodeWorld, case, data) -> set[str]:
    """Real images (and broken ones) with intrinsics that fit them, so that the pipeline runs."""
    steered: set[str] = set()
    if case.operation.path == "/v1/localize" and isinstance(case.body, dict):
        variants = sorted(world.images)
        image = _pick(data, "image", ["jpeg", "png-small", "jpeg", "png-small", *variants], keep_weight=4)
        if image is not None:
            case.body = {**case.body, "image": world.images[image]}
            steered.add("body")
            req = case.body.get("request")
            fit = _pick(data, "fit intrinsics", [True], keep_weight=1)
            if fit:
                w, h = world.sizes[image]
                f = data.draw(st.floats(0.5, 2.0), label="focal") * max(w, h)
                body_info = case.meta.components.get(ParameterLocation.BODY) if case.meta else None
                positive = body_info is not None and body_info.mode == GenerationMode.POSITIVE
                kept = req if isinstance(req, dict) and positive else {}
                case.body["request"] = {
                    **{k: v for k, v in kept.items() if k in ("gps", "vio_prior", "timestamp", "request_id")},
                    "intrinsics": {"model": "PINHOLE", "width": w, "height": h, "params": [f, f, w / 2, h / 2]},
                    "camera_axes": data.draw(st.sampled_from(["opencv", "opengl"]), label="axes"),
                }
    if case.operation.path.startswith("/v1/waypoints") and case.operation.method.upper() != "GET":
        # Writes: often a real write token, a valid body, an existing waypoint's id.
        if _pick(data, "write token", [True, True], keep_weight=1):
            case.headers = {**(case.headers or {}), "authorization": f"Bearer {world.write_token}"}
            steered.add("header")
        if isinstance(case.body, dict) and _pick(data, "valid waypoint", [True], keep_weight=1):
            case.body = {"name": "fuzz", "tags": ["t"], "position": dict(zip("xyz", world.inside, strict=True))}
            steered.add("body")
        if "waypoint_id" in (case.path_parameters or {}):
            ids = [w["id"] for w in httpx.get(world.url + "/v1/waypoints").json()["waypoints"]]
            i = data.draw(st.integers(0, 3), label="waypoint id")  # the same draw whatever exists
            wid = ids[i % len(ids)] if ids and i < 3 else None
            if wid is not None:
                case.path_parameters = {**case.path_parameters, "waypoint_id": wid}
                steered.add("path")
    junk_q, junk_h = data.draw(JUNK_QUERY, label="junk query"), data.draw(JUNK_HEADERS, label="junk headers")
    if junk_q:
        case.query = {**(case.query or {}), **junk_q}
    if junk_h:
        case.headers = {**(case.headers or {}), **junk_h}
    return steered


NODE = schemathesis.pytest.from_fixture("node_contract_schema")


@NODE.parametrize()
@NODE.given(data=st.data())
@FUZZ_SETTINGS
def test_node_openapi(case, data, node: NodeWorld):
    checks = checks_for(case, steer_node(node, case, data))
    response = case.call_and_validate(base_url=node.url, session=node.session, checks=checks, timeout=120)
    _tally(node, case, response)
    if case.operation.path == "/v1/localize" and response.status_code == 200:
        node.localize[response.json()["status"]] += 1


def test_node_cases_per_operation(node: NodeWorld):
    """Runs after the node fuzz test: every operation got its cases, and the pipeline ran."""
    ops = {f"{m.upper()} {p}" for p, item in node.served["paths"].items() for m in item}
    waypoints = {"GET /v1/waypoints", "GET /v1/waypoints.geojson", "POST /v1/waypoints",
                 "PUT /v1/waypoints/{waypoint_id}", "DELETE /v1/waypoints/{waypoint_id}"}  # fmt: skip
    page = {"GET /v1/node", "GET /v1/map", "GET /v1/map/points"}
    maps = {"POST /v1/map/georegistration"}
    scans = {"POST /v1/scans", "GET /v1/scans/{scan_id}", "PUT /v1/scans/{scan_id}/frames/{index}",
             "PUT /v1/scans/{scan_id}/gps", "POST /v1/scans/{scan_id}/build"}  # fmt: skip
    assert ops == {"GET /health", "GET /metrics", "POST /v1/localize", *waypoints, *page, *maps, *scans}
    report("node", node.counts, node.statuses, localize_answers=dict(node.localize))
    short = {op: node.counts[op] for op in ops if node.counts[op] < MIN_CASES}
    assert not short, f"operations with fewer than {MIN_CASES} cases: {short}"
    assert node.localize["ok"] > 0, f"no pose among the answers {dict(node.localize)}"
    assert {400, 413, 422} & set(node.statuses["POST /v1/localize"])
    # The steering reached past the token check: writes were stored, moved and deleted.
    for op in ("POST /v1/waypoints", "PUT /v1/waypoints/{waypoint_id}", "DELETE /v1/waypoints/{waypoint_id}"):
        assert any(200 <= st < 300 for st in node.statuses[op]), f"{op}: no 2xx among {dict(node.statuses[op])}"


def test_node_served_openapi_conforms(node: NodeWorld):
    """Fuzz against the node's own served OpenAPI, all checks: its answers must be the documented ones."""
    schema = schemathesis.openapi.from_dict(node.served, config=FUZZ_CONFIG)
    failures, counts = {}, Counter()

    def fuzz(op) -> None:
        @settings(FUZZ_SETTINGS, max_examples=50)
        @given(case=st.one_of(op.as_strategy(generation_mode=m) for m in GenerationMode))
        def run(case) -> None:
            counts[op.label] += 1
            case.call_and_validate(base_url=node.url, session=node.session, checks=CHECKS, timeout=120)

        run()

    for result in schema.get_all_operations():
        op = result.ok()
        try:
            fuzz(op)
        except (FailureGroup, Failure) as e:  # only check failures count: anything else is a test error
            failures[op.label] = str(e)[:3000]
    assert set(counts) == {f"{m.upper()} {p}" for p, item in node.served["paths"].items() for m in item}, counts
    assert not failures, "\n\n".join(f"{k}:\n{v}" for k, v in failures.items())
