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


def test_vector_records():
    s = V["service"]
    got = dnssd.records_for_service(_instance(), s["cells"], s["apex"])
    assert [{"name": n, "ttl": t, "type": ty, "rdata": rd} for n, t, ty, rd in got] == V["records"]
    assert V["ttl"] == {"cell_ptr": dnssd.CELL_TTL, "instance": dnssd.INSTANCE_TTL, "negative": dnssd.NEGATIVE_TTL}


def test_records_load_into_a_real_zone_and_parse_back():
    """The record texts are valid zone-file syntax for dnspython, and parse back to the instance."""
    s = V["service"]
    lines = [
        "$ORIGIN vps.example.org.",
        "@ 3600 IN SOA ns1 hostmaster 1 3600 600 86400 60",
        "@ 3600 IN NS ns1",
        "ns1 3600 IN A 127.0.0.1",
    ]
    records = dnssd.records_for_service(_instance(), s["cells"], s["apex"])
    lines += [f"{n}. {t} IN {ty} {rd}" for n, t, ty, rd in records]
    zone = dns.zone.from_text("\n".join(lines) + "\n", origin="vps.example.org.", relativize=False)
    inst_name = dnssd.instance_name(s["service_id"], s["apex"])
    srv = zone.find_rdataset(inst_name + ".", "SRV")[0]
    txt = zone.find_rdataset(inst_name + ".", "TXT")[0]
    parsed = dnssd.parse_instance(s["service_id"], srv, list(txt.strings))
    assert parsed == _instance()
    ptr = zone.find_rdataset(dnssd.browse_name(s["cells"][0], s["apex"]) + ".", "PTR")[0]
    assert dnssd.service_id_from_instance(ptr.target.to_text(), s["apex"]) == s["service_id"]


@pytest.mark.parametrize("case", V["txt_cases"], ids=lambda c: " ".join(c["strings"])[:40])
def test_vector_txt_cases(case):
    if case["ok"]:
        pairs = dnssd.parse_txt([s.encode() for s in case["strings"]])
        assert pairs["txtvers"] == "1" and len(pairs["sha256"]) == 64 and pairs["sha256"] == pairs["sha256"].lower()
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


@pytest.mark.parametrize("bad", ["", "-a", "a-", "A_b", "x" * 64, "_tcp"])
def test_bad_service_ids(bad):
    with pytest.raises(dnssd.RecordError, match="one DNS label"):
        dnssd.validate_service_id(bad)


def test_ptr_target_outside_apex_rejected():
    with pytest.raises(dnssd.RecordError, match="not an instance"):
        dnssd.service_id_from_instance("evil._openflame._tcp.attacker.org.", "vps.example.org")


def test_instance_validation():
    with pytest.raises(dnssd.RecordError, match="port"):
        dnssd.ServiceInstance("a", "h.example.org", 70000, "https://x.example/m", "ab" * 32)
    with pytest.raises(dnssd.RecordError, match="fully qualified"):
        dnssd.ServiceInstance("a", "localhost", 80, "https://x.example/m", "ab" * 32)
    long_url = "https://x.example/" + "m" * 300
    with pytest.raises(dnssd.RecordError, match="255"):
        dnssd.ServiceInstance("a", "h.example.org", 80, long_url, "ab" * 32).txt_strings()
