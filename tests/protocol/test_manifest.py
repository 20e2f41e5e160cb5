"""Manifest signing and the attack matrix (python-tuf style: fixed keys, controllable clock)."""

import json
from datetime import UTC, datetime, timedelta
from pathlib import Path

import jsonschema
import pytest

from openflame.protocol.canonical import canonical_bytes
from openflame.protocol.keys import KeyFormatError, KeySet, PublicKey, SigningKey
from openflame.protocol.manifest import ServiceManifest, manifest_json_schema
from openflame.protocol.signing import (
    ManifestRejected,
    ManifestVerifier,
    MemoryVersionStore,
    manifest_digest,
    sign_manifest,
)
from openflame.protocol.timefmt import parse_time
from openflame.testbed.samples import fixed_key, sample_manifest
from tests.conftest import ROOT, load_vectors

V = load_vectors("manifest_signatures.json")
NOW = parse_time(V["now"])
SCHEMA_FILE = ROOT / "client-sdk/src/openflame/protocol/schemas/manifest-envelope.schema.json"


def verifier(**kw) -> ManifestVerifier:
    return ManifestVerifier(KeySet.from_dict(V["keyset"]), clock=lambda: NOW, **kw)


def attack(name):
    return next(a for a in V["attacks"] if a["name"] == name)


def rejected(doc: str | bytes, reason: str, v: ManifestVerifier | None = None, **kw) -> ManifestRejected:
    v = v or verifier()
    with pytest.raises(ManifestRejected) as e:
        v.verify(doc.encode() if isinstance(doc, str) else doc, **kw)
    assert e.value.reason == reason, str(e.value)
    return e.value


# ------------------------------------------------------------------ vectors


def test_vector_test_keys():
    for name, k in V["test_keys"].items():
        key = SigningKey.from_seed(bytes.fromhex(k["seed_hex"]))
        assert key.public_key.public_hex == k["public_hex"] and key.keyid == k["keyid"]
        assert fixed_key(name).keyid == k["keyid"]


def test_vector_canonical_bytes_and_signature():
    valid = V["valid"]
    assert canonical_bytes(valid["signed"]).decode() == valid["canonical_signed"]
    reg1 = PublicKey(V["test_keys"]["openflame test registry key 1"]["public_hex"])
    assert reg1.verify(bytes.fromhex(valid["signature"]), valid["canonical_signed"].encode())
    assert manifest_digest(valid["document"].encode()) == valid["sha256"]


def test_valid_manifest_verifies():
    ok = verifier().verify(
        V["valid"]["document"].encode(), expected_sha256=V["valid"]["sha256"], expected_service_id="cmu-lab-a"
    )
    assert ok.manifest.version == 7 and ok.manifest.organization.domain == "cmu.edu"
    assert ok.keyids == [V["test_keys"]["openflame test registry key 1"]["keyid"]]
    assert ok.manifest.to_dict() == V["valid"]["signed"]


# ------------------------------------------------------------------ attack matrix, one test each


def test_wrong_key_rejected():
    rejected(attack("wrong_key")["document"], "untrusted_key")


def test_tampered_body_rejected():
    rejected(attack("tampered_body")["document"], "bad_signature")


def test_tampered_signature_rejected():
    env = json.loads(V["valid"]["document"])
    sig = env["signatures"][0]["sig"]
    env["signatures"][0]["sig"] = ("0" if sig[0] != "0" else "1") + sig[1:]
    rejected(canonical_bytes(env), "bad_signature")


def test_expired_rejected():
    rejected(attack("expired")["document"], "expired")


def test_expired_by_clock_advance_rejected():
    v = ManifestVerifier(KeySet.from_dict(V["keyset"]), clock=lambda: NOW + timedelta(days=8))
    rejected(V["valid"]["document"], "expired", v)


def test_not_yet_valid_rejected():
    v = ManifestVerifier(KeySet.from_dict(V["keyset"]), clock=lambda: NOW - timedelta(days=2))
    rejected(V["valid"]["document"], "not_yet_valid", v)


def test_rollback_rejected():
    v = verifier()
    v.verify(V["valid"]["document"].encode())  # version 7 seen
    rejected(attack("rollback")["document"], "rollback", v)


def test_same_version_other_content_rejected():
    v = verifier()
    v.verify(V["valid"]["document"].encode())
    reg1 = fixed_key("openflame test registry key 1")
    m = sample_manifest().to_dict()
    m["organization"]["name"] = "Someone Else"
    rejected(sign_manifest(ServiceManifest.from_dict(m), [reg1]), "rollback", v)


def test_newer_version_accepted_after_older():
    v = verifier()
    reg1 = fixed_key("openflame test registry key 1")
    v.verify(sign_manifest(sample_manifest(version=6), [reg1]))
    assert v.verify(V["valid"]["document"].encode()).manifest.version == 7


def test_oversize_rejected_before_parsing():
    rejected(attack("oversize")["document"], "too_large")
    rejected(b"[" * 70000, "too_large")


def test_digest_mismatch_rejected():
    a = attack("digest_mismatch")
    rejected(a["document"], "digest_mismatch", expected_sha256=a["expected_sha256"])


@pytest.mark.parametrize("a", V["attacks"], ids=lambda a: a["name"])
def test_vector_attack_matrix(a):
    v = verifier()
    if a["name"] == "rollback":
        v.versions.put("cmu-lab-a", 7, V["valid"]["sha256"])
    rejected(a["document"], a["reason"], v, expected_sha256=a["expected_sha256"])


# ------------------------------------------------------------------ more refusals


@pytest.mark.parametrize(
    "doc",
    [
        b"not json",
        b'{"signed": {}, "signed": {}, "signatures": []}',
        b'{"signed": {}}',
        b'{"signed": [], "signatures": [{"keyid": "a", "sig": "b"}]}',
        b'{"a": NaN}',
        b"\xff\xfe",
    ],
)
def test_malformed_documents_rejected(doc):
    rejected(doc, "malformed")


def test_schema_invalid_body_signed_by_trusted_key_rejected():
    reg1 = fixed_key("openflame test registry key 1")
    body = sample_manifest().to_dict()
    body["version"] = "seven"
    doc = canonical_bytes(
        {"signed": body, "signatures": [{"keyid": reg1.keyid, "sig": reg1.sign(canonical_bytes(body)).hex()}]}
    )
    e = rejected(doc, "invalid")
    assert "version" in e.message


def test_wrong_service_and_registry_rejected():
    rejected(V["valid"]["document"], "wrong_service", expected_service_id="other-room")
    rejected(V["valid"]["document"], "wrong_registry", verifier(registry="vps.other.org"))


def test_endpoint_outside_organization_domain_is_invalid():
    body = sample_manifest().to_dict()
    body["endpoint"]["url"] = "https://vps.notcmu.edu/"
    with pytest.raises(ValueError, match="not under the organization"):
        ServiceManifest.from_dict(body)
    body["endpoint"]["url"] = "https://evilcmu.edu/"  # suffix match must be on a label boundary
    with pytest.raises(ValueError, match="not under the organization"):
        ServiceManifest.from_dict(body)


def test_rotated_out_key_counts_only_until_its_expiry():
    old, new = fixed_key("openflame test registry key 1"), fixed_key("openflame test registry key 2")
    ks = KeySet()
    ks.add(old.public_key, expires=NOW + timedelta(hours=1))
    ks.add(new.public_key)
    doc_old = V["valid"]["document"].encode()
    assert ManifestVerifier(ks, clock=lambda: NOW).verify(doc_old)
    later = ManifestVerifier(ks, clock=lambda: NOW + timedelta(hours=2))
    rejected(doc_old, "untrusted_key", later)
    assert later.verify(sign_manifest(sample_manifest(), [new])).keyids == [new.keyid]


def test_threshold_two_needs_two_distinct_keys():
    k1, k2 = fixed_key("openflame test registry key 1"), fixed_key("openflame test registry key 2")
    ks = KeySet.from_dict({**V["keyset"], "threshold": 2})
    v = ManifestVerifier(ks, clock=lambda: NOW)
    rejected(sign_manifest(sample_manifest(), [k1]), "bad_signature", v)
    env = json.loads(sign_manifest(sample_manifest(), [k1]))
    env["signatures"].append(env["signatures"][0])  # the same key twice does not count twice
    rejected(canonical_bytes(env), "bad_signature", ManifestVerifier(ks, clock=lambda: NOW))
    assert len(ManifestVerifier(ks, clock=lambda: NOW).verify(sign_manifest(sample_manifest(), [k1, k2])).keyids) == 2


def test_keyset_refuses_wrong_keyid_and_short_threshold():
    entry = dict(V["keyset"]["keys"][0])
    entry["keyid"] = "0" * 64
    with pytest.raises(KeyFormatError, match="keyid"):
        KeySet.from_dict({"keys": [entry], "threshold": 1})
    with pytest.raises(KeyFormatError, match="threshold"):
        KeySet.from_dict({"keys": V["keyset"]["keys"][:1], "threshold": 2})


def test_version_store_is_updated_only_on_success():
    store = MemoryVersionStore()
    v = ManifestVerifier(KeySet.from_dict(V["keyset"]), clock=lambda: NOW, versions=store)
    rejected(attack("wrong_key")["document"], "untrusted_key", v)
    assert store.get("cmu-lab-a") is None
    v.verify(V["valid"]["document"].encode())
    assert store.get("cmu-lab-a") == (7, V["valid"]["sha256"])


def test_key_file_roundtrip_is_private(tmp_path: Path):
    k = SigningKey.generate()
    k.save(tmp_path / "k.pem")
    assert (tmp_path / "k.pem").stat().st_mode & 0o777 == 0o600
    assert SigningKey.load(tmp_path / "k.pem").keyid == k.keyid


# ------------------------------------------------------------------ the JSON Schema file


def test_schema_file_is_current():
    assert json.loads(SCHEMA_FILE.read_text()) == manifest_json_schema(), (
        "regenerate with: openflame manifest schema > " + str(SCHEMA_FILE.relative_to(ROOT))
    )


def test_schema_file_validates_vectors_standalone():
    schema = json.loads(SCHEMA_FILE.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(json.loads(V["valid"]["document"]), schema)
    bad = json.loads(V["valid"]["document"])
    bad["signed"]["surprise"] = 1
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)


def test_times_must_be_utc_whole_seconds():
    body = sample_manifest().to_dict()
    body["issued"] = "2026-06-01T00:00:00.5+01:00"
    with pytest.raises(ValueError):
        ServiceManifest.from_dict(body)
    assert parse_time("2026-06-01T00:00:00Z") == datetime(2026, 6, 1, tzinfo=UTC)


def test_map_up_axis_declared_or_implied_by_the_geo_anchor():
    from pydantic import ValidationError

    from openflame.protocol.manifest import MapFrame

    anchored = sample_manifest().map
    assert anchored.up is None and anchored.up_axis() == pytest.approx((0.0, 0.0, 1.0))
    # An anchor turning map vectors 90 degrees about east: the map's +y is ENU up.
    s = 2**-0.5
    tilted = {"position": {"lat": 1.0, "lon": 2.0, "h": 3.0}, "quaternion": {"x": s, "y": 0.0, "z": 0.0, "w": s}}
    assert MapFrame(frame_id="f", metric_scale=True, geo_anchor=tilted).up_axis() == pytest.approx((0.0, 1.0, 0.0))
    y_up = MapFrame(frame_id="f", metric_scale=True, up={"x": 0.0, "y": 1.0, "z": 0.0})
    assert y_up.up_axis() == (0.0, 1.0, 0.0)
    assert MapFrame(frame_id="f", metric_scale=True).up_axis() is None
    assert MapFrame(frame_id="f", metric_scale=True, geo_anchor=tilted, up={"x": 0, "y": 1, "z": 0}).up is not None
    for up, msg in (
        ({"x": 0.0, "y": 0.0, "z": 2.0}, "unit vector"),
        ({"x": 0.0, "y": 0.0, "z": 0.0}, "unit vector"),
        ({"x": 0.0, "y": 0.0, "z": float("nan")}, "finite"),
    ):
        with pytest.raises(ValidationError, match=msg):
            MapFrame(frame_id="f", metric_scale=True, up=up)
    with pytest.raises(ValidationError, match="degrees from the up axis the geo_anchor implies"):
        MapFrame(frame_id="f", metric_scale=True, geo_anchor=tilted, up={"x": 0.0, "y": 0.0, "z": 1.0})


def test_geo_anchor_quaternion_must_be_unit():
    """A zero or scaled quaternion has no rotation: refused where it is parsed, with its length."""
    from pydantic import ValidationError

    from openflame.protocol.manifest import MapFrame

    for q, n in (({"x": 0.0, "y": 0.0, "z": 0.0, "w": 0.0}, "0"), ({"x": 0.0, "y": 0.0, "z": 0.0, "w": 2.0}, "2")):
        anchor = {"position": {"lat": 1.0, "lon": 2.0, "h": 3.0}, "quaternion": q}
        with pytest.raises(ValidationError, match=f"unit quaternion, its length is {n}"):
            MapFrame(frame_id="f", metric_scale=True, geo_anchor=anchor)
