"""Self-registration with real processes: ``openflame registry serve`` on a loopback port (SQLite,
the default 'json' publisher) and ``openflame node serve`` configured to register itself.

The node appears in the registry's published set (published.json, GET /v1/discover); the
registry going away leaves the node serving; a restarted registry gets the node back (a fresh
'register' after the lease lapsed by the node's clock); a stopped node is removed.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import httpx
import pytest

from openflame.common.processes import free_port
from openflame.protocol.keys import SigningKey
from openflame.testbed.onboarding import bearer, spec
from openflame.testbed.peers import TxtDnsServer
from openflame.testbed.processes import RegistryProcess

from .conftest import SACRE, need
from .helpers import NodeProcess, good_request, wait_for

LAT, LON = 40.4433, -79.9436
LEASE = 10


@pytest.fixture
def dns_server():
    s = TxtDnsServer()
    yield s
    s.close()


def published(reg: RegistryProcess) -> list[str]:
    p = Path(reg.env["OPENFLAME_REGISTRY_DATA_DIR"]) / "published.json"
    return [s["service_id"] for s in json.loads(p.read_text())["services"]] if p.exists() else []


def discovered(reg: RegistryProcess) -> list[str]:
    r = httpx.get(f"{reg.url}/v1/discover", params={"lat": LAT, "lon": LON, "radius": 30}, timeout=5)
    return [s["service_id"] for s in r.json()["services"]]


def localize(url: str) -> str:
    data = need(SACRE / "mapping" / "17295357_9106075285.jpg").read_bytes()
    r = httpx.post(
        url + "/v1/localize",
        files={"image": ("q.jpg", data, "image/jpeg"), "request": (None, json.dumps(good_request(data)))},
        timeout=120,
    )
    return r.json()["status"]


def test_node_registers_renews_survives_registry_outage_and_deregisters(sacre_map, tmp_path, dns_server):
    reg = RegistryProcess(tmp_path / "reg", None, dns_server.address)
    reg.env |= {"OPENFLAME_REGISTRY_LEASE_SECONDS": str(LEASE), "OPENFLAME_REGISTRY_SWEEP_SECONDS": "0.5"}
    reg.cli("init")
    org = reg.cli("org", "create", "cmu", "Carnegie Mellon")
    h = bearer(org["token"])
    reg.start()
    node = None
    try:
        with httpx.Client(base_url=reg.url, timeout=10) as c:
            ch = c.post("/v1/org/domains", json={"name": "cmu.edu", "method": "dns-01"}, headers=h).json()
            dns_server.records[ch["challenge"]["name"]] = [ch["challenge"]["value"]]
            assert c.post("/v1/org/domains/cmu.edu/verify", headers=h).json()["status"] == "verified"
            key = SigningKey.generate()
            r = c.post("/v1/org/node-keys", json={"public_hex": key.public_key.public_hex, "label": "lab"}, headers=h)
            assert r.status_code == 201, r.text
        key.save(tmp_path / "node.pem")
        port = free_port()
        cfg = {
            "node": {
                "map": str(sacre_map),
                "service_id": "lab",
                "port": port,
                "estimate_focal_length": True,
                "registration": {
                    "registry_url": reg.url,
                    "apex": reg.env["OPENFLAME_REGISTRY_APEX"],
                    "key_file": str(tmp_path / "node.pem"),
                    "name": "CMU lab",
                    "endpoint_url": "https://vps.cmu.edu/",
                    "coverage": spec("lab", "cmu.edu", lat=LAT, lon=LON)["coverage"],
                    "building": {"id": "cmu-ghc", "name": "Gates Hall"},
                    "levels": ["Ground:0:280:283.5"],
                    "renew_fraction": 0.3,
                    "backoff_initial_s": 0.2,
                    "backoff_max_s": 1.0,
                    "timeout_s": 2.0,
                },
            }
        }
        (tmp_path / "node.json").write_text(json.dumps(cfg))
        node = NodeProcess(tmp_path / "node.json", port)
        wait_for(lambda: node.health()["registration"]["registered"], 60, "the node to register")
        wait_for(lambda: "lab" in published(reg), 15, "lab in published.json")
        assert discovered(reg) == ["lab"]
        manifest = httpx.get(f"{reg.url}/v1/manifests/lab").json()["signed"]
        assert manifest["node_key"]["keyval"]["public"] == key.public_key.public_hex
        assert manifest["map"]["frame_id"] == "sacre" and manifest["privacy"]["stores_images"] is False
        assert manifest["capabilities"]["confidence_methods"]
        # The settings' building and levels are in the manifest's coverage.
        assert manifest["coverage"]["building"] == {"id": "cmu-ghc", "name": "Gates Hall"}
        assert manifest["coverage"]["levels"] == [
            {"name": "Ground", "ordinal": 0, "altitude": {"min_m": 280.0, "max_m": 283.5, "datum": "wgs84-ellipsoid"}}
        ]
        # Renewals keep it live past the first lease.
        wait_for(lambda: node.health()["registration"]["renew"] >= 2, 3 * LEASE, "two renewals")
        assert "lab" in published(reg)

        # Registry down: the node keeps serving localization and keeps retrying.
        reg.stop()
        assert localize(node.url) == "ok"
        wait_for(lambda: node.health()["registration"]["last_error"], 20, "the node to notice the outage")
        time.sleep(LEASE + 1)  # the lease lapses while the registry is away
        assert localize(node.url) == "ok"
        registers_before = node.health()["registration"]["register"]

        # Registry back: the node registers again and is published again.
        reg.start()
        wait_for(lambda: node.health()["registration"]["register"] > registers_before, 30, "re-registration")
        wait_for(lambda: "lab" in published(reg) and discovered(reg) == ["lab"], 15, "lab published again")
        st = node.health()["registration"]
        assert st["registered"] and st["last_error"] is None

        # Clean shutdown deregisters: the service leaves the published set at once.
        # uvicorn re-raises SIGTERM after its clean shutdown (lifespan done), hence -SIGTERM.
        assert node.stop() in (0, -signal.SIGTERM)
        wait_for(lambda: "lab" not in published(reg), 10, "lab removed from published.json")
        assert discovered(reg) == []
    finally:
        if node is not None:
            node.stop()
        reg.stop()


def test_registration_settings_are_checked():
    from openflame.node.config import NodeSettings

    with pytest.raises(ValueError, match="apex, key_file, endpoint_url"):
        NodeSettings(registration={"registry_url": "http://127.0.0.1:1"})


def test_building_and_levels_settings(tmp_path, monkeypatch):
    """registration.building and registration.levels: the same forms as the org
    command's flags, from a file or the environment, put in the coverage; written wrong, refused
    at start in one line."""
    from openflame.node.config import NodeSettings, configured_coverage
    from openflame.protocol.manifest import Coverage
    from openflame.server.settings import SettingsError

    cov = spec("lab", "cmu.edu")["coverage"]
    (tmp_path / "cov.json").write_text(json.dumps(cov))
    monkeypatch.setenv("OPENFLAME_NODE_REGISTRATION__COVERAGE_FILE", str(tmp_path / "cov.json"))
    monkeypatch.setenv("OPENFLAME_NODE_REGISTRATION__BUILDING", '{"id": "cmu-ghc", "osm": "way/7"}')
    monkeypatch.setenv("OPENFLAME_NODE_REGISTRATION__LEVELS", "B1:-1:276:280, Ground:0:280:283.5:wgs84-ellipsoid")
    got = configured_coverage(NodeSettings.load(None))
    assert got["building"] == {"id": "cmu-ghc", "osm": "way/7"}
    assert [(lv["name"], lv["ordinal"], lv["altitude"]["min_m"]) for lv in got["levels"]] == [
        ("B1", -1, 276.0), ("Ground", 0, 280.0)
    ]
    Coverage.model_validate(got)  # what the node registers is a valid protocol coverage
    monkeypatch.delenv("OPENFLAME_NODE_REGISTRATION__BUILDING")
    monkeypatch.delenv("OPENFLAME_NODE_REGISTRATION__LEVELS")
    # Levels from the coverage file itself: kept as they are.
    (tmp_path / "cov.json").write_text(json.dumps({**cov, **got}))
    assert configured_coverage(NodeSettings.load(None))["levels"] == got["levels"]
    for bad, says in (
        ({"levels": ["Ground:0:280"]}, "NAME:ORDINAL:MIN_M:MAX_M"),
        ({"levels": ["Ground:x:280:283"]}, "not an integer"),
        ({"building": {"name": "no id"}}, "an id"),
        ({"levels": ["Ground:0:280:283"]}, "need registration.building"),
    ):
        monkeypatch.delenv("OPENFLAME_NODE_REGISTRATION__COVERAGE_FILE", raising=False)
        with pytest.raises((ValueError, SettingsError), match=says):
            NodeSettings(registration=bad)


def _lab_settings(sacre_map, tmp_path, registry_url: str, **registration):
    """Node settings for service "lab" under cmu.edu with a fresh node key in ``tmp_path``."""
    from openflame.node.config import NodeSettings

    key = SigningKey.generate()
    key.save(tmp_path / "k.pem")
    return NodeSettings(
        map=sacre_map,
        service_id="lab",
        registration={
            "registry_url": registry_url,
            "apex": "vps.test.openflame.example",
            "key_file": str(tmp_path / "k.pem"),
            "endpoint_url": "https://vps.cmu.edu/",
            "coverage": spec("lab", "cmu.edu")["coverage"],
            **registration,
        },
    )


def test_unreachable_registry_backs_off_without_blocking(sacre_map, tmp_path):
    """No registry at all: the node starts, serves, and retries with growing waits."""
    from openflame.node.bundle import MapBundle
    from openflame.node.registration import Registrar, service_spec
    from openflame.protocol.manifest import PrivacyPolicy

    s = _lab_settings(sacre_map, tmp_path, f"http://127.0.0.1:{free_port()}", backoff_initial_s=0.5, backoff_max_s=4.0)
    r = Registrar(s, service_spec(s, MapBundle(sacre_map).meta, PrivacyPolicy(), ["inlier-logistic"]))
    waits = [r.step() for _ in range(5)]
    assert not r.registered and r.counts["errors"] == 5 and "unreachable" in r.last_error
    # Doubling with +-20 % jitter, capped.
    assert waits[0] < 0.61 and waits[1] > 0.79 and waits[4] <= 4.8 and waits[4] >= 3.2
    # /health carries the registrar's status as protocol.health's model, before and after a changed
    # spec (a re-scan, a new anchor) is handed over.
    from openflame.protocol.health import RegistrarStatus

    assert RegistrarStatus.model_validate(r.status()).updates == 0
    r.update_spec(r.spec)
    assert RegistrarStatus.model_validate(r.status()).updates == 1
    r.stop()


def test_a_gravity_aligned_map_declares_its_up_axis(sacre_map, tmp_path):
    """``up`` in the bundle's metadata reaches the service spec (and from it the manifest)."""
    from openflame.node.bundle import MapBundle
    from openflame.node.registration import service_spec
    from openflame.protocol.manifest import PrivacyPolicy

    s = _lab_settings(sacre_map, tmp_path, "http://127.0.0.1:1")
    meta = MapBundle(sacre_map).meta
    assert service_spec(s, meta, PrivacyPolicy(), ["inlier-logistic"]).map.up is None
    up_meta = type(meta).model_validate({**meta.model_dump(), "up": {"x": 0.0, "y": -1.0, "z": 0.0}})
    spec_ = service_spec(s, up_meta, PrivacyPolicy(), ["inlier-logistic"])
    assert spec_.map.up_axis() == (0.0, -1.0, 0.0)
