"""The DNS level hint (protocol 1.3, docs/protocol.md section 6.1): its records, its parsing, the
hint of a coverage, and that it excludes only what the signed levels exclude."""

import re

import dns.rdata
import dns.rdataclass
import dns.rdatatype
import pytest

from openflame.protocol import dnssd, levels
from openflame.protocol.manifest import Coverage
from tests.conftest import load_vectors

V = load_vectors("dnssd_records.json")


def _hint(d):
    return None if d is None else dnssd.LevelHint(**d)


def test_hinted_service_records_and_parse_back():
    h = V["hinted_service"]
    inst = dnssd.ServiceInstance(
        h["service_id"], h["host"], h["port"], h["manifest_url"], h["manifest_sha256"], h["manifest_version"],
        _hint(h["level_hint"]),
    )  # fmt: skip
    got = dnssd.records_for_service(inst, h["cells"], h["apex"], legacy=True)
    assert [{"name": n, "ttl": t, "type": ty, "rdata": rd} for n, t, ty, rd in got] == h["records"]
    txt = [r for r in h["records"] if r["type"] == "TXT"]
    v2 = next(r for r in txt if '"txtvers=2"' in r["rdata"])
    v1 = next(r for r in txt if '"txtvers=1"' in r["rdata"])
    assert "alt=" in v2["rdata"] and "alt=" not in v1["rdata"]  # version-1 records stay as they were
    # dnspython reads the presentation form, and the client parses the strings back to the same instance.
    rd = dns.rdata.from_text(dns.rdataclass.IN, dns.rdatatype.TXT, v2["rdata"])
    srv = next(r for r in h["records"] if r["type"] == "SRV")["rdata"]
    assert dnssd.parse_instance(h["service_id"], srv, list(rd.strings)) == inst


@pytest.mark.parametrize("case", V["level_hints"], ids=[c["comment"] for c in V["level_hints"]])
def test_level_hint_parsing(case):
    pairs = dnssd.parse_txt(case["strings"])
    assert dnssd.LevelHint.from_txt(pairs) == _hint(case["hint"])
    # bytes as DNS gives them parse the same
    assert dnssd.LevelHint.from_txt(dnssd.parse_txt([s.encode() for s in case["strings"]])) == _hint(case["hint"])


@pytest.mark.parametrize("case", V["coverage_hints"], ids=[c["name"] for c in V["coverage_hints"]])
def test_hint_of_a_coverage(case):
    h = levels.level_hint(Coverage.model_validate(case["coverage"]))
    assert (h.txt_strings() if h else []) == case["strings"]
    for s in case["strings"]:
        assert dnssd.level_hint_string_ok(s) and len(s.encode()) <= 255


def test_the_band_is_rounded_outward():
    cov = Coverage.model_validate(
        {
            "geometry": V["coverage_hints"][0]["coverage"]["geometry"],
            "building": {"id": "b"},
            "levels": [{"name": "G", "ordinal": 0, "altitude": {"min_m": 280.06, "max_m": 283.31}}],
        }
    )
    assert levels.level_hint(cov).txt_strings()[0] == "alt=280.0:283.4"


def test_the_longest_hint_fits_one_txt_string():
    """Building ids of 64 characters and extreme ordinals and altitudes still give strings under 255 bytes."""
    h = dnssd.LevelHint(-99999.9, 99999.9, "egm96-geoid", "b" * 64, -1000, 1000)
    for s in h.txt_strings():
        assert len(s) < 255 and dnssd.level_hint_string_ok(s)
    assert (
        dnssd.LevelHint.from_txt(
            dnssd.parse_txt(["txtvers=2", "url=https://r/m", "sha256=" + "a" * 64, *h.txt_strings()])
        )
        == h
    )


def test_hint_strings_the_renderer_refuses():
    for bad in ("alt=1:2:local-floor", "alt=nan:1", 'lvl=0:1@a"b', "lvl=0:1@", "alt=1:2\nx", "ver=1"):
        assert not dnssd.level_hint_string_ok(bad), bad
    assert re.fullmatch(r"alt=.*", "alt=1.0:2.0") and dnssd.level_hint_string_ok("alt=1.0:2.0")


LV = load_vectors("client_levels.json")


@pytest.mark.parametrize("case", LV["cases"], ids=[c["device"] for c in LV["cases"]])
def test_the_hint_excludes_only_what_the_levels_exclude(case):
    from .helpers import device_vertical

    geom = V["coverage_hints"][0]["coverage"]["geometry"]
    dev = device_vertical(case)
    got = []
    for s in LV["services"]:
        cov = Coverage.model_validate({"geometry": geom, **{k: s[k] for k in ("building", "levels") if k in s}})
        if levels.hint_excludes(levels.level_hint(cov), dev):
            got.append(s["service_id"])
            assert case["verdicts"][s["service_id"]]["verdict"] == "excluded"
    assert got == case["excluded_by_dns_hint"]
