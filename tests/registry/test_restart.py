"""The registry as a real process: a kill -9 and a restart lose nothing (both backends);
a PostGIS restart under a running registry is survived."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import pytest

from openflame.protocol.keys import KeySet
from openflame.protocol.signing import ManifestVerifier
from openflame.testbed.onboarding import bearer, spec
from openflame.testbed.processes import RegistryProcess


@pytest.fixture
def registry_process(backend, request, tmp_path, dns_server):
    url = request.getfixturevalue("postgis").new_database() if backend == "postgis" else None
    p = RegistryProcess(tmp_path / "reg", url, dns_server.address)
    yield p
    p.stop()


def test_kill_and_restart_loses_nothing(registry_process, dns_server):
    reg = registry_process
    admin_token = reg.cli("init")["admin_token"]
    org = reg.cli("org", "create", "cmu", "Carnegie Mellon")
    h = bearer(org["token"])
    reg.start()
    with httpx.Client(base_url=reg.url, timeout=10) as c:
        ch = c.post("/v1/org/domains", json={"name": "cmu.edu"}, headers=h).json()["challenge"]
        dns_server.records[ch["name"]] = [ch["value"]]
        assert c.post("/v1/org/domains/cmu.edu/verify", headers=h).status_code == 200
        from openflame.protocol.keys import SigningKey

        key = SigningKey.generate()
        assert c.post("/v1/org/node-keys", json={"public_hex": key.public_key.public_hex}, headers=h).status_code == 201
        r = c.put("/v1/org/services/lab", json=spec("lab", "cmu.edu"), headers=h, params={"node_keyid": key.keyid})
        assert r.status_code == 200, r.text
        before_doc = c.get("/v1/manifests/lab").content
        before_keys = c.get("/.well-known/openflame/keys.json").json()
    reg.kill()
    reg.start()
    with httpx.Client(base_url=reg.url, timeout=10) as c:
        assert c.get("/v1/manifests/lab").content == before_doc
        assert c.get("/.well-known/openflame/keys.json").json() == before_keys
        assert c.get("/v1/org/services/lab", headers=h).json()["version"] == 1
        assert c.get("/v1/admin/organizations", headers=bearer(admin_token)).json()[0]["slug"] == "cmu"
        ManifestVerifier(KeySet.from_dict(before_keys)).verify(before_doc)
        # Writes work after the restart and continue the version sequence.
        assert c.post("/v1/org/services/lab/renew", headers=h).status_code == 200
        r = c.put("/v1/org/services/lab", json=spec("lab", "cmu.edu", size_m=9), headers=h)
        assert r.json()["version"] == 2
    published = json.loads((Path(reg.env["OPENFLAME_REGISTRY_DATA_DIR"]) / "published.json").read_text())
    assert [s["service_id"] for s in published["services"]] == ["lab"]


@pytest.mark.parametrize("backend", ["postgis"])
def test_postgis_restart_is_survived(registry_process, postgis, dns_server):
    reg = registry_process
    org = reg.cli("org", "create", "cmu", "Carnegie Mellon")
    h = bearer(org["token"])
    reg.start()
    with httpx.Client(base_url=reg.url, timeout=10) as c:
        assert c.post("/v1/org/domains", json={"name": "cmu.edu"}, headers=h).status_code == 201
        postgis.restart()
        # The first request after the restart may land on a dead pooled connection; pre-ping replaces it.
        r = c.get("/v1/org/domains", headers=h)
        assert r.status_code == 200 and r.json()[0]["name"] == "cmu.edu"
        assert c.post("/v1/org/domains", json={"name": "cs.cmu.edu"}, headers=h).status_code == 201
        assert len(c.get("/v1/org/domains", headers=h).json()) == 2
