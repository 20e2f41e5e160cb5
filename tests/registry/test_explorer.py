"""The explorer's routes without a browser (the page itself: tests/web/test_pages.py): the page
and its assets from the built folder with a same-origin CSP, a clear 503 when the pages are not
built, no path outside the folder, the services list's bbox checked, and the whole explorer off
with `explorer = false`."""

from __future__ import annotations

from pathlib import Path

from fastapi.testclient import TestClient

from openflame.registry.api import create_app
from openflame.registry.db import migrate
from openflame.registry.settings import RegistrySettings
from openflame.registry.store import RegistryStore


def make_client(tmp_path: Path, **kw) -> TestClient:
    s = RegistrySettings(data_dir=tmp_path / "r", apex="vps.test.openflame.example", publisher="none", **kw)
    st = RegistryStore(s)
    migrate(st.engine)
    return TestClient(create_app(s, st), raise_server_exceptions=False)


def built(tmp_path: Path) -> Path:
    web = tmp_path / "web"
    (web / "registry").mkdir(parents=True)
    (web / "registry" / "index.html").write_text("<!doctype html><title>x</title>")
    (web / "registry" / "explorer.js").write_text("export {};")
    (tmp_path / "secret.txt").write_text("no")
    return web


def test_page_assets_and_csp(tmp_path: Path):
    with make_client(tmp_path, explorer_assets_dir=built(tmp_path)) as c:
        r = c.get("/")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        csp = r.headers["content-security-policy"]
        assert "default-src 'self'" in csp and "connect-src 'self'" in csp
        js = c.get("/explorer/explorer.js")
        assert js.status_code == 200 and js.headers["content-type"].startswith("text/javascript")
        for bad in ("/explorer/..%2Fsecret.txt", "/explorer/.hidden", "/explorer/nothing.js"):
            r = c.get(bad)
            assert r.status_code == 404 and r.json()["error"] == "not_found", bad
        assert c.get("/v1/explorer/config").json() == {"tiles": {"url": None, "attribution": ""}}
        ok = c.get("/v1/explorer/services")
        assert ok.status_code == 200 and ok.json()["services"] == [] and ok.json()["truncated"] is False
        for bbox in ("1,2,3", "a,b,c,d", "10,0,-10,1", "0,0,200,1"):
            r = c.get("/v1/explorer/services", params={"bbox": bbox})
            assert r.status_code == 422 and r.json()["error"] == "invalid", bbox
        assert c.get("/v1/explorer/services", params={"bbox": "-80,40,-79,41"}).status_code == 200


def test_unbuilt_pages_answer_503_with_the_command(tmp_path: Path):
    with make_client(tmp_path, explorer_assets_dir=tmp_path / "missing") as c:
        r = c.get("/")
        assert r.status_code == 503 and r.json()["error"] == "unavailable"
        assert "npm run build" in r.json()["message"]


def test_the_page_is_the_package_data_unless_a_setting_or_the_variable_names_a_build(tmp_path: Path, monkeypatch):
    """No setting: the explorer comes from openflame.registry's pages/ (importlib.resources; the
    build writes it there, the image installs it there); $OPENFLAME_WEB_DIR and then the setting
    name a folder with registry/ inside instead."""
    from importlib.resources import files

    from openflame.server.webpages import BUILD_COMMAND, assets_dir

    monkeypatch.delenv("OPENFLAME_WEB_DIR", raising=False)
    own = Path(str(files("openflame.registry") / "pages"))
    assert assets_dir("openflame.registry") == own
    assert assets_dir("openflame.node") == Path(str(files("openflame.node") / "pages"))
    monkeypatch.setenv("OPENFLAME_WEB_DIR", str(tmp_path / "env"))
    assert assets_dir("openflame.registry") == tmp_path / "env" / "registry"
    web = built(tmp_path)
    assert assets_dir("openflame.registry", web) == web / "registry"
    with make_client(tmp_path, explorer_assets_dir=web) as c:
        assert c.get("/").text == "<!doctype html><title>x</title>"
    with make_client(tmp_path / "b") as c:  # the variable's folder is missing: the 503 names the build
        r = c.get("/")
        assert r.status_code == 503 and BUILD_COMMAND in r.json()["message"] and "env/registry" in r.json()["message"]
    monkeypatch.delenv("OPENFLAME_WEB_DIR")
    if (own / "index.html").is_file():  # built (make setup, the page tests): served from the package
        with make_client(tmp_path / "c") as c:
            r = c.get("/")
            assert r.status_code == 200 and r.content == (own / "index.html").read_bytes()


def test_explorer_off(tmp_path: Path):
    with make_client(tmp_path, explorer=False, explorer_assets_dir=built(tmp_path)) as c:
        for path in ("/", "/explorer/explorer.js", "/v1/explorer/services", "/v1/explorer/config"):
            r = c.get(path)
            assert r.status_code == 404 and r.json()["error"] == "not_found", path


def test_each_service_comes_with_its_verified_domain_and_names_refuse_invisible_characters(client, store, dns_server):
    """The explorer shows the proven domain beside every name (docs/security.md): the services list says
    which one the endpoint lies under, the one its manifest names. A name with a bidi override or
    a zero-width space is refused where it is written (protocol/text.py)."""
    from openflame.testbed.onboarding import admin, enroll, make_org, prove_domain_dns, spec

    adm = admin(store)
    for bad in ("Acme\u202e", "Ac\u200bme"):
        r = client.post("/v1/admin/organizations", json={"slug": "bad", "name": bad}, headers=adm)
        assert r.status_code == 422 and "must not contain" in r.json()["message"], r.text
    h = make_org(client, adm, "org-a")
    prove_domain_dns(client, h, dns_server, "a.example.org")
    key = enroll(client, h)
    bad = {**spec("room-x", "a.example.org"), "name": "Room \u2066X"}
    r = client.put("/v1/org/services/room-x", json=bad, headers=h, params={"node_keyid": key.keyid})
    assert r.status_code == 422 and "bidirectional control U+2066" in r.json()["message"], r.text
    r = client.put("/v1/org/services/room-a", json=spec("room-a", "a.example.org"), headers=h,
                   params={"node_keyid": key.keyid})  # fmt: skip
    assert r.status_code == 200, r.text
    (svc,) = client.get("/v1/explorer/services").json()["services"]
    assert svc["organization"]["domain"] == "a.example.org" and svc["organization"]["slug"] == "org-a"
    manifest = client.get(svc["manifest_url"].replace("http://registry.test.openflame.example", "")).json()
    assert manifest["signed"]["organization"]["domain"] == svc["organization"]["domain"]
