import json
import os
import subprocess
import sys
from collections import Counter

import dns.rdata
import dns.rdataclass
import dns.rdatatype
import dns.zone
import pytest

from openflame.protocol import dnssd
from tests.conftest import load_vectors

V = load_vectors("dnssd_records.json")


def _instance():
    s = V["service"]
    return dnssd.ServiceInstance(
        s["service_id"], s["host"], s["port"], s["manifest_url"], s["manifest_sha256"], s["manifest_version"]
    )


def _rows(records):
    return [{"name": n, "ttl": t, "type": ty, "rdata": rd} for n, t, ty, rd in records]


def test_vector_records():
    s = V["service"]
    got = dnssd.records_for_service(_instance(), s["cells"], s["apex"])
    assert _rows(got) == V["records"]
    assert V["ttl"] == {"cell_ptr": dnssd.CELL_TTL, "instance": dnssd.INSTANCE_TTL, "negative": dnssd.NEGATIVE_TTL}
    # Version 2: the instance sits under its shard, TXT says txtvers=2.
    inst = dnssd.instance_name(s["service_id"], s["apex"])
    assert inst == f"{s['service_id']}._openflame._tcp.{'.'.join(reversed(s['shard']))}.{s['apex']}"
    assert {r["rdata"] for r in V["records"] if r["type"] == "PTR"} == {inst + "."}
    assert '"txtvers=2"' in next(r["rdata"] for r in V["records"] if r["type"] == "TXT")


def test_vector_legacy_records_are_what_version_1_published():
    """During the transition a registry also publishes the version-1 records: a PTR per cell to
    <id>._openflame._tcp.<apex>, and SRV/TXT there with txtvers=1."""
    s = V["service"]
    both = dnssd.records_for_service(_instance(), s["cells"], s["apex"], legacy=True)
    assert _rows(both) == V["records"] + V["legacy_records"]
    old = dnssd.legacy_instance_name(s["service_id"], s["apex"])
    assert old == f"{s['service_id']}._openflame._tcp.{s['apex']}"
    assert {r["name"] for r in V["legacy_records"] if r["type"] != "PTR"} == {old}
    assert {r["rdata"] for r in V["legacy_records"] if r["type"] == "PTR"} == {old + "."}
    assert '"txtvers=1"' in next(r["rdata"] for r in V["legacy_records"] if r["type"] == "TXT")
    assert V["txt_versions"] == {"published": "2", "legacy": "1", "accepted": ["1", "2"]}


@pytest.mark.parametrize("case", V["shards"], ids=lambda c: f"{c['service_id'][:10]}/{c['chars']}/{c['attempt']}")
def test_vector_shards(case):
    assert dnssd.instance_shard(case["service_id"], case["chars"], case["attempt"]) == case["shard"]


def test_shards_are_balanced_and_stable():
    """1 024 shards, 100 000 ids that look alike: every shard used, none far from the mean."""
    counts = Counter(dnssd.instance_shard(f"svc-{i}") for i in range(100_000))
    assert len(counts) == 32**2
    mean = 100_000 / 1024
    assert max(counts.values()) < 1.5 * mean and min(counts.values()) > 0.6 * mean


def test_shards_do_not_depend_on_the_process():
    """A shard is a function of the id alone: another interpreter with another hash seed agrees."""
    ids = [f"svc-{i}" for i in range(50)]
    code = (
        "import json, sys; from openflame.protocol import dnssd; "
        "print(json.dumps([dnssd.instance_shard(i) for i in json.loads(sys.argv[1])]))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, json.dumps(ids)],
        env={**os.environ, "PYTHONHASHSEED": "12345"},
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert json.loads(out) == [dnssd.instance_shard(i) for i in ids]


@pytest.mark.parametrize("case", V["instance_names"], ids=lambda c: c["name"][:40])
def test_vector_instance_names(case):
    if case["ok"]:
        assert dnssd.parse_instance_name(case["name"], "vps.example.org") == (case["service_id"], case["shard"])
        assert dnssd.service_id_from_instance(case["name"], "vps.example.org") == case["service_id"]
    else:
        with pytest.raises(dnssd.RecordError, match=case["error"]):
            dnssd.parse_instance_name(case["name"], "vps.example.org")


def test_records_load_into_a_real_zone_and_parse_back():
    """The record texts are valid zone-file syntax for dnspython, and parse back to the instance."""
    s = V["service"]
    lines = [
        "$ORIGIN vps.example.org.",
        "@ 3600 IN SOA ns1 hostmaster 1 3600 600 86400 60",
        "@ 3600 IN NS ns1",
        "ns1 3600 IN A 127.0.0.1",
    ]
    records = dnssd.records_for_service(_instance(), s["cells"], s["apex"], legacy=True)
    lines += [f"{n}. {t} IN {ty} {rd}" for n, t, ty, rd in records]
    zone = dns.zone.from_text("\n".join(lines) + "\n", origin="vps.example.org.", relativize=False)
    for inst_name in (
        dnssd.instance_name(s["service_id"], s["apex"]),
        dnssd.legacy_instance_name(s["service_id"], s["apex"]),
    ):
        srv = zone.find_rdataset(inst_name + ".", "SRV")[0]
        txt = zone.find_rdataset(inst_name + ".", "TXT")[0]
        parsed = dnssd.parse_instance(s["service_id"], srv, list(txt.strings))
        assert parsed == _instance()
    ptrs = zone.find_rdataset(dnssd.browse_name(s["cells"][0], s["apex"]) + ".", "PTR")
    assert {dnssd.service_id_from_instance(p.target.to_text(), s["apex"]) for p in ptrs} == {s["service_id"]}


@pytest.mark.parametrize("case", V["txt_cases"], ids=lambda c: " ".join(c["strings"])[:40])
def test_vector_txt_cases(case):
    if case["ok"]:
        pairs = dnssd.parse_txt([s.encode() for s in case["strings"]])
        assert (
            pairs["txtvers"] in dnssd.ACCEPTED_TXT_VERSIONS
            and len(pairs["sha256"]) == 64
            and pairs["sha256"] == pairs["sha256"].lower()
        )
        assert pairs["url"] == "https://r.example/m/a"  # first occurrence wins
    else:
        with pytest.raises(dnssd.RecordError, match=case["error"]):
            dnssd.parse_txt(case["strings"])


def test_srv_errors():
    with pytest.raises(dnssd.RecordError, match="not available"):
        dnssd.parse_srv("0 0 0 .")
    with pytest.raises(dnssd.RecordError, match="does not parse"):
        dnssd.parse_srv("zero zero port host")
    a = dns.rdata.from_text(dns.rdataclass.IN, dns.rdatatype.A, "127.0.0.1")
    with pytest.raises(dnssd.RecordError, match="expected SRV"):
        dnssd.parse_srv(a)


@pytest.mark.parametrize("bad", ["", "-a", "a-", "A_b", "x" * 64, "_tcp", "lab-a\n"])
def test_bad_service_ids(bad):
    with pytest.raises(dnssd.RecordError, match="one DNS label"):
        dnssd.validate_service_id(bad)


def test_ptr_target_outside_apex_rejected():
    with pytest.raises(dnssd.RecordError, match="not an instance"):
        dnssd.service_id_from_instance("evil._openflame._tcp.attacker.org.", "vps.example.org")


def test_txt_escapes_what_zone_files_need():
    inst = dnssd.ServiceInstance("a", "h.example.org", 80, 'https://x.example/m"\\x', "ab" * 32)
    rd = dns.rdata.from_text(dns.rdataclass.IN, dns.rdatatype.TXT, inst.txt_text())
    assert [b.decode() for b in rd.strings] == inst.txt_strings()


@pytest.mark.parametrize("host", ["a b.example.org", "evil.net;.example.org", "127.0.0.1", "x_y.example.org",
                                  "UPPER.example.org", "é.example.org", "a..b.org", "-a.example.org"])  # fmt: skip
def test_endpoint_host_grammar(host):
    """Letters, digits, hyphens and dots (the manifest's DomainName): what an SRV target can carry."""
    with pytest.raises(dnssd.RecordError, match="fully qualified DNS name"):
        dnssd.ServiceInstance("a", host, 443, "https://x.example/m", "ab" * 32)


def test_instance_validation():
    with pytest.raises(dnssd.RecordError, match="port"):
        dnssd.ServiceInstance("a", "h.example.org", 70000, "https://x.example/m", "ab" * 32)
    with pytest.raises(dnssd.RecordError, match="fully qualified"):
        dnssd.ServiceInstance("a", "localhost", 80, "https://x.example/m", "ab" * 32)
    long_url = "https://x.example/" + "m" * 300
    with pytest.raises(dnssd.RecordError, match="255"):
        dnssd.ServiceInstance("a", "h.example.org", 80, long_url, "ab" * 32).txt_strings()


@pytest.mark.parametrize("field", ["service_id", "host", "manifest_url", "manifest_sha256"])
def test_a_trailing_newline_is_refused_everywhere(field):
    """Python's "$" matches before a final newline: every check of a name, URL or digest that a
    zone line or a TXT string is made from must refuse one (it would split the zone line)."""
    good = _instance()
    with pytest.raises(dnssd.RecordError):
        dnssd.ServiceInstance(**{**good.__dict__, field: getattr(good, field) + "\n"})
