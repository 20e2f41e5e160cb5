"""The explorer's answers on both backends (docs/protocol.md §19): ``GET /v1/explorer/services``
and ``/v1/explorer/config`` are openflame.protocol.explorer's models, written back unchanged by
them, with the registered services' values, and the OpenAPI document names them. (The shared
vectors: tests/protocol/test_page_body_vectors.py.)"""

from __future__ import annotations

from openflame.protocol.explorer import ExplorerConfig, ExplorerServices
from openflame.testbed.onboarding import admin, enroll, make_org, prove_domain_dns, spec


def test_the_answers_are_their_models(client, store, dns_server):
    adm = admin(store)
    h = make_org(client, adm, "org-a")
    prove_domain_dns(client, h, dns_server, "a.example.org")
    keyid = enroll(client, h).public_key.keyid
    lab = spec("lab", "a.example.org")
    lab["coverage"] = {
        "geometry": lab["coverage"]["geometry"],
        "building": {"id": "ghc", "name": "Gates Hall"},
        "levels": [{"name": "Ground", "ordinal": 0, "altitude": {"min_m": 280.0, "max_m": 283.0}}],
    }
    for sid, body in (("lab", lab), ("park", spec("park", "a.example.org"))):
        r = client.put(f"/v1/org/services/{sid}", json=body, headers=h, params={"node_keyid": keyid})
        assert r.status_code == 200, r.text
    answer = client.get("/v1/explorer/services").json()
    assert ExplorerServices.model_validate(answer).model_dump(mode="json") == answer
    assert [s["service_id"] for s in answer["services"]] == ["lab", "park"] and answer["truncated"] is False
    got = {s["service_id"]: s for s in answer["services"]}
    assert got["lab"]["building"] == {"id": "ghc", "name": "Gates Hall", "osm": None}  # as the spec stores it
    assert [lv["name"] for lv in got["lab"]["levels"]] == ["Ground"] and got["park"]["levels"] is None
    assert got["lab"]["organization"] == {"slug": "org-a", "name": got["lab"]["organization"]["name"],
                                          "domain": "a.example.org"}  # fmt: skip
    for s in answer["services"]:
        assert s["cells"] == sorted(s["cells"]) and s["cells"]
    one = client.get("/v1/explorer/services", params={"limit": 1}).json()
    assert one["truncated"] is True and [s["service_id"] for s in one["services"]] == ["lab"]
    config = client.get("/v1/explorer/config").json()
    assert ExplorerConfig.model_validate(config).model_dump(mode="json") == config
    paths = client.get("/openapi.json").json()["paths"]
    for path, name in (("/v1/explorer/services", "ExplorerServices"), ("/v1/explorer/config", "ExplorerConfig")):
        ref = paths[path]["get"]["responses"]["200"]["content"]["application/json"]["schema"]["$ref"]
        assert ref.endswith("/" + name), ref
