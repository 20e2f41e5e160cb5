"""Discovery over a real UDP DNS server and a real HTTP server on loopback (the protocol's records
and signed manifests), including the attack matrix, caching, policy and the HTTP fallback."""

from __future__ import annotations

import asyncio
import json
from datetime import timedelta
from pathlib import Path

import pytest
from typer.testing import CliRunner

from openflame.cli.main import app
from openflame.client.config import ClientConfig, ConfigError, config_from_dict
from openflame.client.discovery import Discoverer
from openflame.client.policy import Policy
from openflame.protocol import coverage, covering, dnssd, geocell
from openflame.protocol.keys import KeySet
from openflame.protocol.signing import manifest_digest, sign_manifest
from openflame.testbed.peers import DnsServer, HttpServer

from .helpers import APEX, LAT, LON, OTHER, REG, pinned_config, room_polygon, service_manifest


class StubPublication:
    """Services published on a stub DNS server and a manifest server on loopback: good ones near
    the fix, one far away in the same cell tree, and attacked ones."""

    def __init__(self) -> None:
        self.docs: dict[str, bytes] = {}
        self.http = HttpServer({("GET", "/v1/manifests/"): self._manifest, ("GET", "/v1/discover"): self._discover})
        specs = {
            "lab-a": ("robotics.example.edu", room_polygon(-79.94380), REG, {}),
            "museum-b": ("museum.example.org", room_polygon(-79.94366), REG, {}),
            "tampered": ("t.example.com", room_polygon(-79.94370), REG, {"tamper": True}),
            "expired": ("e.example.com", room_polygon(-79.94372), REG, {"expires_in": timedelta(days=-1)}),
            "forged": ("f.example.com", room_polygon(-79.94374), OTHER, {}),
            # Published at a cell the fix queries, but its polygon stays 60 m away: out of range.
            "far": ("far.example.org", room_polygon(-79.94300, 40.44390), REG, {}),
        }
        records = []
        self.rows = []
        for sid, (domain, geom, key, opt) in specs.items():
            m = service_manifest(sid, domain, geom, expires_in=opt.get("expires_in", timedelta(days=1)))
            doc = sign_manifest(m, [key])
            digest = manifest_digest(doc)
            if opt.get("tamper"):
                doc = doc.replace(b'"name":"tampered"', b'"name":"tampereD"')
            self.docs[sid] = doc
            url = f"{self.http.url}/v1/manifests/{sid}"
            inst = dnssd.ServiceInstance(sid, f"vps.{domain}", 443, url, digest, 1)
            cells = covering.cover_polygon(coverage.parse_coverage(geom)).cells
            if sid == "far":  # published at the fix's own cell: only the client's local filter drops it
                cells = (geocell.encode(LAT, LON, 7),)
            records += dnssd.records_for_service(inst, cells, APEX)
            self.rows.append({"service_id": sid, "manifest_url": url, "manifest_sha256": digest, "manifest_version": 1,
                              "host": f"vps.{domain}", "port": 443, "organization": domain})  # fmt: skip
        self.dns = DnsServer(APEX, records)

    def _manifest(self, handler, body):
        sid = handler.path.rsplit("/", 1)[-1]
        return (200, "application/json", self.docs[sid]) if sid in self.docs else (404, "text/plain", b"no")

    def _discover(self, handler, body):
        answer = {"method": "cells", "precision": 7, "query_cells": 1, "truncated": False, "services": self.rows}
        return 200, "application/json", json.dumps(answer).encode()

    def config(self, tmp: Path, *, dns_port: int | None = None) -> ClientConfig:
        return pinned_config(tmp, dns_port or self.dns.port, f"{self.http.url}/v1/discover")

    def close(self) -> None:
        self.dns.close()
        self.http.close()


@pytest.fixture(scope="module")
def fed():
    f = StubPublication()
    yield f
    f.close()


def _run(cfg: ClientConfig, radius: float = 10.0, policy: Policy | None = None, d: Discoverer | None = None):
    async def go():
        disc = d or Discoverer(cfg)
        try:
            return await disc.discover(LAT, LON, radius, policy)
        finally:
            if d is None:
                await disc.aclose()

    return asyncio.run(go())


def test_finds_exactly_the_verified_services_and_says_why_others_are_dropped(fed, tmp_path) -> None:
    res = _run(fed.config(tmp_path))
    assert sorted(s.service_id for s in res.services) == ["lab-a", "museum-b"]
    reasons = {d.name: d.reason for d in res.dropped}
    assert reasons == {
        "tampered": "digest_mismatch",
        "expired": "expired",
        "forged": "untrusted_key",
        "far": "out_of_range",
    }
    assert res.methods == {APEX: "dns"} and not res.partial
    plan = covering.query_cells(LAT, LON, 10.0)
    assert res.names_queried == len(plan) + 2 * 6  # every browse name, then SRV+TXT per instance


def test_cache_answers_a_repeat_without_the_network_including_negatives(fed, tmp_path) -> None:
    cfg = fed.config(tmp_path)

    async def go():
        async with Discoverer(cfg) as d:
            a = await d.discover(LAT, LON, 10.0)
            before = fed.dns.queries
            b = await d.discover(LAT, LON, 10.0)
            return a, b, fed.dns.queries - before, d.dns.cache

    a, b, sent, cache = asyncio.run(go())
    assert a.dns_sent > 0 and sent == 0 and b.dns_sent == 0
    assert sorted(s.service_id for s in b.services) == ["lab-a", "museum-b"]
    # Empty cells answered NXDOMAIN and were cached for the SOA MINIMUM (60 s), not forever.
    neg = [k for k, (_exp, ans) in cache._d.items() if ans.rcode == "NXDOMAIN"]
    assert neg and all(0 < cache._d[k][0] - cache.clock() <= 60 for k in neg)


def test_rollback_is_refused_across_restarts(fed, tmp_path) -> None:
    cfg = fed.config(tmp_path)
    old_doc, old_rows = fed.docs["lab-a"], fed.rows
    try:
        # Version 2 is accepted and remembered on disk...
        m2 = service_manifest("lab-a", "robotics.example.edu", room_polygon(-79.94380), version=2)
        doc2 = sign_manifest(m2, [REG])
        fed.docs["lab-a"] = doc2
        fed.rows = [
            dict(r, manifest_sha256=manifest_digest(doc2)) if r["service_id"] == "lab-a" else r for r in old_rows
        ]
        res = _run(cfg, radius=2000.0)  # beyond the DNS bound: HTTP discovery, whose rows carry the v2 digest
        assert res.methods[APEX] == "http"
        assert "lab-a" in [s.service_id for s in res.services]
        assert json.loads((tmp_path / f"versions-{APEX}.json").read_text())["lab-a"][0] == 2
    finally:
        fed.docs["lab-a"], fed.rows = old_doc, old_rows
    # ...so a fresh client with the same state refuses the old version 1 that DNS still names.
    res = _run(fed.config(tmp_path))
    assert {d.name: d.reason for d in res.dropped}["lab-a"] == "rollback"


def test_http_fallback_when_dns_is_down(fed, tmp_path) -> None:
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    dead = s.getsockname()[1]
    s.close()  # nothing listens there now
    res = _run(fed.config(tmp_path, dns_port=dead))
    assert res.methods == {APEX: "http"}
    assert sorted(x.service_id for x in res.services) == ["lab-a", "museum-b"]
    assert any("DNS unavailable" in n for n in res.notes)


def test_policy_filters_with_reasons(fed, tmp_path) -> None:
    res = _run(fed.config(tmp_path), policy=Policy(allowed_tlds={"edu"}))
    assert [s.service_id for s in res.services] == ["lab-a"]
    assert {d.name: d.reason for d in res.dropped}["museum-b"] == "policy: TLD .org is not allowed"
    res = _run(fed.config(tmp_path), policy=Policy(denied_domains={"example.edu"}))
    assert [s.service_id for s in res.services] == ["museum-b"]
    p = Policy(max_services_per_cycle=2, subset="trusted", quarantined={"c"})
    assert p.choose(["a", "b", "c", "d"], trust={"d": 0.1, "b": 0.3}) == ["d", "b"]
    assert Policy(max_services_per_cycle=1, subset="nearest").choose(["a", "b"], distance_m={"b": 1.0}) == ["b"]
    with pytest.raises(ValueError, match="max_services_per_cycle"):
        Policy(max_services_per_cycle=0)


def test_discover_cli_prints_json_and_refuses_bad_config(fed, tmp_path) -> None:
    keys = tmp_path / "keys.json"
    ks = KeySet()
    ks.add(REG.public_key)
    keys.write_text(json.dumps(ks.to_dict()))
    args = ["discover", "--lat", str(LAT), "--lon", str(LON), "--radius", "10", "--apex", APEX, "--keys", str(keys),
            "--nameserver", "127.0.0.1", "--port", str(fed.dns.port), "--state-dir", str(tmp_path / "st")]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2 and "registries[0].url" in r.output  # where may manifests come from?
    r = CliRunner().invoke(app, [*args, "--registry-url", fed.http.url])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert sorted(s["service_id"] for s in out["services"]) == ["lab-a", "museum-b"]
    assert {d["name"]: d["reason"] for d in out["dropped"]}["forged"] == "untrusted_key"
    r = CliRunner().invoke(app, ["discover", "--lat", "1", "--lon", "2"])
    assert r.exit_code == 2 and "--config" in r.output
    with pytest.raises(ConfigError, match=r"registries\[0\].apex"):
        config_from_dict({"registries": [{"apex": "a..b", "keys": ks.to_dict()}]})
