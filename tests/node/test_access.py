"""Access control: public maps, and EdDSA bearer tokens (openflame.protocol.access) on a token-mode
node. Unauthorized requests get 401 with status ``unauthorized`` and never reach the pipeline."""

from __future__ import annotations

import json
import re
import time

import pytest
from fastapi.testclient import TestClient

from openflame.node.config import NodeSettings
from openflame.node.server import create_app
from openflame.protocol.access import AccessDenied, bearer_token, issue_token, verify_token
from openflame.protocol.keys import PublicKey, SigningKey
from openflame.protocol.localization import LocalizationResponse
from tests.conftest import VECTORS

from .conftest import SACRE, guess_intrinsics, need
from .helpers import good_request

QUERY = SACRE / "mapping" / "17295357_9106075285.jpg"
ISSUER = "https://tokens.cmu.edu"
ORG_KEY = SigningKey.generate()


def pipeline_runs(client: TestClient) -> float:
    m = re.search(r"^openflame_pipeline_runs_total (\S+)$", client.get("/metrics").text, re.M)
    return float(m.group(1))


def post(client: TestClient, headers: dict | None = None):
    data = need(QUERY).read_bytes()
    return client.post(
        "/v1/localize",
        files={"image": ("q.jpg", data, "image/jpeg"), "request": (None, json.dumps(good_request(data)))},
        headers=headers or {},
    )


@pytest.fixture(scope="module")
def token_client(sacre_map):
    s = NodeSettings(
        map=sacre_map,
        service_id="lab",
        estimate_focal_length=True,
        access={"mode": "token", "issuer_keys": [ORG_KEY.public_key.public_hex], "issuer": ISSUER},
    )
    with TestClient(create_app(s)) as c:
        yield c


def test_public_map_needs_no_token(sacre_map):
    with TestClient(create_app(NodeSettings(map=sacre_map, service_id="lab", estimate_focal_length=True))) as c:
        r = post(c)
        assert r.status_code == 200 and r.json()["status"] == "ok"
        assert c.get("/health").json()["access"] == "public"


def test_valid_token_localizes(token_client):
    before = pipeline_runs(token_client)
    r = post(token_client, {"Authorization": f"Bearer {issue_token(ORG_KEY, 'lab', issuer=ISSUER)}"})
    assert r.status_code == 200 and r.json()["status"] == "ok"
    assert pipeline_runs(token_client) == before + 1
    # A token for several services works for each of them.
    r = post(token_client, {"Authorization": f"Bearer {issue_token(ORG_KEY, ['other', 'lab'], issuer=ISSUER)}"})
    assert r.status_code == 200


OTHER_KEY = SigningKey.generate()


@pytest.mark.parametrize(
    ("case", "header", "reason"),
    [
        ("missing", None, "missing"),
        ("expired", lambda: "Bearer " + issue_token(ORG_KEY, "lab", issuer=ISSUER, now=time.time() - 7200), "expired"),
        ("other_service", lambda: "Bearer " + issue_token(ORG_KEY, "kitchen", issuer=ISSUER), "wrong_audience"),
        (
            "a_century_token",
            lambda: "Bearer " + issue_token(ORG_KEY, "lab", issuer=ISSUER, ttl_s=100 * 365 * 86400),
            "too_long",
        ),
        ("wrong_issuer_key", lambda: "Bearer " + issue_token(OTHER_KEY, "lab", issuer=ISSUER), "unknown_key"),
        (
            "wrong_key_no_kid",
            lambda: "Bearer " + issue_token(OTHER_KEY, "lab", issuer=ISSUER, include_kid=False),
            "bad_signature",
        ),
        ("wrong_iss", lambda: "Bearer " + issue_token(ORG_KEY, "lab", issuer="https://evil.example"), "wrong_issuer"),
        ("malformed_header", lambda: "Token abc", "malformed"),
        ("malformed_jwt", lambda: "Bearer not.a.jwt", "malformed"),
        ("basic_auth", lambda: "Basic dXNlcjpwYXNz", "malformed"),
        ("hs256", lambda: "Bearer " + _hs256(), "malformed"),
    ],
)
def test_unauthorized_gets_401_and_no_work(token_client, case, header, reason):
    before = pipeline_runs(token_client)
    r = post(token_client, {"Authorization": header()} if header else None)
    assert r.status_code == 401, r.text
    resp = LocalizationResponse.model_validate(r.json())
    assert resp.status == "unauthorized" and resp.pose is None and resp.message.startswith(reason)
    assert r.headers["www-authenticate"].startswith("Bearer error=")
    assert pipeline_runs(token_client) == before  # the pipeline never ran
    assert 'openflame_localize_requests_total{status="unauthorized"}' in token_client.get("/metrics").text


def _hs256() -> str:
    """An HMAC token keyed with the issuer's public key: the classic algorithm-confusion attack."""
    import jwt

    return jwt.encode({"aud": "lab", "exp": int(time.time()) + 60}, ORG_KEY.public_key.public_hex, algorithm="HS256")


def test_token_mode_settings_are_checked():
    with pytest.raises(ValueError, match="issuer_keys"):
        NodeSettings(access={"mode": "token"})
    with pytest.raises(ValueError, match="ed25519 public key"):
        NodeSettings(access={"mode": "token", "issuer_keys": ["zz"]})


def test_verify_token_clock_and_bearer_parsing():
    t = issue_token(ORG_KEY, "lab", issuer=ISSUER, ttl_s=60, now=1_000_000)
    keys = [ORG_KEY.public_key]
    assert verify_token(t, keys, audience="lab", now=1_000_050)["aud"] == "lab"
    assert verify_token(t, keys, audience="lab", now=1_000_080)  # within the 30 s leeway
    with pytest.raises(AccessDenied, match="expired"):
        verify_token(t, keys, audience="lab", now=1_000_091)
    with pytest.raises(AccessDenied, match="malformed"):
        bearer_token("Bearer a b")
    assert bearer_token("bearer  tok ") == "tok"


def test_access_token_vectors():
    """tests/vectors/access_tokens.json: a fixed-key token and the verdicts every implementation gives."""
    v = json.loads((VECTORS / "access_tokens.json").read_text())
    keys = [PublicKey(v["issuer_public_hex"])]
    for case in v["cases"]:
        kw = {"audience": case["audience"], "issuer": case.get("issuer"), "now": case["now"]}
        if case["expect"] == "ok":
            assert verify_token(case["token"], keys, **kw) == case["claims"], case["name"]
        else:
            with pytest.raises(AccessDenied) as e:
                verify_token(case["token"], keys, **kw)
            assert e.value.reason == case["expect"], case["name"]


def test_public_settings_without_token_need_no_issuer():
    assert NodeSettings().access.mode == "public"
    assert guess_intrinsics(4, 3)["width"] == 4


def test_the_token_lifetime_cap_is_a_node_setting(sacre_map):
    """Finding 17.10: JWTs had no maximum lifetime. A node that allows ten minutes refuses a
    one-hour token (401, too_long, no work) and lets a five-minute one through to the image
    checks (here: 422 for a body that is no image)."""
    s = NodeSettings(
        map=sacre_map,
        service_id="lab",
        access={
            "mode": "token",
            "issuer_keys": [ORG_KEY.public_key.public_hex],
            "issuer": ISSUER,
            "max_token_lifetime_s": 600,
        },
    )
    with TestClient(create_app(s)) as c:

        def send(ttl_s: float):
            token = issue_token(ORG_KEY, "lab", issuer=ISSUER, ttl_s=ttl_s)
            files = {"image": ("q.jpg", b"not an image", "image/jpeg"), "request": (None, "{}")}
            return c.post("/v1/localize", files=files, headers={"Authorization": f"Bearer {token}"})

        long = send(3600)
        assert long.status_code == 401 and long.json()["message"].startswith("too_long"), long.text
        assert send(300).status_code == 422
        assert pipeline_runs(c) == 0
    with pytest.raises(ValueError, match="max_token_lifetime_s"):
        NodeSettings(access={"mode": "token", "issuer_keys": [ORG_KEY.public_key.public_hex],
                             "max_token_lifetime_s": 1})  # fmt: skip
