"""The compose stack end to end: images built, `docker compose up --wait`, driven from the host.

Runs under `make deploy-test` (deploy/stack-test.sh sets OPENFLAME_DEPLOY_TEST=1, and starts a
Docker daemon if none runs); skipped otherwise. The tests run in file order on one compose project
(``openflame-e2e``, its own volumes) and share its state; the module fixture tears it down
(``down -v``) whatever happens. All traffic from here goes to the ports compose publishes on
127.0.0.1 (checked: nothing is published on another address); the containers talk to each other
by service name on the compose network, as in production.

Stages timed (written to out/deploy-test/report.json with the image sizes): base images,
builds, up to healthy, the test steps, down (and up again), and the final teardown.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import signal
import subprocess
import tarfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import dns.exception
import dns.message
import dns.query
import dns.rdatatype
import httpx
import numpy as np
import pytest

from openflame.common.processes import free_port
from tests.deploy.deployfiles import ROOT
from tests.deploy.stack import IMAGES, Stack, base_images, image_info, write_settings

if not os.environ.get("OPENFLAME_DEPLOY_TEST"):
    pytest.skip("the compose stack test runs under `make deploy-test`", allow_module_level=True)

PROJECT = "openflame-e2e"
SEED = 2026
APEX = "vps.example.org"  # deploy/dns.toml.example, copied as is
ORG = ("robotics-lab", "Robotics Lab", "robotics-lab.test")
NODE_SID = "robotics-lab-lab"
# The organization proves its domain by http-01, which covers that exact host only (dns-01 would
# cover the names under it): the node's endpoint is the domain itself.
ORG_SID = "robotics-lab-annex"  # registered by the organization itself (no node behind it)
LEASE_S = 60
REPORT = ROOT / "out" / "deploy-test" / "report.json"
KEYS_DIGEST = "cat /var/lib/openflame/registry/keys/*.pem | sha256sum"  # the private signing keys


@dataclass
class State:
    stack: Stack
    ports: dict[str, int]
    orgweb: Path
    bases: dict[str, str]
    report: dict[str, Any]
    lab: Any = None
    admin: dict[str, str] = field(default_factory=dict)
    org: dict[str, str] = field(default_factory=dict)
    keys_json: bytes = b""
    node_version: int = 0
    org_manifest: bytes = b""
    versions: Any = None  # the client's version store (rollback protection) across the run

    @property
    def api(self) -> str:
        return f"http://127.0.0.1:{self.ports['registry']}"

    @property
    def node(self) -> str:
        return f"http://127.0.0.1:{self.ports['node']}"

    def timed(self, name: str, t0: float) -> float:
        dt = round(time.monotonic() - t0, 1)
        self.report["stages_s"][name] = dt
        return dt


def _coverage(room) -> dict[str, Any]:
    from openflame.testbed.federation import geo_of

    corners = [
        geo_of(np.array([x, y, 0.0]))
        for x, y in ((room.x0, room.y0), (room.x1, room.y0), (room.x1, room.y1), (room.x0, room.y1))
    ]
    ring = [[lon, lat] for lat, lon in corners] + [[corners[0][1], corners[0][0]]]
    return {"geometry": {"type": "Polygon", "coordinates": [ring]}, "altitude": {"min_m": 280.0, "max_m": 283.0}}


def _wait(pred, timeout: float, what: str, step: float = 0.5):
    t0 = time.monotonic()
    last: Any = None
    while time.monotonic() - t0 < timeout:
        try:
            last = pred()
            if last:
                return last
        except (httpx.HTTPError, OSError, dns.exception.DNSException) as e:
            last = e
        time.sleep(step)
    raise AssertionError(f"{what}: not within {timeout} s (last: {last!r})")


@pytest.fixture(scope="module")
def st(tmp_path_factory) -> Iterator[State]:
    from openflame.testbed import building as bld

    work = tmp_path_factory.mktemp("stack")
    report: dict[str, Any] = {"stages_s": {}, "images_mb": {}, "steps": {}}
    t_all = time.monotonic()
    t0 = time.monotonic()
    bases = base_images()
    report["bases"] = bases
    report["stages_s"]["base_images"] = round(time.monotonic() - t0, 1)

    ports = {"registry": free_port(), "dns": free_port(), "node": free_port()}
    building = bld.Building(SEED)
    lab = building.rooms[0]
    registration = {
        "registry_url": "http://registry:8700",
        "apex": APEX,
        "key_file": "/var/lib/openflame/node/node-key.pem",
        "endpoint_url": f"http://{ORG[2]}:8080/",
        "name": f"{ORG[1]}: lab",
        "coverage": _coverage(lab),
        # Renew every 12 s of the 60 s lease, and retry within 3 s once the registry is back.
        "renew_fraction": 0.2,
        "backoff_initial_s": 0.5,
        "backoff_max_s": 3.0,
    }
    settings = work / "settings"
    write_settings(
        settings,
        ports=ports,
        node_registration=registration,
        extra={
            "registry": {
                "OPENFLAME_REGISTRY_LEASE_SECONDS": str(LEASE_S),
                "OPENFLAME_REGISTRY_CHALLENGE_HTTP_OVERRIDES": "'" + json.dumps({ORG[2]: "http://orgweb:8000"}) + "'",
                "OPENFLAME_REGISTRY_DEBOUNCE_SECONDS": "0.2",
                "OPENFLAME_REGISTRY_SWEEP_SECONDS": "1.0",
            },
            # The demo's node settings (docs/decisions.md, "The demo's node settings").
            "node": {
                "OPENFLAME_NODE_SERVICE_ID": NODE_SID,
                "OPENFLAME_NODE_RANSAC_MAX_ERROR": "4",
                "OPENFLAME_NODE_MIN_INLIERS": "120",
            },
        },
    )
    orgweb = work / "orgweb"
    (orgweb / ".well-known" / "openflame-challenge").mkdir(parents=True)
    for p in (orgweb, orgweb / ".well-known", orgweb / ".well-known" / "openflame-challenge"):
        p.chmod(0o755)
    work.chmod(0o755)
    variables = {
        "PUBLISH_ADDRESS": "127.0.0.1",
        "DNS_ADDRESS": "127.0.0.1",
        "REGISTRY_PORT": str(ports["registry"]),
        "DNS_PORT": str(ports["dns"]),
        "NODE_PORT": str(ports["node"]),
        "NODE_MAP": "lab",
        "ORGWEB_DIR": str(orgweb),
        **bases,
    }
    (settings / "compose.env").write_text("".join(f"{k}={v}\n" for k, v in variables.items()))
    REPORT.parent.mkdir(parents=True, exist_ok=True)
    stack = Stack(PROJECT, settings, variables, log=REPORT.with_name("compose.log"))
    stack.log.write_bytes(b"")
    state = State(stack, ports, orgweb, bases, report, lab=lab)
    try:
        stack.down(volumes=True)  # what an earlier, killed run may have left
        t0 = time.monotonic()
        for svc in ("registry", "coredns", "node"):
            t1 = time.monotonic()
            stack.compose("build", svc, timeout=3600)
            report["stages_s"][f"build_{svc}"] = round(time.monotonic() - t1, 1)
        state.timed("builds", t0)
        t0 = time.monotonic()
        stack.compose("up", "-d", "--wait", "--wait-timeout", "300", "postgis", "registry", "coredns", "orgweb")
        state.timed("up_to_healthy_registry_side", t0)
        t_tests = time.monotonic()
        yield state
    finally:
        if "up_to_healthy_registry_side" in report["stages_s"]:
            # The test steps, with the node's start and the down + up they include.
            report["stages_s"]["tests"] = round(time.monotonic() - t_tests, 1)
        t0 = time.monotonic()
        try:
            stack.down(volumes=True)
        finally:
            state.timed("final_down", t0)
            left = subprocess.run(
                ["docker", "volume", "ls", "-q", "--filter", f"label=com.docker.compose.project={PROJECT}"],
                capture_output=True,
                text=True,
            ).stdout.split()
            report["volumes_left"] = left
            report["stages_s"]["total"] = round(time.monotonic() - t_all, 1)
            REPORT.write_text(json.dumps(report, indent=2))
            print("\n" + json.dumps(report))


@pytest.fixture(autouse=True)
def _annex_stays_live(st: State) -> None:
    """The annex has no node to renew its lease: the organization renews it before each step
    (a renewal keeps its manifest), so that it is live whenever a step compares its bytes."""
    if st.org_manifest:
        r = httpx.post(f"{st.api}/v1/org/services/{ORG_SID}/renew", headers=st.org, timeout=30)
        assert r.status_code == 200, r.text


# ------------------------------------------------------------------------------------------------


def test_images_run_as_non_root_carry_health_checks_and_are_small(st: State):
    users = {"registry": "openflame", "coredns": "openflame", "node": "openflame-node"}
    for svc, ref in {**IMAGES, "postgis": st.bases["POSTGIS_IMAGE"]}.items():
        info = image_info(ref)
        cfg = info["Config"]
        assert cfg.get("User") not in (None, "", "0", "root"), f"{ref} runs as root"
        if svc in users:
            assert cfg["User"] == users[svc]
        if svc != "postgis" or st.bases["POSTGIS_IMAGE"].startswith("openflame-local/"):
            assert cfg.get("Healthcheck", {}).get("Test"), f"{ref} has no HEALTHCHECK"
        st.report["images_mb"][svc] = round(info["Size"] / 1e6, 1)
    for ref in set(st.bases.values()):
        st.report["images_mb"][ref] = round(image_info(ref)["Size"] / 1e6, 1)
    # And at run time: the processes are not root.
    assert st.stack.exec("registry", "id", "-u").strip() == "10001"
    assert st.stack.exec("coredns", "id", "-u").strip() == "10001"
    assert st.stack.exec("postgis", "id", "-un").strip() == "postgres"
    # Small: no source tree, no pip, no plotting stack in the service images.
    assert st.report["images_mb"]["registry"] < 400 and st.report["images_mb"]["coredns"] < 400
    assert st.report["images_mb"]["node"] < 900


def test_coredns_image_has_the_slim_build_of_openflame_dns_build(st: State):
    from openflame.dns.coredns import build_coredns

    host = build_coredns(log=lambda m: None)
    data = st.stack.run("coredns", "sh", "-c", "sha256sum /usr/local/bin/coredns; coredns -plugins", entrypoint="")
    image_sha, plugins = data.split()[0], sorted(line.strip() for line in data.splitlines()[1:] if line.strip())
    host_plugins = subprocess.run([str(host), "-plugins"], capture_output=True, text=True, timeout=30).stdout
    assert plugins == sorted(line.strip() for line in host_plugins.splitlines() if line.strip())
    st.report["coredns_mb"] = round(int(st.stack.run("coredns", "stat", "-c", "%s", "/usr/local/bin/coredns",
                                                     entrypoint="").strip()) / 1e6, 1)  # fmt: skip
    if st.bases["GO_IMAGE"].startswith("openflame-local/"):
        # The local Go image carries this host's toolchain: the same build, byte for byte.
        assert image_sha == hashlib.sha256(host.read_bytes()).hexdigest()


def test_the_postgis_stand_in_refuses_what_it_cannot_initialise(st: State):
    """No password: nothing initialised. A data directory whose initialisation was cut off
    (PG_VERSION but no marker): refused, not served half-made."""
    image = st.bases["POSTGIS_IMAGE"]
    if not image.startswith("openflame-local/"):
        pytest.skip("the public postgis image is in use")
    vol = f"{PROJECT}_scratch"
    subprocess.run(
        ["docker", "volume", "create", "--label", f"com.docker.compose.project={PROJECT}", vol],
        check=True,
        capture_output=True,
    )
    try:
        mount = ["-v", f"{vol}:/var/lib/postgresql/data"]
        r = subprocess.run(["docker", "run", "--rm", *mount, image], capture_output=True, text=True, timeout=120)
        assert r.returncode == 1 and "POSTGRES_PASSWORD is not set" in r.stderr, r.stderr
        plant = ["sh", "-c", 'echo 15 > "$PGDATA/PG_VERSION"']
        subprocess.run(["docker", "run", "--rm", *mount, image, *plant], check=True, capture_output=True, timeout=120)
        r = subprocess.run(
            ["docker", "run", "--rm", "-e", "POSTGRES_PASSWORD=x", *mount, image],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 1 and "did not finish" in r.stderr, r.stderr
    finally:
        subprocess.run(["docker", "volume", "rm", "-f", vol], capture_output=True)


def test_ports_are_published_on_loopback_only(st: State):
    for svc in ("registry", "coredns"):
        pub = st.stack.published(svc)
        assert pub, f"{svc} publishes nothing"
        assert {ip for _, ip, _ in pub} == {"127.0.0.1"}, pub
    assert st.stack.published("postgis") == [] and st.stack.published("orgweb") == []
    assert {(p, port) for p, _, port in st.stack.published("coredns")} == {
        ("1053/udp", str(st.ports["dns"])),
        ("1053/tcp", str(st.ports["dns"])),
    }


def test_an_organization_proves_its_domain_and_enrolls_a_node_key(st: State):
    from openflame.protocol.keys import KeySet

    t0 = time.monotonic()
    init = json.loads(st.stack.exec("registry", "openflame", "registry", "init"))
    assert init["apex"] == APEX and init["database"] == "postgis:5432/openflame"
    st.admin = {"Authorization": f"Bearer {init['admin_token']}"}
    api = httpx.Client(base_url=st.api, timeout=30)
    slug, name, domain = ORG
    assert api.post("/v1/admin/organizations", json={"slug": slug, "name": name}, headers=st.admin).status_code == 201
    tok = api.post(f"/v1/admin/organizations/{slug}/tokens", json={"scopes": ["read", "write"]}, headers=st.admin)
    st.org = {"Authorization": f"Bearer {tok.json()['token']}"}
    ch = api.post("/v1/org/domains", json={"name": domain, "method": "http-01"}, headers=st.org)
    assert ch.status_code == 201, ch.text
    token = ch.json()["challenge"]["body"]
    # Not served yet: refused with a reason, nothing verified.
    r = api.post(f"/v1/org/domains/{domain}/verify", headers=st.org)
    # (in generic words: the registry's guarded fetcher never tells what the domain's server answered)
    assert 400 <= r.status_code < 500 and "was not found at" in r.text and "404" not in r.text, r.text
    (st.orgweb / ".well-known" / "openflame-challenge" / token).write_text(token)
    (st.orgweb / ".well-known" / "openflame-challenge" / token).chmod(0o644)
    r = api.post(f"/v1/org/domains/{domain}/verify", headers=st.org)
    assert r.status_code == 200 and r.json()["status"] == "verified", r.text

    # The node's key, made inside the node image into its volume; its public key enrolled.
    out = st.stack.run("node", "openflame", "manifest", "keygen", "/var/lib/openflame/node/node-key.pem")
    (key,) = KeySet.from_dict(json.loads(out)).keys.values()
    r = api.post("/v1/org/node-keys", json={"public_hex": key.key.public_hex, "label": NODE_SID}, headers=st.org)
    assert r.status_code == 201, r.text

    # A second service, registered by the organization itself (bound to a key of its own).
    from openflame.protocol.keys import SigningKey
    from openflame.protocol.registration import ServiceSpec

    annex_key = SigningKey.generate().public_key
    r = api.post("/v1/org/node-keys", json={"public_hex": annex_key.public_hex, "label": ORG_SID}, headers=st.org)
    assert r.status_code == 201, r.text

    spec = ServiceSpec.model_validate(
        {
            "service_id": ORG_SID,
            "name": f"{name}: annex",
            "endpoint_url": f"https://{domain}/annex/",
            "coverage": _coverage(st.lab),
            "map": {"frame_id": "annex-scan", "metric_scale": True},
            "capabilities": {"apis": ["openflame-localize/1"], "confidence_methods": ["inlier-logistic"]},
        }
    )
    r = api.put(
        f"/v1/org/services/{ORG_SID}",
        params={"node_keyid": annex_key.keyid},
        json=spec.model_dump(mode="json", exclude_none=True),
        headers=st.org,
    )
    assert r.status_code == 200, r.text
    st.org_manifest = _wait(lambda: _manifest(st, ORG_SID), 15, "the annex manifest")
    st.report["steps"]["onboarding_s"] = round(time.monotonic() - t0, 1)


def _manifest(st: State, sid: str) -> bytes | None:
    r = httpx.get(f"{st.api}/v1/manifests/{sid}", timeout=10)
    return r.content if r.status_code == 200 else None


def _node_health(st: State) -> dict[str, Any]:
    return httpx.get(f"{st.node}/health", timeout=10).json()


def _service(st: State, sid: str) -> dict[str, Any]:
    r = httpx.get(f"{st.api}/v1/org/services/{sid}", headers=st.org, timeout=10)
    r.raise_for_status()
    return r.json()


def test_the_node_registers_itself_from_its_container(st: State):
    from openflame.testbed import building as bld
    from openflame.testbed.federation import build_maps, maps_cache

    t0 = time.monotonic()
    maps = build_maps(bld.Building(SEED), maps_cache(SEED), "sift", SEED)
    st.report["steps"]["demo_maps_s"] = round(time.monotonic() - t0, 1)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        tar.add(maps["lab"], arcname=".")
    # Copy the bundle into the maps volume through the node image (deploy/README.md, "The node").
    st.stack.run("node", "-c", "mkdir -p /maps/lab && tar -C /maps/lab -xf - && ls /maps/lab", input=buf.getvalue(),
                 entrypoint="sh")  # fmt: skip
    t0 = time.monotonic()
    st.stack.compose("up", "-d", "--wait", "--wait-timeout", "300", "node")
    st.timed("up_to_healthy_node", t0)
    svc = _wait(lambda: (s := _service(st, NODE_SID))["live"] and s, 60, "the node's self-registration")
    assert svc["spec"]["endpoint_url"] == f"http://{ORG[2]}:8080/"
    assert svc["spec"]["map"]["frame_id"] == "lab-scan"  # from the bundle the node loaded
    reg = _node_health(st)["registration"]
    assert reg["registered"] and reg["register"] >= 1 and reg["registry"] == "http://registry:8700"
    st.node_version = svc["version"]


def test_the_node_and_the_registry_serve_the_pages_their_images_built(st: State):
    """``/`` on the compose node and registry: the page each image built into its package data
    (deploy/*/Dockerfile's pages stage), not the 503 of an unbuilt page; its script and stylesheet
    load too, from the same origin."""
    for base, script in ((st.node, "/web/page.js"), (st.api, "/explorer/explorer.js")):
        r = httpx.get(f"{base}/", timeout=10)
        assert r.status_code == 200, (base, r.status_code, r.text[:300])
        assert r.headers["content-type"].startswith("text/html"), r.headers
        assert "script-src 'self'" in r.headers["content-security-policy"]
        scripts = re.findall(r'<script type="module" src="([^"]+)"', r.text)
        styles = re.findall(r'<link rel="stylesheet" href="([^"]+)"', r.text)
        assert scripts == [script] and len(styles) == 1, (scripts, styles)
        for path, kind in ((scripts[0], "text/javascript"), (styles[0], "text/css")):
            a = httpx.get(f"{base}{path}", timeout=10)
            assert a.status_code == 200 and a.headers["content-type"].startswith(kind), (path, a.status_code)
            assert len(a.content) > 1000, (path, len(a.content))


def _dns(st: State, name: str, rdtype: str, tcp: bool = False) -> dns.message.Message:
    q = dns.message.make_query(name, rdtype)
    fn = dns.query.tcp if tcp else dns.query.udp
    return fn(q, "127.0.0.1", port=st.ports["dns"], timeout=3)


def _published(st: State, sid: str) -> dict[str, str] | None:
    """What CoreDNS says about ``sid`` at the lab's cell: PTR, then SRV and TXT; None if absent."""
    from openflame.protocol import covering, dnssd
    from openflame.testbed.federation import geo_of

    lat, lon = geo_of(np.array([*st.lab.centre, 0.0]))
    browse = dnssd.browse_name(covering.query_cells(lat, lon, 0.0).cells[0], APEX) + "."
    inst = dnssd.instance_name(sid, APEX) + "."
    ptr = _dns(st, browse, "PTR")
    if not any(rr.target.to_text() == inst for rrset in ptr.answer for rr in rrset):
        return None
    srv = next(rr for rrset in _dns(st, inst, "SRV").answer for rr in rrset)
    txt = next(rr for rrset in _dns(st, inst, "TXT").answer for rr in rrset)
    kv = dict(s.decode().split("=", 1) for s in txt.strings)
    return {"host": srv.target.to_text(), "port": str(srv.port), **kv}


def test_coredns_answers_and_the_manifest_verifies(st: State):
    from openflame.protocol.keys import KeySet
    from openflame.protocol.signing import ManifestRejected, ManifestVerifier, MemoryVersionStore

    rec = _wait(lambda: _published(st, NODE_SID), 30, "the node's service in DNS")
    assert rec["host"] == f"{ORG[2]}." and rec["port"] == "8080"
    assert rec["url"] == f"{st.api}/v1/manifests/{NODE_SID}"  # the registry's public URL: loopback
    soa = _dns(st, APEX + ".", "SOA", tcp=True)  # over TCP too
    assert any(rr.rdtype == dns.rdatatype.SOA for rr in soa.answer)

    # Pinned out of band (the operator's `registry keys show`), and served at the well-known URL.
    pinned = st.stack.exec("registry", "openflame", "registry", "keys", "show")
    st.keys_json = httpx.get(f"{st.api}/.well-known/openflame/keys.json", timeout=10).content
    assert json.loads(pinned)["keys"] == json.loads(st.keys_json)["keys"]
    st.versions = MemoryVersionStore()
    verifier = ManifestVerifier(KeySet.from_dict(json.loads(pinned)), registry=APEX, versions=st.versions)
    doc = httpx.get(rec["url"], timeout=10).content
    v = verifier.verify(doc, expected_sha256=rec["sha256"], expected_service_id=NODE_SID)
    assert v.manifest.endpoint.url == f"http://{ORG[2]}:8080/" and v.manifest.version == int(rec["ver"])
    assert v.manifest.organization.domain == ORG[2]
    # A document DNS does not vouch for is refused.
    with pytest.raises(ManifestRejected) as e:
        verifier.verify(doc.replace(b'"version"', b' "version"', 1), expected_sha256=rec["sha256"])
    assert e.value.reason == "digest_mismatch"


def _frame(T_B_C: np.ndarray) -> bytes:
    from openflame.testbed import building as bld

    img = bld.Building(SEED).render(T_B_C)
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
    assert ok
    return jpg.tobytes()


def test_a_demo_frame_localizes_through_the_node_container(st: State):
    from openflame.protocol.localization import LocalizationResponse
    from openflame.protocol.pose import RigidPose
    from openflame.testbed import building as bld

    rng = np.random.default_rng([SEED, 7])  # not the scan's views
    errs = []
    for i, T_B_C in enumerate(bld.scan_views(st.lab, 3, rng)):
        req = {
            "intrinsics": {"model": "PINHOLE", "width": bld.W, "height": bld.H,
                           "params": [bld.FOCAL, bld.FOCAL, bld.W / 2, bld.H / 2]},
            "request_id": f"frame-{i}",
        }  # fmt: skip
        r = httpx.post(
            f"{st.node}/v1/localize",
            files={"image": ("f.jpg", _frame(T_B_C), "image/jpeg"), "request": (None, json.dumps(req))},
            timeout=120,
        )
        assert r.status_code == 200, r.text
        resp = LocalizationResponse.model_validate(r.json())
        assert resp.status == "ok" and resp.service_id == NODE_SID, resp.message
        T = RigidPose.from_wire(resp.pose).matrix()
        truth = np.linalg.inv(st.lab.T_B_M) @ T_B_C
        c = (np.trace(T[:3, :3].T @ truth[:3, :3]) - 1) / 2
        errs.append((float(np.linalg.norm(T[:3, 3] - truth[:3, 3])), math.degrees(math.acos(min(1.0, c)))))
        assert resp.geopose is not None  # the demo map is geo-registered
    st.report["steps"]["localization_errors_m_deg"] = [[round(a, 4), round(b, 3)] for a, b in errs]
    assert all(e_m < 0.02 and e_deg < 0.5 for e_m, e_deg in errs), errs


def test_the_node_re_registers_after_a_registry_restart(st: State):
    t0 = time.monotonic()
    before = _node_health(st)["registration"]
    st.stack.compose("stop", "registry")
    t_stop = time.time()
    # The node keeps serving and CoreDNS keeps answering while the registry is down...
    assert _node_health(st)["status"] == "ok"
    assert _published(st, NODE_SID) is not None
    # ... and the node's renewal fails (its next one is due within 12 s).
    failed = _wait(lambda: (g := _node_health(st)["registration"])["errors"] > before["errors"] and g, 40,
                   "a failed renewal while the registry is down")  # fmt: skip
    assert "unreachable" in (failed["last_error"] or "") or "HTTP 5" in (failed["last_error"] or "")
    st.stack.compose("start", "registry")
    st.stack.wait_health("registry", timeout=120)
    after = _wait(
        lambda: (
            (g := _node_health(st)["registration"])["last_error"] is None
            and g["register"] + g["renew"] > failed["register"] + failed["renew"]
            and g
        ),
        40,
        "the node's registration after the restart",
    )
    assert after["registered"]
    svc = _service(st, NODE_SID)
    assert svc["live"] and svc["lease_expires_at"] > t_stop + LEASE_S * 0.5
    # Within its lease the node renews (same version); had the lease lapsed by its clock, it
    # would have registered afresh. Either way the registry knows it again.
    st.report["steps"]["after_restart"] = "register" if after["register"] > failed["register"] else "renew"
    assert svc["version"] >= st.node_version
    st.node_version = svc["version"]
    st.report["steps"]["registry_restart_s"] = round(time.monotonic() - t0, 1)


def test_a_postgis_crash_loses_nothing(st: State):
    t0 = time.monotonic()
    api = httpx.Client(base_url=st.api, timeout=30)
    orgs_before = api.get("/v1/admin/organizations", headers=st.admin).json()
    # A write the registry confirmed just before the crash.
    tok = api.post("/v1/org/tokens", json={"scopes": ["read"]}, headers=st.org)
    assert tok.status_code == 201, tok.text
    late = {"Authorization": f"Bearer {tok.json()['token']}"}
    pid = st.stack.inspect("postgis")["State"]["Pid"]
    restarts = st.stack.inspect("postgis")["RestartCount"]
    os.kill(pid, signal.SIGKILL)  # the postmaster, from the host: a crash, not a shutdown
    # Docker restarts it (restart: unless-stopped); PostgreSQL replays its WAL.
    _wait(lambda: st.stack.inspect("postgis")["RestartCount"] > restarts, 60, "the PostGIS restart")
    st.stack.wait_health("postgis", timeout=120)
    st.report["steps"]["postgis_back_s"] = round(time.monotonic() - t0, 1)
    # The registry reconnects by itself.
    _wait(lambda: api.get("/v1/org/services", headers=late).status_code == 200, 60, "the registry on the new server")
    assert api.get("/v1/admin/organizations", headers=st.admin).json() == orgs_before
    assert _manifest(st, ORG_SID) == st.org_manifest
    # Writes work again, and the node's renewals go through.
    assert api.post(f"/v1/org/services/{ORG_SID}/renew", headers=st.org).status_code == 200
    reg0 = _node_health(st)["registration"]
    _wait(lambda: (g := _node_health(st)["registration"])["renew"] > reg0["renew"] and g["last_error"] is None, 40,
          "a node renewal after the crash")  # fmt: skip
    assert st.stack.health("registry") == "healthy"
    st.report["steps"]["postgis_crash_s"] = round(time.monotonic() - t0, 1)


def test_down_and_up_loses_nothing(st: State):
    from openflame.protocol.keys import KeySet
    from openflame.protocol.signing import ManifestVerifier

    api = httpx.Client(base_url=st.api, timeout=30)
    # The annex's lease (renewed just now) outlives down + up.
    manifest_before = _manifest(st, ORG_SID)
    assert manifest_before == st.org_manifest
    node_before = _service(st, NODE_SID)
    domains_before = api.get("/v1/org/domains", headers=st.org).json()
    keys_before = api.get("/v1/org/node-keys", headers=st.org).json()
    signing_key = st.stack.exec("registry", "sh", "-c", KEYS_DIGEST)

    t0 = time.monotonic()
    st.stack.compose("down", "--timeout", "20")
    st.timed("down", t0)
    assert st.stack.text("ps", "-a", "-q").strip() == ""
    t0 = time.monotonic()
    st.stack.compose("up", "-d", "--wait", "--wait-timeout", "300")
    st.timed("up_again_to_healthy", t0)

    assert httpx.get(f"{st.api}/.well-known/openflame/keys.json", timeout=10).content == st.keys_json
    assert st.stack.exec("registry", "sh", "-c", KEYS_DIGEST) == signing_key
    assert _manifest(st, ORG_SID) == manifest_before  # the same bytes
    assert api.get("/v1/org/domains", headers=st.org).json() == domains_before
    assert api.get("/v1/org/node-keys", headers=st.org).json() == keys_before
    assert api.get("/v1/admin/organizations", headers=st.admin).status_code == 200  # the operator token
    # The node deregistered on `down` and registers again: its version sequence goes on (a
    # client that saw the old version accepts the new one), its key in node-data still enrolled.
    svc = _wait(lambda: (s := _service(st, NODE_SID))["live"] and s, 60, "the node's registration after up")
    assert svc["version"] > node_before["version"]
    rec = _wait(lambda: _published(st, NODE_SID), 30, "the node's service in DNS after up")
    doc = httpx.get(rec["url"], timeout=10).content
    verifier = ManifestVerifier(KeySet.from_dict(json.loads(st.keys_json)), registry=APEX, versions=st.versions)
    assert verifier.verify(doc, expected_sha256=rec["sha256"]).manifest.version == svc["version"]
    # The map in the maps volume is still there: the node answers.
    assert _node_health(st)["map"]["frame_id"] == "lab-scan"
