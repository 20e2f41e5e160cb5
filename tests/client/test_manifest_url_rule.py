"""The manifest-URL rule of docs/protocol.md §12 (a manifest only from under the pinned registry's
/v1/manifests/): the Python client against every case of tests/vectors/manifest_urls.json, whose
verdicts are written from the rule; the TypeScript SDK checks the same file
(client-sdk/ts/test/client-vectors.test.ts)."""

from __future__ import annotations

import json

import pytest

from openflame.client.config import RegistryPin, manifest_url_ok
from openflame.protocol.keys import KeySet
from tests.conftest import VECTORS

CASES = json.loads((VECTORS / "manifest_urls.json").read_text(encoding="utf-8"))["cases"]


@pytest.mark.parametrize("case", CASES, ids=[f"{c['why']}: {c['url']}" for c in CASES])
def test_manifest_url_rule(case):
    assert manifest_url_ok(case["base"], case["url"]) is case["ok"]


def test_the_two_urls_of_issue_30_are_vectors():
    """The cases where the clients differed before the rule was written down."""
    by_url = {(c["base"], c["url"]): c["ok"] for c in CASES}
    assert by_url[("https://r.example", "https://r.example:443/v1/manifests/lab-a")] is True
    assert by_url[("https://r.example", "https://r.example/v1/manifests/../v1/keys")] is False


def test_the_pin_applies_the_rule_to_its_base_url():
    keys = KeySet()
    pin = RegistryPin(apex="vps.example.org", keys=keys, discovery_url="https://r.example:443/v1/discover")
    assert pin.manifest_url_ok("https://r.example/v1/manifests/lab-a")
    assert not pin.manifest_url_ok("https://r.example/v1/manifests/../v1/keys")
    assert not RegistryPin(apex="vps.example.org", keys=keys).manifest_url_ok("https://r.example/v1/manifests/a")
