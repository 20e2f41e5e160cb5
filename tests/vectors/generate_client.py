"""Client-side vectors generated from the Python SDK, for every other client (the TypeScript SDK
checks each case): geometry (Umeyama, robust rotation and point averages, headings), the selector
and the stitcher replayed event by event, and the client's checks (the whole manifest rejection
matrix, HTTP discovery rows, localization answers, the GeoPose check, coverage distances, policy).

Numbers come from numpy/LAPACK, whose last bits can differ between machines, so these files are
compared with a tolerance (``tests/protocol/test_client_vectors.py``), not byte for byte.
``python tests/vectors/generate.py`` writes them with the others.
"""

from __future__ import annotations

import json
import math
from types import SimpleNamespace
from typing import Any

import numpy as np

from openflame.client.fanout import Reply
from openflame.client.policy import Policy
from openflame.client.selector import Selector
from openflame.client.session import Session
from openflame.client.stitcher import FrameGraph, Stitcher
from openflame.protocol import coverage, covering, geometry, pose
from openflame.protocol.api import DiscoveredService as DiscoveryRow
from openflame.protocol.api import DiscoveryAnswer
from openflame.protocol.canonical import canonical_bytes
from openflame.protocol.dnssd import ServiceInstance, validate_service_id
from openflame.protocol.keys import KeySet
from openflame.protocol.localization import LocalizationResponse
from openflame.protocol.signing import (
    ManifestRejected,
    ManifestVerifier,
    MemoryVersionStore,
    manifest_digest,
    sign_manifest,
)
from openflame.protocol.timefmt import parse_time
from openflame.testbed.samples import fixed_key, room, sample_manifest

NOW = "2026-06-01T12:00:00Z"


def _rot(rng: np.random.Generator, max_angle: float = math.pi) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return geometry.so3_exp(axis * rng.uniform(0, max_angle))


def _mat(R: np.ndarray, t: np.ndarray) -> list[float]:
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    return M.reshape(-1).tolist()


def _sim3(T: geometry.Sim3 | None) -> dict | None:
    return None if T is None else {"R": T.R.reshape(-1).tolist(), "t": T.t.tolist(), "s": float(T.s)}


# ----------------------------------------------------------------------------- geometry


def geometry_vectors() -> dict:
    rng = np.random.default_rng(20261216)
    ume = []
    for name, scale, noise, planar in [
        ("rigid", 1.0, 0.0, False),
        ("similarity", 2.5, 0.0, False),
        ("noisy", 1.0, 0.05, False),
        ("planar", 0.7, 0.01, True),
    ]:
        x = rng.normal(size=(10, 3)) * 2
        if planar:
            x[:, 2] = 0.0
        R, t = _rot(rng), rng.normal(size=3) * 5
        y = scale * x @ R.T + t + rng.normal(size=x.shape) * noise
        ws = scale != 1.0
        T = geometry.umeyama(x, y, with_scale=ws)
        ume.append({"name": name, "x": x.tolist(), "y": y.tolist(), "with_scale": ws, "result": _sim3(T)})
    same = np.tile([1.0, 2.0, 0.5], (6, 1))
    try:
        geometry.umeyama(same, rng.normal(size=(6, 3)))
        raise AssertionError("coincident points must not align")
    except geometry.AlignmentError as e:
        ume.append(
            {
                "name": "coincident",
                "x": same.tolist(),
                "y": rng.normal(size=(6, 3)).tolist(),
                "with_scale": False,
                "error": str(e).split(":")[0],
            }
        )
    quat = []
    for name, n, outliers, zeros in [
        ("clean", 10, 0, 0),
        ("outliers", 12, 3, 2),
        ("two", 2, 0, 0),
        ("sparse", 8, 1, 5),
    ]:
        R0 = _rot(rng)
        Rs = np.array([_rot(rng, 0.03) @ R0 for _ in range(n)])
        for k in range(outliers):
            Rs[k] = _rot(rng) @ R0
        q = geometry.quat_from_matrix_batch(Rs)
        q[1::2] *= -1  # both signs of the same rotations
        w = rng.uniform(0.2, 1.0, size=n)
        w[n - zeros :] = 0.0
        m = geometry.huber_quat_mean(q[None], w[None])[0]
        quat.append({"name": name, "q": q.tolist(), "w": w.tolist(), "mean": m.tolist()})
    pts = []
    for name, n, outliers in [("clean", 10, 0), ("outliers", 12, 3), ("two", 2, 0)]:
        P = rng.normal(size=(n, 3)) * 0.05 + rng.normal(size=3)
        P[:outliers] += rng.normal(size=(outliers, 3)) * 5
        w = rng.uniform(0.2, 1.0, size=n)
        pts.append(
            {"name": name, "P": P.tolist(), "w": w.tolist(), "mean": geometry.huber_mean(P[None], w[None])[0].tolist()}
        )
    med = []
    for r, w in [([3.0, 1.0, 2.0, 5.0], [1.0, 1.0, 1.0, 1.0]), ([0.5, 0.1, 0.9, 0.3, 0.7], [0.0, 2.0, 1.0, 0.5, 0.0])]:
        med.append({"r": r, "w": w, "median": float(geometry.weighted_median(np.array([r]), np.array([w]))[0])})
    heads = []
    for name, n in [("one", 1), ("robust", 7)]:
        ut, us = rng.normal(size=3), rng.normal(size=3)
        ut /= np.linalg.norm(ut)
        us /= np.linalg.norm(us)
        Qt, Qs = geometry.frame_with_up(ut), geometry.frame_with_up(us)
        Rs = np.array([_rot(rng, 0.05) @ Qt @ geometry.rot_z(0.8) @ Qs.T for _ in range(n)])
        if n > 3:
            Rs[0] = Qt @ geometry.rot_z(2.5) @ Qs.T
        w = rng.uniform(0.5, 1.0, size=n)
        heads.append(
            {
                "name": name,
                "Rs": Rs.reshape(n, 9).tolist(),
                "up_target": ut.tolist(),
                "up_source": us.tolist(),
                "w": w.tolist(),
                "R": geometry.average_headings(Rs, ut, us, w).reshape(-1).tolist(),
            }
        )
    proj = []
    for _ in range(3):
        M = _rot(rng) + rng.normal(size=(3, 3)) * 0.3
        proj.append({"M": M.reshape(-1).tolist(), "R": geometry.project_to_so3(M).reshape(-1).tolist()})
    quats = []
    for R in [np.eye(3), _rot(rng), geometry.so3_exp(np.array([math.pi - 1e-9, 0.0, 0.0])), np.diag([-1.0, -1.0, 1.0])]:
        quats.append({"R": R.reshape(-1).tolist(), "q": geometry.quat_from_matrix_batch(R[None])[0].tolist()})
    return {
        "description": "geometry of the client (openflame.protocol.geometry): Umeyama (y = s R x + t; R row-major), "
        "robust rotation (quaternions [x, y, z, w]) and point averages with weights, weighted median, heading "
        "averages between gravity-aligned frames, nearest rotation, quaternion of a matrix",
        "umeyama": ume,
        "huber_quat_mean": quat,
        "huber_mean": pts,
        "weighted_median": med,
        "average_headings": heads,
        "project_to_so3": proj,
        "quat_from_matrix": quats,
    }


# ----------------------------------------------------------------------------- selector and stitcher


def _score(s) -> dict:
    return {
        "service_id": s.service_id,
        "status": s.status,
        "ate_m": s.ate_m,
        "pinned_ate_m": s.pinned_ate_m,
        "frames": s.frames,
        "scale": s.scale,
        "mean_confidence": s.mean_confidence,
        "fresh": s.fresh,
        "last_stamp": s.last_stamp,
        "left_out": s.left_out,
        "reason": s.reason,
    }


def _walk(rng: np.random.Generator, n: int, speed: float = 0.6) -> list[np.ndarray]:
    """Camera-to-VIO poses of a walk that turns slowly (enough motion to score)."""
    out, p, yaw = [], np.zeros(3), 0.0
    for _ in range(n):
        yaw += rng.normal() * 0.15
        p = p + speed * np.array([math.cos(yaw), math.sin(yaw), rng.normal() * 0.05])
        R = geometry.rot_z(yaw) @ np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
        out.append(_mat(R, p))
    return [np.array(T).reshape(4, 4) for T in out]


def _answer(rng, D: np.ndarray, X: geometry.Sim3, noise_m: float, noise_rad: float, bias=None) -> np.ndarray:
    """The camera-to-map pose a service answers: X applied to the VIO pose, with noise."""
    C = X.apply_pose(D)
    C[:3, :3] = geometry.so3_exp(rng.normal(size=3) * noise_rad) @ C[:3, :3]
    C[:3, 3] += rng.normal(size=3) * noise_m + (0 if bias is None else bias)
    return C


def selector_vectors() -> dict:
    rng = np.random.default_rng(20261217)
    scenarios = []
    # 1: honest metric, a liar whose answers drift away, a scale-free map, over 14 cycles
    walk = _walk(rng, 14)
    maps = {
        "honest": geometry.Sim3(_rot(rng), rng.normal(size=3) * 10, 1.0),
        "liar": geometry.Sim3(_rot(rng), rng.normal(size=3) * 10, 1.0),
        "scalefree": geometry.Sim3(_rot(rng), rng.normal(size=3) * 10, 2.0),
    }
    ev = []
    sel = Selector()
    for k, D in enumerate(walk):
        st = 100.0 + k
        sel.advance(st)
        ev.append({"op": "advance", "now": st})
        for sid, X in maps.items():
            bias = np.array([0.25 * k, 0.0, 0.0]) if sid == "liar" else None
            C = _answer(rng, D, X, 0.03, 0.01, bias)
            conf = 0.95 if sid == "liar" else 0.8
            metric = sid != "scalefree"
            sel.add(sid, st, D, C, conf, metric_scale=metric)
            ev.append(
                {
                    "op": "add",
                    "service_id": sid,
                    "stamp": st,
                    "vio": D.reshape(-1).tolist(),
                    "map": C.reshape(-1).tolist(),
                    "confidence": conf,
                    "metric_scale": metric,
                }
            )
        ev.append({"op": "check", "ranking": [_score(s) for s in sel.ranking()], "quarantined": sel.quarantined})
    scenarios.append({"name": "honest_liar_scalefree", "options": {}, "events": ev})
    # 2: one wrong first answer (low confidence) is left out; then the service goes silent (stale, horizon)
    walk = _walk(rng, 8)
    X = geometry.Sim3(_rot(rng), rng.normal(size=3) * 5, 1.0)
    ev, sel = [], Selector()
    for k, D in enumerate(walk):
        st = 10.0 + k
        sel.advance(st)
        ev.append({"op": "advance", "now": st})
        C = _answer(rng, D, X, 0.02, 0.005, np.array([1.5, -1.0, 0.3]) if k == 0 else None)
        conf = 0.2 if k == 0 else 0.9
        sel.add("door", st, D, C, conf)
        ev.append(
            {
                "op": "add",
                "service_id": "door",
                "stamp": st,
                "vio": D.reshape(-1).tolist(),
                "map": C.reshape(-1).tolist(),
                "confidence": conf,
                "metric_scale": True,
            }
        )
        ev.append({"op": "check", "ranking": [_score(s) for s in sel.ranking()], "quarantined": sel.quarantined})
    for now in (21.0, 40.0, 60.0):
        sel.advance(now)
        ev.append({"op": "advance", "now": now})
        ev.append({"op": "check", "ranking": [_score(s) for s in sel.ranking()], "quarantined": sel.quarantined})
    scenarios.append({"name": "trim_then_silent", "options": {}, "events": ev})
    # 3: a device that stands still is never scored; a small window and a strict rule
    ev, sel = [], Selector(window=5, quarantine=None, trim=False)
    D0 = walk[0]
    for k in range(6):
        st = 1.0 + k
        D = D0.copy()
        D[:3, 3] += rng.normal(size=3) * 0.005
        C = _answer(rng, D, X, 0.01, 0.002)
        sel.add("still", st, D, C, 0.7)
        ev.append(
            {
                "op": "add",
                "service_id": "still",
                "stamp": st,
                "vio": D.reshape(-1).tolist(),
                "map": C.reshape(-1).tolist(),
                "confidence": 0.7,
                "metric_scale": True,
            }
        )
        ev.append({"op": "check", "ranking": [_score(s) for s in sel.ranking()], "quarantined": sel.quarantined})
    scenarios.append({"name": "standing_still", "options": {"window": 5, "trim": False}, "events": ev})
    return {
        "description": "the selector replayed event by event (openflame.client.selector defaults unless 'options'): "
        "'add' one answer (4x4 row-major camera-to-VIO and camera-to-map poses), 'advance' the clock, 'check' the "
        "ranking and the quarantined services at that point",
        "scenarios": scenarios,
    }


def stitcher_vectors() -> dict:
    rng = np.random.default_rng(20261218)
    walk = _walk(rng, 16)
    up_a, up_b = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0])
    maps = {
        "a": (geometry.Sim3(geometry.rot_z(0.3), np.array([1.0, 2.0, 0.0]), 1.0), True, up_a),
        "b": (geometry.Sim3(geometry.rot_z(-1.1), np.array([-4.0, 0.5, 0.2]), 1.0), True, up_b),
        "c": (geometry.Sim3(_rot(rng), rng.normal(size=3), 0.5), False, None),
    }
    st = Stitcher()
    graph = FrameGraph(st)
    ev = []
    for k, D in enumerate(walk):
        for sid, (X, metric, up) in maps.items():
            if sid == "b" and k < 5:
                continue  # b comes later
            C = _answer(rng, D, X, 0.02, 0.004, np.array([0.0, 3.0, 0.0]) if (sid == "a" and k == 7) else None)
            st.add(sid, D, C, metric_scale=metric, map_up=up)
            ev.append(
                {
                    "op": "add",
                    "service_id": sid,
                    "vio": D.reshape(-1).tolist(),
                    "map": C.reshape(-1).tolist(),
                    "metric_scale": metric,
                    "map_up": None if up is None else up.tolist(),
                }
            )
        use = "a" if k < 9 else "b"
        linked = graph.use(use)
        app = graph.app_pose(D)
        ev.append(
            {
                "op": "check",
                "map_from_vio": {s: _sim3(st.map_from_vio(s)) for s in maps},
                "transform": {"a<-b": _sim3(st.transform("a", "b")), "a<-c": _sim3(st.transform("a", "c"))},
                "use": use,
                "linked": linked,
                "app_pose": None if app is None else app.reshape(-1).tolist(),
            }
        )
    return {
        "description": "the stitcher and frame graph replayed (openflame.client.stitcher defaults: window 30, "
        "half-life 3): 'add' one answer (4x4 row-major poses; map_up when gravity-aligned), 'check' each "
        "service's map-from-VIO "
        "(R row-major, t, s; null while unknown), the transforms a<-b (both gravity-aligned: heading only) and a<-c "
        "(Sim(3)), and the frame graph's app pose after use(service)",
        "events": ev,
    }


# ----------------------------------------------------------------------------- client checks


def manifest_matrix() -> list[dict]:
    """Every rejection reason of docs/protocol.md §9, and the accepting cases around them."""
    reg1, reg2, rogue = (fixed_key(f"openflame test registry key {i}") for i in (1, 2, 3))
    keys = KeySet()
    keys.add(reg1.public_key)
    keys.add(reg2.public_key)
    keyset = keys.to_dict()
    base = sample_manifest()
    body = base.to_dict()
    good = sign_manifest(base, [reg1])

    def doc_of(signed: dict, signers=(reg1,)) -> str:
        msg = canonical_bytes(signed)
        return canonical_bytes(
            {"signed": signed, "signatures": [{"keyid": k.keyid, "sig": k.sign(msg).hex()} for k in signers]}
        ).decode()

    def variant(**changes) -> dict:
        d = json.loads(json.dumps(body))
        for path, value in changes.items():
            node = d
            parts = path.split("__")
            for p in parts[:-1]:
                node = node[p]
            if value is _DELETE:
                del node[parts[-1]]
            else:
                node[parts[-1]] = value
        return d

    two = KeySet(threshold=2)
    two.add(reg1.public_key)
    two.add(reg2.public_key)
    expiring = KeySet()
    expiring.add(reg1.public_key, expires=parse_time("2026-06-01T00:00:00Z"))
    cases: list[dict[str, Any]] = [
        {"name": "valid", "document": good.decode()},
        {
            "name": "valid_two_signatures_threshold_two",
            "document": sign_manifest(base, [reg1, reg2]).decode(),
            "keyset": two.to_dict(),
        },
        {"name": "threshold_two_one_signature", "document": good.decode(), "keyset": two.to_dict()},
        {"name": "signing_key_expired", "document": good.decode(), "keyset": expiring.to_dict()},
        {"name": "rogue_key", "document": sign_manifest(base, [rogue]).decode()},
        {"name": "rogue_and_good", "document": sign_manifest(base, [rogue, reg1]).decode()},
        {
            "name": "tampered",
            "document": doc_of(variant(organization__name="Evil"), ()).replace(
                '"signatures":[]', '"signatures":' + json.dumps(json.loads(good)["signatures"], separators=(",", ":"))
            ),
        },
        {"name": "oversize", "document": doc_of({**body, "extensions": {"pad.example": "x" * 70000}})},
        {"name": "digest_mismatch", "document": good.decode(), "expected_sha256": "0" * 64},
        {"name": "digest_upper_case_dns", "document": good.decode(), "expected_sha256": manifest_digest(good).upper()},
        {"name": "not_json", "document": '{"signed": '},
        {"name": "duplicate_key", "document": good.decode().replace('{"signatures":', '{"signed":{},"signatures":', 1)},
        {"name": "nan", "document": good.decode().replace('"version":7', '"version":NaN')},
        {
            "name": "huge_integer",
            "document": good.decode().replace('"version":7', '"version":123456789012345678901234567890'),
        },
        {"name": "overflowing_float", "document": good.decode().replace('"version":7', '"version":1e400')},
        {"name": "extra_envelope_field", "document": good.decode()[:-1] + ',"x":1}'},
        {"name": "no_signatures", "document": canonical_bytes({"signed": body, "signatures": []}).decode()},
        {
            "name": "signature_upper_hex",
            "document": good.decode().replace(
                json.loads(good)["signatures"][0]["sig"], json.loads(good)["signatures"][0]["sig"].upper()
            ),
        },
        {"name": "not_utf8", "document_hex": (good[:-2] + b"\xff" + good[-2:]).hex()},
        {"name": "unknown_field", "document": doc_of(variant(color="red"))},
        {"name": "endpoint_outside_domain", "document": doc_of(variant(endpoint__url="https://vps.evil.org/"))},
        {
            "name": "bad_coverage",
            "document": doc_of(
                variant(
                    coverage__geometry={
                        "type": "Polygon",
                        "coordinates": [[[0, 0], [0.001, 0.001], [0.001, 0], [0, 0.001], [0, 0]]],
                    }
                )
            ),
        },
        {"name": "expires_before_issued", "document": doc_of(variant(expires="2026-05-01T00:00:00Z"))},
        {"name": "privacy_inconsistent", "document": doc_of(variant(privacy__retention_days=30))},
        {"name": "up_not_unit", "document": doc_of(variant(map__up={"x": 0.0, "y": 0.0, "z": 2.0}))},
        {"name": "up_against_anchor", "document": doc_of(variant(map__up={"x": 1.0, "y": 0.0, "z": 0.0}))},
        {"name": "up_agrees_with_anchor", "document": doc_of(variant(map__up={"x": 0.0, "y": 0.0, "z": 1.0}))},
        {
            "name": "geo_anchor_zero_quaternion",
            "document": doc_of(variant(map__geo_anchor__quaternion={"x": 0.0, "y": 0.0, "z": 0.0, "w": 0.0})),
        },
        {"name": "token_without_issuer", "document": doc_of(variant(access={"mode": "token"}))},
        {"name": "control_character_in_name", "document": doc_of(variant(organization__name="Lab\u0007A"))},
        {"name": "no_type_field", "document": doc_of(variant(_type=_DELETE))},
        {"name": "wrong_service", "document": good.decode(), "expected_service_id": "cmu-lab-b"},
        {"name": "wrong_registry", "document": doc_of(variant(registry="vps.other.org"))},
        {"name": "not_yet_valid", "document": doc_of(variant(issued="2026-06-01T12:06:00Z"))},
        {"name": "issued_within_skew", "document": doc_of(variant(issued="2026-06-01T12:04:00Z"))},
        {"name": "expired", "document": doc_of(variant(expires="2026-06-01T11:55:00Z"))},
        {"name": "expired_within_skew", "document": doc_of(variant(expires="2026-06-01T11:56:00Z"))},
        {"name": "rollback_older", "document": good.decode(), "stored": [8, "a" * 64]},
        {"name": "rollback_same_version_other_content", "document": good.decode(), "stored": [7, "b" * 64]},
        {"name": "same_version_same_content", "document": good.decode(), "stored": [7, manifest_digest(good)]},
        {"name": "newer_version", "document": good.decode(), "stored": [6, "c" * 64]},
    ]
    for c in cases:
        raw = bytes.fromhex(c["document_hex"]) if "document_hex" in c else c["document"].encode()
        store = MemoryVersionStore()
        if c.get("stored"):
            store.put("cmu-lab-a", *c["stored"])
        ks = KeySet.from_dict(c.get("keyset", keyset))
        v = ManifestVerifier(ks, registry="vps.example.org", versions=store, clock=lambda: parse_time(NOW))
        c.setdefault("expected_sha256", manifest_digest(raw))
        c.setdefault("expected_service_id", "cmu-lab-a")
        c.setdefault("keyset", keyset)
        try:
            out = v.verify(raw, expected_sha256=c["expected_sha256"], expected_service_id=c["expected_service_id"])
            c["result"] = "ok"
            c["stored_after"] = [out.manifest.version, out.digest]
        except ManifestRejected as e:
            c["result"] = e.reason
    return cases


class _Delete:
    pass


_DELETE = _Delete()


def discovery_answers() -> list[dict]:
    row = {
        "service_id": "lab-a",
        "organization": "cmu.edu",
        "manifest_url": "https://r.example.org/v1/manifests/lab-a",
        "manifest_sha256": "ab" * 32,
        "manifest_version": 3,
        "host": "vps.cmu.edu",
        "port": 443,
    }
    bodies = {
        "ok": {"method": "cells", "precision": 7, "query_cells": 12, "truncated": False, "services": [row]},
        "rows_each_on_their_own": {
            "method": "spatial",
            "precision": 7,
            "query_cells": 0,
            "truncated": True,
            "services": [
                row,
                {**row, "service_id": "Bad_Id"},
                {**row, "service_id": "lab-b", "manifest_sha256": None},
                {**row, "service_id": "lab-c", "port": 0},
                {**row, "service_id": "lab-d", "manifest_url": "ftp://x/y"},
                {**row, "service_id": "lab-e", "host": "localhost"},
                "not an object",
                {**row, "service_id": "lab-f", "extra": 1},
                {k: v for k, v in row.items() if k != "host"},
            ],
        },
        "bad_method": {"method": "guess", "precision": 7, "query_cells": 1, "services": []},
        "services_not_a_list": {"method": "cells", "precision": 7, "query_cells": 1, "services": {}},
    }
    out = []
    for name, body in bodies.items():
        raw = json.dumps(body)
        case: dict[str, Any] = {"name": name, "body": raw}
        try:
            ans = DiscoveryAnswer.model_validate_json(raw)
        except Exception:
            case["answer"] = "refused"
            out.append(case)
            continue
        case["answer"] = "ok"
        case["truncated"] = ans.truncated
        rows = []
        for r in ans.services:
            try:
                d = DiscoveryRow.model_validate(r)
                if not d.manifest_sha256:
                    raise ValueError("no manifest_sha256")
                validate_service_id(d.service_id)
                ServiceInstance(d.service_id, d.host, d.port, d.manifest_url, d.manifest_sha256, d.manifest_version)
                rows.append({"kept": d.service_id})
            except ValueError:
                rows.append(
                    {"dropped": str(r.get("service_id", "?")) if isinstance(r, dict) else "?", "reason": "bad_records"}
                )
        case["rows"] = rows
        out.append(case)
    return out


def localization_answers() -> list[dict]:
    pose_w = {
        "frame_id": "m",
        "convention": "camera_to_map",
        "camera_axes": "opencv",
        "position": {"x": 1.0, "y": 2.0, "z": 3.0},
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
    }
    ok = {
        "status": "ok",
        "service_id": "lab-a",
        "request_id": "r",
        "timestamp": 1.5,
        "pose": pose_w,
        "confidence": {"value": 0.9, "method": "inlier-calibrated"},
        "inliers": {"num_inliers": 300, "num_matches": 500},
        "timings_ms": {"total": 40.0},
    }
    bodies = {
        "ok": ok,
        "ok_with_geopose": {
            **ok,
            "geopose": {
                "position": {"lat": 40.0, "lon": -79.0, "h": 1.0},
                "quaternion": {"x": 0, "y": 0, "z": 0, "w": 1},
            },
        },
        "failed": {"status": "failed", "message": "no pose"},
        # A pose the node does not stand behind: parsed, carried, never used as an ok answer.
        "uncertain": {
            **ok,
            "status": "uncertain",
            "confidence": {"value": 0.18, "method": "inlier-logistic"},
            "message": "confidence 0.18 (inlier-logistic) is below this node's floor of 0.50",
        },
        "uncertain_without_pose": {"status": "uncertain", "message": "x"},
        "ok_without_pose": {k: v for k, v in ok.items() if k != "pose"},
        "failed_with_pose": {"status": "failed", "pose": pose_w},
        "unknown_field": {**ok, "vio_prior": {}},
        "confidence_above_one": {**ok, "confidence": {"value": 1.5, "method": "x"}},
        "bad_status": {**ok, "status": "great"},
        "zero_geopose_quaternion": {
            **ok,
            "geopose": {
                "position": {"lat": 40.0, "lon": -79.0, "h": 1.0},
                "quaternion": {"x": 0, "y": 0, "z": 0, "w": 0},
            },
        },
        "latitude_out_of_range": {
            **ok,
            "geopose": {
                "position": {"lat": 91.0, "lon": -79.0, "h": 1.0},
                "quaternion": {"x": 0, "y": 0, "z": 0, "w": 1},
            },
        },
        "opengl_axes": {**ok, "pose": {**pose_w, "camera_axes": "opengl"}},
        "unknown_axes": {**ok, "pose": {**pose_w, "camera_axes": "unity"}},
        "negative_inliers": {**ok, "inliers": {"num_inliers": -1, "num_matches": 5}},
    }
    out = []
    for name, b in bodies.items():
        try:
            LocalizationResponse.model_validate_json(json.dumps(b))
            verdict = "ok"
        except ValueError:
            verdict = "invalid"
        out.append({"name": name, "body": json.dumps(b), "result": verdict})
    return out


def geopose_checks() -> list[dict]:
    rng = np.random.default_rng(20261219)
    anchor = pose.GeoPose.model_validate(sample_manifest().map.geo_anchor.model_dump())
    out = []
    for name, dt, dang in [
        ("agrees", 0.0, 0.0),
        ("within", 0.06, 0.3),
        ("position_off", 0.3, 0.0),
        ("rotation_off", 0.0, 1.0),
    ]:
        R, t = _rot(rng), rng.normal(size=3) * 5
        p = pose.RigidPose(R, t, "opencv")
        g = pose.map_pose_to_geopose(
            pose.RigidPose(
                geometry.so3_exp(np.array([0.0, 0.0, math.radians(dang)])) @ R, t + np.array([dt, 0.0, 0.0])
            ),
            anchor,
        )
        wire = p.to_wire("m").model_dump()
        resp = LocalizationResponse.model_validate(
            {"status": "ok", "pose": wire, "confidence": {"value": 0.9, "method": "x"}, "geopose": g.model_dump()}
        )
        svc = SimpleNamespace(manifest=sample_manifest())
        fake = SimpleNamespace(services={"cmu-lab-a": svc}, geopose_tolerance_m=0.1, geopose_tolerance_deg=0.5)
        rep = Session._check_geopose(fake, Reply("cmu-lab-a", resp, None, 1.0))  # type: ignore[arg-type]
        out.append(
            {
                "name": name,
                "anchor": anchor.model_dump(),
                "pose": wire,
                "geopose": g.model_dump(),
                "kept": rep.ok,
                "error": rep.error,
            }
        )
    return out


def coverage_distances() -> list[dict]:
    shapes = {
        "room": room(-79.94360, 40.44330, 12, 10),
        "with_hole": {
            "type": "Polygon",
            "coordinates": [
                [
                    [-79.9450, 40.4420],
                    [-79.9420, 40.4420],
                    [-79.9420, 40.4440],
                    [-79.9450, 40.4440],
                    [-79.9450, 40.4420],
                ],
                [
                    [-79.9440, 40.4425],
                    [-79.9430, 40.4425],
                    [-79.9430, 40.4435],
                    [-79.9440, 40.4435],
                    [-79.9440, 40.4425],
                ],
            ],
        },
        "antimeridian": {
            "type": "MultiPolygon",
            "coordinates": [
                [
                    [
                        [179.9990, -16.5000],
                        [180.0, -16.5000],
                        [180.0, -16.4990],
                        [179.9990, -16.4990],
                        [179.9990, -16.5000],
                    ]
                ],
                [
                    [
                        [-180.0, -16.5000],
                        [-179.9990, -16.5000],
                        [-179.9990, -16.4990],
                        [-180.0, -16.4990],
                        [-180.0, -16.5000],
                    ]
                ],
            ],
        },
    }
    points = {
        "room": [
            (40.44335, -79.94355, 5.0),
            (40.4434, -79.9434, 5.0),
            (40.4450, -79.9436, 100.0),
            (40.4450, -79.9436, 200.0),
        ],
        "with_hole": [(40.4430, -79.9435, 1.0), (40.4430, -79.9445, 1.0), (40.4410, -79.9435, 30.0)],
        "antimeridian": [(-16.4995, 179.9995, 1.0), (-16.4995, -179.9995, 1.0), (-16.4995, 179.9980, 100.0)],
    }
    out = []
    for name, g in shapes.items():
        geom = coverage.parse_coverage(g)
        for lat, lon, r in points[name]:
            out.append(
                {
                    "name": name,
                    "geometry": g,
                    "lat": lat,
                    "lon": lon,
                    "radius_m": r,
                    "distance_m": covering.coverage_distance_m(geom, lat, lon),
                    "meets": covering.coverage_meets_circle(geom, lat, lon, r),
                }
            )
    return out


def policy_cases() -> list[dict]:
    cands = ["lab-a", "lab-b", "lab-c", "lab-d", "lab-e"]
    out = []
    for opts in [
        {},
        {"allowed_tlds": ["edu"]},
        {"denied_tlds": ["org"]},
        {"denied_domains": ["evil.edu"]},
        {"allowed_domains": ["cmu.edu"], "quarantined": ["lab-b"]},
        {"max_services_per_cycle": 2, "subset": "nearest"},
        {"max_services_per_cycle": 4},
        {"https_only": False, "denied_tlds": ["org"]},
    ]:
        p = Policy(**{k: (set(v) if isinstance(v, list) else v) for k, v in opts.items()})
        checks = []
        for sid, dom, host, scheme in [
            ("lab-a", "cmu.edu", "vps.cs.cmu.edu", "https"),
            ("lab-b", "cmu.edu", "vps.cmu.edu", "https"),
            ("lab-c", "evil.edu", "x.evil.edu", "https"),
            ("lab-d", "example.org", "vps.example.org", "https"),
            ("lab-e", "cmu.edu", "vps.evil.org", "https"),
            ("lab-f", "cmu.edu", "vps.cmu.edu", "http"),
            ("lab-g", "cmu.edu", "127.0.0.1", "http"),
            ("lab-h", "cmu.edu", "localhost", "http"),
            ("lab-i", "cmu.edu", "[::1]", "http"),
            ("lab-j", "example.org", "vps.example.org", "http"),
        ]:
            checks.append(
                {
                    "service_id": sid,
                    "domain": dom,
                    "host": host,
                    "scheme": scheme,
                    "result": p.check(sid, dom, host, scheme),
                }
            )
        trust = {"lab-c": 0.2, "lab-a": 0.05, "lab-e": 0.4}
        dist = {"lab-a": 30.0, "lab-b": 3.0, "lab-d": 12.0}
        out.append(
            {
                "options": opts,
                "checks": checks,
                "trust": trust,
                "distance_m": dist,
                "chosen": p.choose(cands, trust=trust, distance_m=dist),
            }
        )
    return out


def checks_vectors() -> dict:
    return {
        "description": "the client's checks: the manifest rejection matrix of §9 (keyset, now, clock skew 300 s, "
        "'stored' = (version, digest) held before; result 'ok' or the reason), HTTP discovery answers (§15; each row "
        "kept or dropped on its own), localization answers (§11), the GeoPose check of an answer against the signed "
        "anchor (0.1 m / 0.5 deg), coverage distances on the local plane and the circle filter (§5), and the policy",
        "now": NOW,
        "manifests": manifest_matrix(),
        "discovery_answers": discovery_answers(),
        "localization_answers": localization_answers(),
        "geopose_checks": geopose_checks(),
        "coverage_distances": coverage_distances(),
        "policy": policy_cases(),
    }


def manifest_url_vectors() -> dict:
    """The manifest-URL rule (docs/protocol.md §12), case by case, each verdict written by hand from
    the rule (not computed by an implementation): both clients are checked against these."""
    R, B, M = "https://r.example", "https://r.example/openflame", "/v1/manifests/lab-a"
    cases = [
        (R, "https://r.example/v1/manifests/lab-a", True, "the plain case"),
        (R, "https://r.example:443/v1/manifests/lab-a", True, "3: the default port written out"),
        ("https://r.example:443", "https://r.example/v1/manifests/lab-a", True, "3: the default port in the base"),
        (R, "HTTPS://R.EXAMPLE/v1/manifests/lab-a", True, "3: scheme and host compare case-insensitively"),
        (R, "https://r.example/v1/manifests/lab.a_b~c-9", True, "4: unreserved characters"),
        (R, "https://r.example:8443/v1/manifests/lab-a", False, "3: another port"),
        (R, "http://r.example/v1/manifests/lab-a", False, "3: another scheme"),
        (R, "http://r.example:443/v1/manifests/lab-a", False, "3: another scheme on the same port"),
        (R, "ftp://r.example/v1/manifests/lab-a", False, "1: not http(s)"),
        (R, "https://r.example.evil/v1/manifests/lab-a", False, "3: another host"),
        (R, "https://r.example./v1/manifests/lab-a", False, "3: a host written differently (trailing dot)"),
        (R, "https://r.example:/v1/manifests/lab-a", False, "3: an empty port"),
        (R, "https://r.example:0443/v1/manifests/lab-a", False, "3: a port with a leading zero"),
        (R, "https://r.example:65536/v1/manifests/lab-a", False, "3: a port past 65535"),
        (R, "https://user@r.example/v1/manifests/lab-a", False, "2: user-info"),
        (R, "https://r.example@evil.example" + M, False, "2: user-info naming the registry, another host"),
        (R, "https://r.example:443@evil.example/v1/manifests/lab-a", False, "2: user-info with a port"),
        (R, "https://r.example/V1/manifests/lab-a", False, "4: the path compares case-sensitively"),
        (R, "https://r.example/v1/manifests/../v1/keys", False, "4: a dot segment leaving /v1/manifests/"),
        (R, "https://r.example/v1/manifests/../manifests/lab-a", False, "4: a dot segment that comes back"),
        (R, "https://r.example/v1/manifests/./lab-a", False, "4: a dot segment"),
        (R, "https://r.example/v1/manifests/..", False, "4: the segment '..'"),
        (R, "https://r.example/v1/manifests/.", False, "4: the segment '.'"),
        (R, "https://r.example/v1/x/../manifests/lab-a", False, "4: a dot segment before the prefix"),
        (R, "https://r.example/v1/manifests/%2e%2e/keys", False, "4: percent-encoded dots"),
        (R, "https://r.example/v1/manifests/%2E%2E", False, "4: percent-encoded dots, upper case"),
        (R, "https://r.example/v1/manifests/lab%2Da", False, "4: percent-encoding of an unreserved character"),
        (R, "https://r.example/v1/manifests/a%2fb", False, "4: a percent-encoded slash"),
        (R, "https://r.example/v1%2fmanifests/lab-a", False, "4: a percent-encoded slash in the prefix"),
        (R, "https://r.example/v1/manifests/lab-a/extra", False, "4: more than one segment"),
        (R, "https://r.example/v1/manifests//lab-a", False, "4: an empty segment"),
        (R, "https://r.example/v1/manifests/", False, "4: no segment"),
        (R, "https://r.example", False, "4: no path"),
        (R, "https://r.example/v1/manifests\\lab-a", False, "4: a backslash"),
        (R, "https://r.example/v1/manifests/lab-a?x=1", False, "2: a query"),
        (R, "https://r.example/v1/manifests/lab-a?", False, "2: an empty query"),
        (R, "https://r.example/v1/manifests/lab-a#top", False, "2: a fragment"),
        (R, "https://r.example/v1/manifests/lab a", False, "1: a space"),
        (R, "https://r.example/v1/manifests/l\u00e4b", False, "1: not ASCII"),
        (R, " https://r.example/v1/manifests/lab-a", False, "1: a leading space"),
        (R, "//r.example/v1/manifests/lab-a", False, "1: no scheme"),
        (B + "/", B + M, True, "4: the base's path, its trailing slash dropped"),
        (B, R + M, False, "4: outside the base's path"),
        (B, B + "/.." + M, False, "4: a dot segment out of the base's path"),
        (B, B + "x" + M, False, "4: a path that only starts like the base's"),
        ("http://127.0.0.1:8080", "http://127.0.0.1:8080/v1/manifests/lab-a", True, "3: a loopback registry"),
        ("http://127.0.0.1:8080", "http://127.0.0.1/v1/manifests/lab-a", False, "3: port 80 is not 8080"),
        ("http://localhost", "http://localhost:80/v1/manifests/lab-a", True, "3: http's default port written out"),
        ("http://[::1]:8080", "http://[::1]:8080/v1/manifests/lab-a", True, "3: an IPv6 literal"),
        ("http://[::1]:8080", "http://[0::1]:8080/v1/manifests/lab-a", False, "3: an IPv6 literal written differently"),
        (R + "/a/../b", R + "/a/../b" + M, False, "4: a base path with a dot segment"),
        ("https://r.example/?x=1", "https://r.example/v1/manifests/lab-a", False, "2: a base with a query"),
        ("https://u@r.example", "https://u@r.example/v1/manifests/lab-a", False, "2: user-info in the base"),
    ]
    return {
        "description": "the manifest-URL rule of docs/protocol.md §12: may the client fetch 'url' for the registry "
        "whose public base URL is 'base'? 'ok' and the clause of the rule that decides ('why'); verdicts written "
        "by hand from the rule, so an implementation that follows its URL parser fails",
        "cases": [{"base": b, "url": u, "ok": ok, "why": why} for b, u, ok, why in cases],
    }


def _rotating(stamps: np.ndarray, rng: np.random.Generator, noise_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Positions and [x, y, z, w] quaternions of a camera that turns and walks (a smooth path)."""
    from openflame.protocol.pose import matrix_to_quat

    qs, ps = [], []
    for t in stamps:
        yaw, pitch, roll = 0.9 * math.sin(0.7 * t), 0.3 * math.sin(1.3 * t + 0.4), 0.2 * math.sin(2.1 * t)
        cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
        cr, sr = math.cos(roll), math.sin(roll)
        Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        R = Rz @ Ry @ Rx
        if noise_rad:
            R = R @ _rot(rng, noise_rad)
        qs.append(matrix_to_quat(R))
        ps.append([0.6 * t, 0.3 * math.sin(t), 1.5 + 0.05 * math.cos(2 * t)])
    return np.array(ps), np.array(qs)


def timing_vectors() -> dict:
    """PoseBuffer and the time-offset estimate (openflame.client.timing), for other clients."""
    from openflame.client.timing import PoseBuffer, estimate_time_offset
    from openflame.client.trajectory import Trajectory
    from openflame.protocol.pose import quat_to_matrix

    rng = np.random.default_rng(30)
    offsets = []
    for name, offset, ref_hz, est_hz, noise in [
        ("est 30 Hz, ref 50 Hz, est ahead 37 ms", 0.037, 50.0, 30.0, 0.0),
        ("est 60 Hz, ref 20 Hz, est behind 120 ms, noisy", -0.120, 20.0, 60.0, 0.002),
        ("same rate, no offset", 0.0, 30.0, 30.0, 0.001),
    ]:
        t_ref = np.arange(0.0, 5.0, 1.0 / ref_hz)
        t_est = np.arange(0.3, 4.5, 1.0 / est_hz) + offset  # est pose stamped t belongs to ref time t - offset
        p_ref, q_ref = _rotating(t_ref, rng)
        p_est, q_est = _rotating(t_est - offset, rng, noise)
        ref, est = Trajectory(t_ref, p_ref, q_ref), Trajectory(t_est, p_est, q_est)
        r = estimate_time_offset(ref, est)
        offsets.append(
            {
                "name": name,
                "ref": {"stamps": t_ref.tolist(), "quats_xyzw": q_ref.tolist()},
                "est": {"stamps": t_est.tolist(), "quats_xyzw": q_est.tolist()},
                "true_offset_s": offset,
                "result": {"offset_s": r.offset_s, "residual_deg": r.residual_deg, "samples": r.samples},
            }
        )
    for name, t_est, still in [
        ("too few poses", np.arange(0.0, 0.2, 0.05), False),
        ("no shared time", np.arange(20.0, 25.0, 0.05), False),
        ("turns too little", np.arange(0.0, 4.0, 0.05), True),
    ]:
        t_ref = np.arange(0.0, 4.0, 0.02)
        p_ref, q_ref = _rotating(t_ref, rng)
        if still:
            q_ref = np.tile([0.0, 0.0, 0.0, 1.0], (len(t_ref), 1))
            q_e = np.tile([0.0, 0.0, 0.0, 1.0], (len(t_est), 1))
        else:
            q_e = _rotating(t_est, rng)[1]
        try:
            estimate_time_offset(Trajectory(t_ref, p_ref, q_ref), Trajectory(t_est, np.zeros((len(t_est), 3)), q_e))
            raise AssertionError(name)
        except ValueError as e:
            offsets.append(
                {
                    "name": name,
                    "ref": {"stamps": t_ref.tolist(), "quats_xyzw": q_ref.tolist()},
                    "est": {"stamps": t_est.tolist(), "quats_xyzw": q_e.tolist()},
                    "error": str(e),
                }
            )
    # PoseBuffer: VIO poses at 30 Hz, queried at camera times with an offset
    t = np.arange(0.0, 3.0, 1.0 / 30.0)
    p, q = _rotating(t, rng)
    poses = []
    for k in range(len(t)):
        T = np.eye(4)
        T[:3, :3] = quat_to_matrix(q[k])
        T[:3, 3] = p[k]
        poses.append(T)
    buffers = []
    for offset_s, keep_s in [(0.0, 5.0), (0.045, 5.0), (-0.02, 1.0)]:
        b = PoseBuffer(offset_s, keep_s)
        for k in range(len(t)):
            b.add(float(t[k]), poses[k])
        queries = []
        for ft in [-0.5, 0.0, 0.004, 0.5, 1.23456, 2.0 - offset_s, 2.95, 2.99, 3.5, float(t[-1] - offset_s)]:
            at = b.at(ft)
            queries.append({"frame_time": ft, "pose": None if at is None else at.reshape(-1).tolist()})
        buffers.append({"offset_s": offset_s, "keep_s": keep_s, "queries": queries})
    return {
        "description": "openflame.client.timing: the constant clock offset of an estimate against a reference "
        "from the angles turned over 0.2 s (grid of 5 ms over +-0.5 s, then golden section; est's pose stamped t "
        "belongs to ref time t - offset_s), the cases it refuses (the message), and PoseBuffer: VIO poses "
        "(4x4 camera-to-VIO, row-major) added at 'stamps', queried at frame_time + offset_s (null: outside)",
        "offsets": offsets,
        "pose_buffer": {"stamps": t.tolist(), "poses": [T.reshape(-1).tolist() for T in poses], "buffers": buffers},
    }


def build_client() -> dict[str, dict]:
    return {
        "client_geometry.json": geometry_vectors(),
        "client_selector.json": selector_vectors(),
        "client_stitcher.json": stitcher_vectors(),
        "client_checks.json": checks_vectors(),
        "manifest_urls.json": manifest_url_vectors(),
        "client_timing.json": timing_vectors(),
    }
