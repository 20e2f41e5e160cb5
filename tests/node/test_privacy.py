"""Privacy: query images are kept only when the retention policy says so, and then no longer than it says."""

from __future__ import annotations

import json
import os
import time

import pytest
from fastapi.testclient import TestClient

from openflame.node.config import NodeSettings, PrivacySettings
from openflame.node.privacy import QueryStore, manifest_policy
from openflame.node.server import create_app

from .conftest import SACRE, need
from .helpers import good_request

QUERY = SACRE / "mapping" / "17295357_9106075285.jpg"


def post(client, data, request_for=None):
    req = good_request(request_for or data)
    return client.post(
        "/v1/localize", files={"image": ("q.jpg", data, "image/jpeg"), "request": (None, json.dumps(req))}
    )


def files(d):
    return sorted(p for p in d.rglob("*") if p.is_file()) if d.exists() else []


def test_default_policy_stores_nothing(sacre_map, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # anything written relative to the working directory would show here
    s = NodeSettings(map=sacre_map, estimate_focal_length=True)
    assert manifest_policy(s.privacy).model_dump() == {"stores_images": False, "retention_days": 0}
    with TestClient(create_app(s)) as c:
        assert post(c, need(QUERY).read_bytes()).json()["status"] == "ok"
        assert c.get("/health").json()["privacy"] == {"stores_images": False, "retention_days": 0}
    assert files(tmp_path) == []


def test_retention_policy_keeps_queries_and_deletes_old_ones(sacre_map, tmp_path):
    store_dir = tmp_path / "kept"
    s = NodeSettings(map=sacre_map, estimate_focal_length=True, privacy={"retention_days": 2, "store_dir": store_dir})
    assert manifest_policy(s.privacy).model_dump() == {"stores_images": True, "retention_days": 2}
    # An old file from an earlier run: the start-up sweep deletes it.
    old = store_dir / "2020-01-01" / "old.jpg"
    old.parent.mkdir(parents=True)
    old.write_bytes(b"x")
    os.utime(old, (time.time() - 3 * 86400,) * 2)
    data = need(QUERY).read_bytes()
    with TestClient(create_app(s)) as c:
        assert not old.exists() and not old.parent.exists()
        assert post(c, data).json()["status"] == "ok"
        # An undecodable upload is refused and not kept.
        assert post(c, b"not an image", request_for=data).status_code == 422
    kept = [p for p in files(store_dir) if p.suffix == ".jpg"]
    assert len(kept) == 1 and kept[0].read_bytes() == data
    assert kept[0].with_suffix(".request_id").read_text() == "r1"
    # People's photos: readable by the node's user only, and no temporary file left beside them.
    assert kept[0].stat().st_mode & 0o777 == 0o600 and kept[0].parent.stat().st_mode & 0o777 == 0o700
    assert kept[0].with_suffix(".request_id").stat().st_mode & 0o777 == 0o600
    assert store_dir.stat().st_mode & 0o777 == 0o700
    assert not [p for p in files(store_dir) if p.name.endswith(".tmp")]
    # Retention honoured: a file older than 2 days goes at the next sweep, a newer one stays.
    store = QueryStore(PrivacySettings(retention_days=2, store_dir=store_dir))
    os.utime(kept[0], (time.time() - 2.5 * 86400,) * 2)
    fresh = store.store(data)
    assert store.sweep() == 1 and not kept[0].exists() and fresh.exists()


def test_retention_needs_a_directory():
    with pytest.raises(ValueError, match="store_dir"):
        NodeSettings(privacy={"retention_days": 1})
