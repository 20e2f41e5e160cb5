"""Several registry processes on one PostGIS (docs/dns.md): all serve the API, exactly one publishes
the zones, and when it dies or hangs another takes over within a lease, without a lost or
doubled change. Real processes (``openflame registry serve``), a real PostGIS, the DNS part's
real publisher writing one zone directory; kill -9 and SIGSTOP as an operator's bad day brings."""

from __future__ import annotations

import json
import re
import signal
import threading
import time
from pathlib import Path

import httpx
import pytest

from openflame.dns.signer import expand_lines
from openflame.protocol import dnssd
from openflame.protocol.keys import SigningKey
from openflame.testbed.onboarding import bearer, spec
from openflame.testbed.processes import RegistryProcess

APEX = "vps.test.openflame.example"
LEASE = 3.0


def _health(reg: RegistryProcess) -> dict:
    return httpx.get(f"{reg.url}/health", timeout=5).json()["publication"]


def _wait(cond, timeout: float, what: str) -> float:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            if cond():
                return time.monotonic() - t0
        except (httpx.HTTPError, OSError, ValueError):
            pass
        time.sleep(0.05)
    raise AssertionError(f"{what} not within {timeout} s")


def zone_state(zone_dir: Path) -> dict:
    """What the zone files say: per instance name its SRV and TXT lines, per cell its PTR targets,
    per zone its serial and writer."""
    inst: dict[str, list[str]] = {}
    ptrs: dict[str, set[str]] = {}
    zones: dict[str, tuple[int, str]] = {}
    for p in zone_dir.glob("db.*"):
        text = p.read_text()
        gen = re.search(r"^; generation: \d+ by (\S+)$", text, re.M)
        serial = re.search(r"^; serial: (\d+)$", text, re.M)
        zones[p.name] = (int(serial.group(1)), gen.group(1))
        for line in expand_lines(text):  # each record in full form (a file writes each owner once)
            parts = line.split(" ", 4)
            if len(parts) == 5 and parts[3] in ("SRV", "TXT"):
                inst.setdefault(parts[0].rstrip("."), []).append(f"{parts[3]} {parts[4]}")
            elif len(parts) == 5 and parts[3] == "PTR":
                ptrs.setdefault(parts[0].rstrip("."), set()).add(parts[4].rstrip("."))
    return {"inst": inst, "ptrs": ptrs, "zones": zones}


def expected_in_zones(state: dict, services: dict[str, dict]) -> list[str]:
    """Everything wrong in the zones against the registry's own view: [] when exact."""
    problems = []
    want_names = {dnssd.instance_name(sid, APEX) for sid in services}
    have_names = {n for n in state["inst"] if dnssd.parse_instance_name(n, APEX)[1] is not None}  # version 2
    if have_names != want_names:
        problems.append(
            f"instances: extra {sorted(have_names - want_names)}, missing {sorted(want_names - have_names)}"
        )
    for sid, svc in services.items():
        lines = state["inst"].get(dnssd.instance_name(sid, APEX), [])
        srv = [x for x in lines if x.startswith("SRV")]
        txt = [x for x in lines if x.startswith("TXT")]
        if len(srv) != 1 or len(txt) != 1:  # a doubled change would show two
            problems.append(f"{sid}: {len(srv)} SRV and {len(txt)} TXT records")
            continue
        if f"sha256={svc['manifest_sha256']}" not in txt[0] or f"ver={svc['version']}" not in txt[0]:
            problems.append(f"{sid}: TXT {txt[0][:120]} is not version {svc['version']}")
    return problems


@pytest.fixture
def two_registries(postgis, dns_server, tmp_path):
    url = postgis.new_database()
    zone_dir = tmp_path / "zones"
    cfg = tmp_path / "dns.json"
    cfg.write_text(json.dumps({"apex": APEX, "nameservers": [{"name": f"ns1.{APEX}", "addresses": ["127.0.0.1"]}]}))
    env = {
        "publisher": "dns",
        "publisher_options": json.dumps({"zone_dir": str(zone_dir), "config": str(cfg)}),
        "publisher_lease_seconds": str(LEASE),
        "poll_seconds": "0.2",
        "sweep_seconds": "0.5",
        "rate_per_org": "0",
    }
    # One data directory (the registry's signing keys) shared by both, as on one host.
    regs = [RegistryProcess(tmp_path / "reg", url, dns_server.address, **env) for _ in range(2)]
    org = regs[0].cli("org", "create", "cmu", "Carnegie Mellon")
    try:
        yield regs, bearer(org["token"]), zone_dir
    finally:
        for r in regs:
            if r.proc is not None and r.proc.poll() is None:
                r.proc.send_signal(signal.SIGCONT)
            r.stop()


def _onboard(c: httpx.Client, h: dict, dns_server) -> SigningKey:
    ch = c.post("/v1/org/domains", json={"name": "cmu.edu"}, headers=h).json()["challenge"]
    dns_server.records[ch["name"]] = [ch["value"]]
    assert c.post("/v1/org/domains/cmu.edu/verify", headers=h).status_code == 200
    key = SigningKey.generate()
    assert c.post("/v1/org/node-keys", json={"public_hex": key.public_key.public_hex}, headers=h).status_code == 201
    return key


def _put(c: httpx.Client, h: dict, key: SigningKey, sid: str, i: int) -> None:
    body = spec(sid, "cmu.edu", lat=40.4433 + 0.001 * (i % 40), lon=-79.9436 + 0.0002 * i, size_m=4 + i % 5)
    r = c.put(f"/v1/org/services/{sid}", json=body, headers=h, params={"node_keyid": key.keyid})
    assert r.status_code == 200, r.text


def _registry_view(c: httpx.Client, h: dict) -> dict[str, dict]:
    return {s["service_id"]: s for s in c.get("/v1/org/services", headers=h).json() if s["live"]}


def test_one_writer_and_a_handover_that_loses_and_doubles_nothing(two_registries, dns_server):
    regs, h, zone_dir = two_registries
    a, b = regs
    a.start()
    b.start()
    ca, cb = httpx.Client(base_url=a.url, timeout=10), httpx.Client(base_url=b.url, timeout=10)
    try:
        key = _onboard(ca, h, dns_server)
        _wait(lambda: {_health(a)["role"], _health(b)["role"]} == {"publisher", "standby"}, 10, "one publisher")
        pub, std = (a, b) if _health(a)["role"] == "publisher" else (b, a)
        cpub, cstd = (ca, cb) if pub is a else (cb, ca)
        # Changes through both processes' APIs; the standby's reach DNS through the publisher.
        for i in range(12):
            _put(cpub if i % 2 else cstd, h, key, f"room-{i}", i)
        assert cstd.delete("/v1/org/services/room-3", headers=h).status_code == 204
        view = _registry_view(ca, h)
        _wait(lambda: not expected_in_zones(zone_state(zone_dir), view), 15, "zones match the registry")
        before = zone_state(zone_dir)
        writers = {w for _, w in before["zones"].values()}
        assert writers == {f"{_hostname()}:{pub.proc.pid}"}, writers  # one writer, the publisher
        assert _health(std)["published"] == 0 and _health(pub)["published"] >= 1

        # A burst of changes through the standby while the publisher is killed mid-way.
        stop = threading.Event()
        done: list[str] = []

        def burst() -> None:
            i = 100
            while not stop.is_set() and i < 160:
                _put(cstd, h, key, f"room-{i % 7}", i)  # re-registrations: new versions, new coverings
                done.append(f"room-{i % 7}")
                i += 1

        t = threading.Thread(target=burst)
        t.start()
        time.sleep(0.5)
        killed_at = time.monotonic()
        pub.kill()
        handover = _wait(lambda: _health(std)["role"] == "publisher", LEASE + 5, "the standby takes over")
        time.sleep(1.0)
        stop.set()
        t.join(30)
        assert len(done) > 5
        view = _registry_view(cstd, h)
        _wait(lambda: not expected_in_zones(zone_state(zone_dir), view), 15, "zones match after the hand-over")
        after = zone_state(zone_dir)
        assert expected_in_zones(after, view) == []
        for name, (serial, writer) in after["zones"].items():
            assert serial >= before["zones"][name][0], name  # serials never go back
            if serial > before["zones"][name][0]:
                assert writer == f"{_hostname()}:{std.proc.pid}", (name, writer)
        took = time.monotonic() - killed_at
        print(f"hand-over: standby publisher after {handover:.2f} s, zones current {took:.2f} s after the kill")
        assert handover < LEASE + 2
    finally:
        ca.close()
        cb.close()


def test_a_hung_publisher_is_replaced_and_writes_nothing_when_it_wakes(two_registries, dns_server):
    """SIGSTOP: the process is alive but silent. The database ends its session after a lease,
    the standby publishes; woken, the old publisher finds its lease gone and writes nothing."""
    regs, h, zone_dir = two_registries
    a, b = regs
    a.start()
    _wait(lambda: _health(a)["role"] == "publisher", 10, "a publishes")
    b.start()
    ca, cb = httpx.Client(base_url=a.url, timeout=10), httpx.Client(base_url=b.url, timeout=10)
    try:
        key = _onboard(cb, h, dns_server)
        _put(cb, h, key, "lab", 1)
        _wait(lambda: not expected_in_zones(zone_state(zone_dir), _registry_view(cb, h)), 15, "lab published by a")
        before_stop = zone_state(zone_dir)["zones"]
        a.proc.send_signal(signal.SIGSTOP)
        took = _wait(lambda: _health(b)["role"] == "publisher", LEASE + 6, "b takes over from a hung a")
        print(f"hung publisher replaced after {took:.2f} s (lease {LEASE} s)")
        _put(cb, h, key, "lab", 2)
        _put(cb, h, key, "hall", 3)
        view = _registry_view(cb, h)
        _wait(lambda: not expected_in_zones(zone_state(zone_dir), view), 15, "b publishes")
        a.proc.send_signal(signal.SIGCONT)
        _wait(lambda: _health(a)["role"] == "standby", LEASE + 5, "a steps down")
        _put(ca, h, key, "lab", 4)  # a change through a, now a standby
        view = _registry_view(cb, h)
        _wait(lambda: not expected_in_zones(zone_state(zone_dir), view), 15, "a's change published by b")
        time.sleep(1.0)
        state = zone_state(zone_dir)
        assert expected_in_zones(state, view) == []
        me_a, me_b = f"{_hostname()}:{a.proc.pid}", f"{_hostname()}:{b.proc.pid}"
        assert any(w == me_b for _, w in state["zones"].values())
        for name, (serial, writer) in state["zones"].items():
            if writer == me_a:  # a file a wrote before it hung, untouched since: a wrote nothing after waking
                assert before_stop[name] == (serial, writer), name
        health = _health(a)  # a answers the API again, as a standby that publishes nothing
        assert health["role"] == "standby", health
    finally:
        ca.close()
        cb.close()


def _hostname() -> str:
    import socket

    return socket.gethostname()
