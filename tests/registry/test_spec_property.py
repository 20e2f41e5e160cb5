"""docs/security.md's finding 2 as a property: random service specs registered through the registry's API,
published by the DNS part, served by a real CoreDNS. Every spec the registry accepts renders into
zones CoreDNS loads (its SRV and TXT are served, its digest included), and no spec, accepted or
refused, stops another organization's change from being published."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from urllib.parse import quote

import dns.message
import dns.query
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, Phase, event, example, given, settings
from hypothesis import strategies as st

from openflame.common.processes import free_port
from openflame.dns.coredns import CoreDnsServer, CorefileOptions, build_coredns
from openflame.protocol import covering, dnssd
from openflame.protocol.registration import ServiceSpec
from openflame.registry.api import create_app
from openflame.registry.db import migrate
from openflame.registry.settings import RegistrySettings
from openflame.registry.store import RegistryStore
from openflame.testbed.onboarding import admin, enroll, make_org, prove_domain_dns, spec
from openflame.testbed.peers import TxtDnsServer

APEX = "vps.test.openflame.example"

label = st.from_regex(r"[a-z0-9]([a-z0-9-]{0,10}[a-z0-9])?", fullmatch=True)
weird = st.text(alphabet=st.sampled_from(list('aZ09-_. ;"\\é*@:%\x00\t')), min_size=1, max_size=12)
valid_host = st.lists(label, min_size=1, max_size=3).map(".".join)
host_part = st.one_of(
    valid_host,
    valid_host,
    valid_host,
    weird,
    st.lists(st.one_of(label, weird), min_size=1, max_size=3).map(".".join),
    st.just("a" * 64),  # a label over 63
    st.just(".".join(["b" * 60] * 4)),  # a name over 253 with the suffix
)
valid_id = st.from_regex(dnssd.SERVICE_ID_RE.pattern, fullmatch=True)
service_id = st.one_of(valid_id, valid_id, valid_id, weird)
port = st.one_of(st.none(), st.none(), st.integers(1, 65535), st.integers(0, 70000), st.just("x"))
path = st.one_of(
    st.just("/"), st.text(alphabet=st.sampled_from(list("abc/%\"'<> é")), max_size=20).map(lambda p: "/" + p)
)


def _endpoint(host: str, p, path_: str) -> str:
    return f"https://{host}.example.org{'' if p is None else f':{p}'}{path_}"


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict]:
    base = tmp_path_factory.mktemp("spec-property")
    cfg = base / "dns.json"
    cfg.write_text(json.dumps({"apex": APEX, "nameservers": [{"name": f"ns1.{APEX}", "addresses": ["127.0.0.1"]}]}))
    txt = TxtDnsServer()
    s = RegistrySettings(
        data_dir=base / "registry",
        apex=APEX,
        public_url="http://registry.test.openflame.example",
        debounce_seconds=0.02,
        sweep_seconds=0.2,
        poll_seconds=0.1,
        rate_per_org=0,
        rate_per_address=0,
        challenge_resolvers=[txt.address],
        publisher="dns",
        publisher_options={"zone_dir": str(base / "zones"), "config": str(cfg)},
    )
    store = RegistryStore(s)
    migrate(store.engine)
    with TestClient(create_app(s, store), raise_server_exceptions=False) as client:
        deadline = time.monotonic() + 10
        while not list((base / "zones").glob("db.*")):
            assert time.monotonic() < deadline, "the registry wrote no zones"
            time.sleep(0.05)
        zones = client.app.state.worker.publisher
        server = CoreDnsServer(
            CorefileOptions(base / "zones", zones.origins(), free_port(), reload="100ms"),
            binary=build_coredns(),
            workdir=base / "run",
        ).start()
        ops = admin(store)
        good = make_org(client, ops, "museum")
        prove_domain_dns(client, good, txt, "museum.example.net")
        good_key = enroll(client, good)
        rand = make_org(client, ops, "random")
        prove_domain_dns(client, rand, txt, "example.org")
        rand_key = enroll(client, rand)
        try:
            yield {
                "client": client,
                "server": server,
                "good": (good, good_key),
                "rand": (rand, rand_key),
                "step": [0],
                "zones": base / "zones",
            }
        finally:
            server.stop()
            txt.close()
    store.close()


def _query(server: CoreDnsServer, name: str, rdtype: str) -> dns.message.Message:
    q = dns.message.make_query(name.rstrip(".") + ".", rdtype)
    return dns.query.udp_with_fallback(q, "127.0.0.1", port=server.opts.port, timeout=2)[0]


def _served_digest(server: CoreDnsServer, sid: str) -> str | None:
    r = _query(server, dnssd.instance_name(sid, APEX), "TXT")
    for rrs in r.answer:
        for rd in rrs:
            return dnssd.parse_txt(list(rd.strings))["sha256"]
    return None


def _wait_served(world: dict, sid: str, digest: str, what: str) -> None:
    deadline = time.monotonic() + 10
    while _served_digest(world["server"], sid) != digest:
        if time.monotonic() > deadline:
            health = world["client"].get("/health").json()["publication"]
            pytest.fail(f"{what}: {sid} not served with its new digest; /health: {health}; "
                        f"CoreDNS: {world['server'].log_text()[-1500:]}")  # fmt: skip
        time.sleep(0.03)


@settings(
    max_examples=60,
    deadline=None,
    phases=[Phase.explicit, Phase.reuse, Phase.generate],
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(sid=service_id, host=host_part, p=port, path_=path, size=st.floats(1.0, 60.0), dlat=st.floats(-0.01, 0.01))
@example(sid="plain", host="vps", p=None, path_="/", size=8.0, dlat=0.0)  # accepted: the property bites
@example(sid="spaces", host="a b", p=None, path_="/", size=8.0, dlat=0.0)  # finding 2's first case
@example(sid="semicolon", host="evil.net;", p=None, path_="/", size=8.0, dlat=0.0)  # and its second
def test_every_accepted_spec_is_served_and_no_spec_blocks_another_organization(world, sid, host, p, path_, size, dlat):
    client = world["client"]
    world["step"][0] += 1
    step = world["step"][0]
    rand, rand_key = world["rand"]
    body = spec("x", "example.org", lat=40.4433 + dlat, size_m=size)
    body["service_id"] = sid
    body["endpoint_url"] = _endpoint(host, p, path_)
    r = client.put(
        f"/v1/org/services/{quote(sid, safe='')}",
        content=json.dumps(body),
        headers={**rand, "Content-Type": "application/json"},
        params={"node_keyid": rand_key.keyid},
    )
    assert r.status_code < 500, r.text
    accepted = r.status_code == 200
    event("accepted" if accepted else f"refused {r.status_code} {r.json().get('error')}")
    # Another organization changes its own service in the same moment.
    good, good_key = world["good"]
    g = client.put(
        "/v1/org/services/hall", json=spec("hall", "museum.example.net", size_m=5 + step % 20),
        headers=good, params={"node_keyid": good_key.keyid},
    )  # fmt: skip
    assert g.status_code == 200, g.text
    client.app.state.worker.notify()
    _wait_served(world, "hall", g.json()["manifest_sha256"], "another organization's change")
    if accepted:
        out = r.json()
        # The SRV target lies under the domain the organization proved (finding 2's second case
        # rendered one outside it): letters, digits, hyphens and dots only.
        assert out["host"] == "example.org" or out["host"].endswith(".example.org"), out["host"]
        assert dnssd.HOST_RE.match(out["host"]), out["host"]
        _wait_served(world, out["service_id"], out["manifest_sha256"], "an accepted spec")
        srv = _query(world["server"], dnssd.instance_name(out["service_id"], APEX), "SRV").answer[0][0]
        assert dnssd.parse_srv(srv) == (out["host"], out["port"])
        cells = covering.cover_polygon(ServiceSpec.model_validate(body).coverage.shape()).cells
        ptr = _query(world["server"], dnssd.browse_name(cells[0], APEX), "PTR")
        target = dnssd.instance_name(out["service_id"], APEX) + "."
        assert any(rd.to_text() == target for rrs in ptr.answer for rd in rrs)
    else:
        assert r.json().get("error"), r.text  # a refusal names its reason
    health = client.get("/health").json()["publication"]
    assert health["skipped"] == [] and health["last_error"] is None, health
    assert "Parsing zone" not in world["server"].log_text()  # CoreDNS loaded every zone the publisher wrote


def test_a_stored_service_that_cannot_be_published_is_skipped_and_reported(world, caplog):
    """A row from before the host grammar (or any that no longer renders) is left out of DNS with
    a reason on /health and in the log; every other change is still published."""
    from sqlalchemy import select

    from openflame.registry.models import Service

    client = world["client"]
    rand, rand_key = world["rand"]
    r = client.put("/v1/org/services/old-row", json=spec("old-row", "example.org"), headers=rand,
                   params={"node_keyid": rand_key.keyid})  # fmt: skip
    assert r.status_code == 200, r.text
    _wait_served(world, "old-row", r.json()["manifest_sha256"], "a good service")
    store = client.app.state.store
    with store._write() as s:  # what version 1 let through: https://a b.example.org/
        s.scalar(select(Service).where(Service.service_id == "old-row")).host = "a b.example.org"
    good, good_key = world["good"]
    g = client.put("/v1/org/services/hall", json=spec("hall", "museum.example.net", size_m=33), headers=good,
                   params={"node_keyid": good_key.keyid})  # fmt: skip
    client.app.state.worker.notify()
    _wait_served(world, "hall", g.json()["manifest_sha256"], "another organization's change")
    deadline = time.monotonic() + 10
    while _query(world["server"], dnssd.instance_name("old-row", APEX), "SRV").answer:
        assert time.monotonic() < deadline, "the unpublishable service is still served"
        time.sleep(0.05)
    for size in (34, 35):  # later change sets that do not touch the row: still reported
        g = client.put("/v1/org/services/hall", json=spec("hall", "museum.example.net", size_m=size), headers=good,
                       params={"node_keyid": good_key.keyid})  # fmt: skip
        client.app.state.worker.notify()
        _wait_served(world, "hall", g.json()["manifest_sha256"], "another organization's change")
    skipped = client.get("/health").json()["publication"]["skipped"]
    assert [s["service_id"] for s in skipped] == ["old-row"]
    assert "fully qualified DNS name" in skipped[0]["reason"]
    assert any("old-row" in rec.getMessage() and "skipped" in rec.getMessage() for rec in caplog.records)
    with store._write() as s:  # fixed: published again, the report gone
        s.scalar(select(Service).where(Service.service_id == "old-row")).host = "vps.example.org"
    client.app.state.worker.notify()
    deadline = time.monotonic() + 10
    while not _query(world["server"], dnssd.instance_name("old-row", APEX), "SRV").answer:
        assert time.monotonic() < deadline, "the fixed service is not served again"
        time.sleep(0.05)
    assert client.get("/health").json()["publication"]["skipped"] == []
