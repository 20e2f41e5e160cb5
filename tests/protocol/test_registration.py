"""Node-signed requests (docs/protocol.md §14), from the vectors."""

from __future__ import annotations

import json
from datetime import timedelta

import pytest

from openflame.protocol.canonical import canonical_bytes
from openflame.protocol.keys import PublicKey
from openflame.protocol.registration import NodeRequestRejected, verify_node_request
from openflame.protocol.timefmt import parse_time
from tests.conftest import load_vectors

V = load_vectors("node_requests.json")
NOW = parse_time(V["now"])
KEY = PublicKey(V["node_public_hex"])


def verify(doc: str | bytes, seen: set | None = None, now=NOW, registry="vps.example.org", key=KEY):
    seen = set() if seen is None else seen

    def nonce_seen(keyid, nonce, _ts):
        if (keyid, nonce) in seen:
            return True
        seen.add((keyid, nonce))
        return False

    return verify_node_request(
        doc.encode() if isinstance(doc, str) else doc,
        registry=registry,
        lookup_key=lambda k: key if k == V["node_keyid"] else None,
        nonce_seen=nonce_seen,
        now=now,
    )


def reason(*args, **kw) -> str:
    with pytest.raises(NodeRequestRejected) as e:
        verify(*args, **kw)
    return e.value.reason


def test_vectors_verify():
    req, keyid = verify(V["register"])
    assert req.action == "register" and req.service.service_id == req.service_id and keyid == V["node_keyid"]
    assert verify(V["renew"])[0].action == "renew"


def test_replay():
    seen: set = set()
    verify(V["renew"], seen)
    assert reason(V["renew"], seen) == "replay"


def test_stale_and_future():
    assert reason(V["renew"], now=NOW + timedelta(minutes=6)) == "stale"
    assert reason(V["renew"], now=NOW - timedelta(minutes=6)) == "stale"


def test_unknown_key_tampered_and_wrong_registry():
    assert reason(V["renew"], key=None) == "unknown_key"
    assert reason(V["renew"].replace('"renew"', '"deregister"')) == "bad_signature"
    assert reason(V["renew"], registry="vps.other.org") == "wrong_registry"


@pytest.mark.parametrize("doc", ["", "[]", '{"signed": {}}', '{"signed": {}, "signatures": [1]}', "x" * 200_000])
def test_malformed(doc):
    assert reason(doc) in ("malformed", "too_large")


def test_register_without_service_is_invalid():
    env = json.loads(V["register"])
    del env["signed"]["service"]
    assert reason(canonical_bytes(env)) == "bad_signature"  # the body changed, so the signature fails first
