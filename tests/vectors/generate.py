"""Build the protocol test vectors (JSON) that every OpenFLAME implementation must pass.

Run ``python tests/vectors/generate.py`` after a deliberate change to the protocol; the
test ``test_vectors_are_current`` fails while the committed files differ from what this
builds. Hand-entered vectors from the RFCs (8785, 8032) and the geohash literature live in
``independent.json`` and are not generated.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from openflame.protocol import coverage, covering, dnssd, geocell, pose
from openflame.protocol.canonical import canonical_bytes
from openflame.protocol.keys import KeySet
from openflame.protocol.signing import manifest_digest, sign_manifest
from openflame.testbed.samples import fixed_key, room, sample_manifest

HERE = Path(__file__).resolve().parent
#: The fixed "now" for manifest vectors.
NOW = "2026-06-01T12:00:00Z"


def geocell_vectors() -> dict:
    points = [
        (40.44330, -79.94360),
        (-33.85678, 151.21530),
        (0.0, 0.0),
        (89.99999, 179.99999),
        (-89.99999, -179.99999),
        (51.50072, -0.12462),
        (35.65858, 139.74544),
    ]
    apex = "vps.example.org"
    out = []
    for lat, lon in points:
        for p in (1, 5, 7, 9, 12):
            c = geocell.encode(lat, lon, p)
            b = geocell.bounds(c)
            out.append(
                {
                    "lat": lat,
                    "lon": lon,
                    "precision": p,
                    "cell": c,
                    "apex": apex,
                    "name": geocell.cell_to_name(c, apex),
                    "bounds": [b.min_lat, b.min_lon, b.max_lat, b.max_lon],
                }
            )
    bad = [
        {"name": "7.u.r.5.r.d.other.org", "apex": apex, "error": "not under the apex"},
        {"name": "7u.r.5.r.d.vps.example.org", "apex": apex, "error": "one geohash character"},
        {"name": "a.r.d.vps.example.org", "apex": apex, "error": "outside the geohash alphabet"},
    ]
    return {
        "description": "geohash cells <-> DNS names: one label per character, deepest first",
        "cells": out,
        "bad_names": bad,
    }


def query_vectors() -> dict:
    cases = []
    for lat, lon in [(40.44330, -79.94360), (-33.85678, 151.21530), (0.0, 179.9995), (64.1466, -21.9426)]:
        for r in (0.0, 5.0, 30.0, 100.0, 500.0):
            plan = covering.query_cells(lat, lon, r)
            cases.append(
                {
                    "lat": lat,
                    "lon": lon,
                    "radius_m": r,
                    "precision": plan.precision,
                    "max_cells": covering.DEFAULT_MAX_QUERY_CELLS,
                    "cells": list(plan.cells),
                    "ancestors": list(plan.ancestors),
                }
            )
    errors = [
        {"lat": 89.999, "lon": 0.0, "radius_m": 100.0, "precision": 7, "max_cells": 256, "error": "QueryTooLarge"},
        {"lat": 40.0, "lon": -79.0, "radius_m": 6000.0, "precision": 7, "max_cells": 256, "error": "QueryTooLarge"},
    ]
    return {
        "description": "query cells for a fix: cells at the precision within the effective radius, "
        "plus all their ancestors (sorted, shortest first)",
        "effective_radius": {
            "relative_margin": covering.RADIUS_MARGIN_REL,
            "absolute_margin_m": covering.RADIUS_MARGIN_ABS_M,
            "earth_radius_m": covering.EARTH_RADIUS_M,
        },
        "cases": cases,
        "errors": errors,
    }


def covering_vectors() -> dict:
    polys = {
        "room_3m": room(-79.94360, 40.44330, 3, 3),
        "building_100m": room(-79.94500, 40.44300, 100, 80),
        "campus_1km": room(-79.95000, 40.44000, 1000, 1000),
        "district_5km": room(-79.98000, 40.42000, 5000, 5000),
        "near_pole_room": room(10.0, 89.9, 10, 10),
        "antimeridian_cut": {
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
    cases = []
    for name, g in polys.items():
        geom = coverage.parse_coverage(g)
        cov = covering.cover_polygon(geom)
        cases.append(
            {
                "name": name,
                "geometry": g,
                "precision": covering.DEFAULT_PRECISION,
                "max_cells": covering.DEFAULT_MAX_PUBLISH_CELLS,
                "result_precision": cov.precision,
                "cells": list(cov.cells),
            }
        )
    bad = [
        {
            "name": "self_intersecting",
            "error": "Self-intersection",
            "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [0.001, 0.001], [0.001, 0], [0, 0.001], [0, 0]]]},
        },
        {
            "name": "not_closed",
            "error": "not closed",
            "geometry": {
                "type": "Polygon",
                "coordinates": [[[0, 0], [0.001, 0], [0.001, 0.001], [0, 0.001], [0, 0.0001]]],
            },
        },
        {
            "name": "uncut_antimeridian",
            "error": "antimeridian",
            "geometry": {
                "type": "Polygon",
                "coordinates": [[[179.999, 0], [-179.999, 0], [-179.999, 0.001], [179.999, 0.001], [179.999, 0]]],
            },
        },
        {
            "name": "latitude_out_of_range",
            "error": "latitude",
            "geometry": {
                "type": "Polygon",
                "coordinates": [[[0, 89.9], [0.1, 89.9], [0.1, 90.1], [0, 90.1], [0, 89.9]]],
            },
        },
        {
            "name": "zero_area",
            "error": "not a valid polygon",
            "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [0.001, 0], [0.002, 0], [0, 0]]]},
        },
        {
            "name": "point_not_polygon",
            "error": "Polygon or MultiPolygon",
            "geometry": {"type": "Point", "coordinates": [0, 0]},
        },
    ]
    for b in bad:
        try:
            coverage.parse_coverage(b["geometry"])
        except coverage.CoverageError as e:
            assert b["error"].lower() in str(e).lower(), (b["name"], str(e))
        else:
            raise AssertionError(f"{b['name']} should be rejected")
    return {
        "description": "publication coverings: cells at the precision meeting the polygon, "
        "coarsened while over max_cells; and coverages that must be rejected",
        "cases": cases,
        "invalid": bad,
    }


def manifest_vectors() -> dict:
    reg1, reg2, rogue = (fixed_key(f"openflame test registry key {i}") for i in (1, 2, 3))
    keyset = KeySet()
    keyset.add(reg1.public_key)
    keyset.add(reg2.public_key)
    m = sample_manifest()
    body = m.to_dict()
    doc = sign_manifest(m, [reg1])
    sig = json.loads(doc)["signatures"][0]["sig"]
    env = json.loads(doc)
    tampered = json.loads(doc)
    tampered["signed"]["endpoint"]["url"] = "https://vps.evil.cmu.edu/"
    attacks = {
        "wrong_key": (sign_manifest(m, [rogue]).decode(), None, "untrusted_key"),
        "tampered_body": (canonical_bytes(tampered).decode(), None, "bad_signature"),
        "expired": (sign_manifest(sample_manifest(expires="2026-06-01T06:00:00Z"), [reg1]).decode(), None, "expired"),
        "rollback": (sign_manifest(sample_manifest(version=6), [reg1]).decode(), None, "rollback"),
        "oversize": (
            canonical_bytes({**env, "signed": {**body, "extensions": {"pad.example": "x" * 70000}}}).decode(),
            None,
            "too_large",
        ),
        "digest_mismatch": (doc.decode(), "0" * 64, "digest_mismatch"),
    }
    return {
        "description": "manifest canonical bytes, Ed25519 signatures and the attack matrix; verify with "
        "the key set, now = 'now', clock skew 300 s, max 65536 bytes, and for 'rollback' a "
        "previously seen version 7 of the same service",
        "now": NOW,
        "test_keys": {
            name: {
                "seed_hex": hashlib.sha256(name.encode()).hexdigest(),
                "keyid": k.keyid,
                "public_hex": k.public_key.public_hex,
            }
            for name, k in [
                ("openflame test registry key 1", reg1),
                ("openflame test registry key 2", reg2),
                ("openflame test registry key 3", rogue),
            ]
        },
        "keyset": keyset.to_dict(),
        "valid": {
            "signed": body,
            "canonical_signed": canonical_bytes(body).decode(),
            "signature": sig,
            "document": doc.decode(),
            "sha256": manifest_digest(doc),
        },
        "attacks": [{"name": k, "document": d, "expected_sha256": h, "reason": r} for k, (d, h, r) in attacks.items()],
    }


def dnssd_vectors() -> dict:
    apex = "vps.example.org"
    inst = dnssd.ServiceInstance(
        "cmu-lab-a", "vps.cs.cmu.edu", 8443, "https://registry.vps.example.org/v1/manifests/cmu-lab-a", "9f" * 32, 7
    )
    cells = ["dppnhf6", "dppnhf7"]
    records = dnssd.records_for_service(inst, cells, apex)
    both = dnssd.records_for_service(inst, cells, apex, legacy=True)
    legacy = [r for r in both if r not in records]
    txt_cases = [
        {"strings": ["txtvers=2", "url=https://r.example/m/a", "sha256=" + "ab" * 32], "ok": True},
        {
            "strings": ["txtvers=1", "url=https://r.example/m/a", "sha256=" + "ab" * 32],
            "ok": True,
            "comment": "version 1 is still read",
        },
        {
            "strings": ["TXTVERS=2", "URL=https://r.example/m/a", "sha256=" + "AB" * 32, "url=https://x/y", "new=1"],
            "ok": True,
            "comment": "keys case-insensitive; first occurrence wins; unknown keys ignored",
        },
        {"strings": ["url=https://r.example/m/a", "sha256=" + "ab" * 32], "ok": False, "error": "txtvers"},
        {
            "strings": ["txtvers=3", "url=https://r.example/m/a", "sha256=" + "ab" * 32],
            "ok": False,
            "error": "not supported",
        },
        {"strings": ["txtvers=2", "sha256=" + "ab" * 32], "ok": False, "error": "lacks 'url'"},
        {"strings": ["txtvers=2", "url=ftp://r.example/m", "sha256=" + "ab" * 32], "ok": False, "error": "http"},
        {"strings": ["txtvers=2", "url=https://r.example/m/a", "sha256=abc"], "ok": False, "error": "64 hex"},
        {"strings": ["txtvers=2", "url=http://[/", "sha256=" + "ab" * 32], "ok": False, "error": "url"},
    ]
    shards = []
    for sid in ("cmu-lab-a", "a", "museum-b", "svc-0", "svc-1", "0", "z" * 63):
        for chars in (1, 2, 3):
            shards.append({"service_id": sid, "chars": chars, "attempt": 0, "shard": dnssd.instance_shard(sid, chars)})
    for attempt in (1, 2):
        shard = dnssd.instance_shard("cmu-lab-a", 2, attempt)
        shards.append({"service_id": "cmu-lab-a", "chars": 2, "attempt": attempt, "shard": shard})
    names_ok = [
        f"cmu-lab-a._openflame._tcp.f.8.{apex}.",
        f"cmu-lab-a._openflame._tcp.{apex}",
        f"CMU-Lab-A._OpenFLAME._TCP.F.8.{apex.upper()}.",
        f"x._openflame._tcp.0.{apex}",
    ]
    names_bad = [
        ("evil._openflame._tcp.attacker.org.", "not an instance"),
        (f"cmu-lab-a._openflame._udp.{apex}.", "not an instance"),
        (f"a.b._openflame._tcp.{apex}.", "not an instance"),
        (f"cmu-lab-a._openflame._tcp.fa.8.{apex}.", "geohash"),
        (f"cmu-lab-a._openflame._tcp.a.{apex}.", "geohash"),
        (f"-bad._openflame._tcp.f.8.{apex}.", "one DNS label"),
        (f"_openflame._tcp.f.8.{apex}.", "not an instance"),
    ]
    hinted = dnssd.ServiceInstance(
        "gates-ground", "vps.cs.cmu.edu", 8443, "https://registry.vps.example.org/v1/manifests/gates-ground",
        "9e" * 32, 3, dnssd.LevelHint(280.0, 283.5, "wgs84-ellipsoid", "cmu-gates", 0, 0),
    )  # fmt: skip
    hinted_records = dnssd.records_for_service(hinted, cells, apex, legacy=True)
    sha = "sha256=" + "ab" * 32
    base = ["txtvers=2", "url=https://r.example/m/a", sha]
    hint_cases = [
        (["alt=280.0:287.0", "lvl=0:1@cmu-gates"], "both parts"),
        (["alt=250.0:255.5:egm96-geoid", "lvl=-1:3@b"], "geoid datum, a basement"),
        (["alt=280:287.25:wgs84-ellipsoid"], "no lvl; the default datum written out; whole and 2-decimal metres"),
        (["lvl=0:1@cmu-gates"], "no alt (a local-floor service)"),
        (["ALT=280.0:287.0", "Lvl=0:1@x"], "keys are case-insensitive"),
        (["alt=280.0:287.0", "alt=0.0:1.0"], "the first occurrence counts"),
        (["alt=abc", "lvl=0:1@cmu-gates"], "a malformed alt is ignored, lvl still read"),
        (["alt=287.0:280.0"], "min above max: ignored"),
        (["alt=1.5:3.0:local-floor"], "local-floor is never hinted: ignored"),
        (["alt=1234567.0:1234568.0"], "too many digits: ignored"),
        (["alt=280.0:287.0", "lvl=0:1@cmu gates"], "a bad building id: lvl ignored"),
        (["lvl=2:1@b"], "ordinals out of order: ignored"),
        (["lvl=0:1"], "no building: ignored"),
        ([], "no hint (a record from before 1.3)"),
    ]

    def hint_json(h):
        if h is None:
            return None
        return {"min_m": h.min_m, "max_m": h.max_m, "datum": h.datum, "building": h.building,
                "ordinal_lo": h.ordinal_lo, "ordinal_hi": h.ordinal_hi}  # fmt: skip

    level_hints = [
        {
            "strings": base + extra,
            "hint": hint_json(dnssd.LevelHint.from_txt(dnssd.parse_txt(base + extra))),
            "comment": c,
        }
        for extra, c in hint_cases
    ]
    from openflame.protocol import levels as _levels
    from openflame.protocol.manifest import Coverage

    def hint_strings(cov: dict) -> list[str]:
        h = _levels.level_hint(Coverage.model_validate(cov))
        return h.txt_strings() if h else []

    coverage_hints = [
        {"name": c["name"], "coverage": c["coverage"], "strings": hint_strings(c["coverage"])}
        for c in levels_vectors()["valid"]
    ]
    return {
        "hinted_service": {
            "service_id": hinted.service_id,
            "host": hinted.host,
            "port": hinted.port,
            "manifest_url": hinted.manifest_url,
            "manifest_sha256": hinted.manifest_sha256,
            "manifest_version": hinted.manifest_version,
            "level_hint": hint_json(hinted.level_hint),
            "cells": cells,
            "apex": apex,
            "records": [{"name": n, "ttl": t, "type": ty, "rdata": rd} for n, t, ty, rd in hinted_records],
        },
        "level_hints": level_hints,
        "coverage_hints": coverage_hints,
        "description": "DNS-SD records of one service (version 2: sharded instance names; and the version-1 "
        "records a registry still publishes for one version), instance shards, instance names, TXT parsing cases",
        "ttl": {"cell_ptr": dnssd.CELL_TTL, "instance": dnssd.INSTANCE_TTL, "negative": dnssd.NEGATIVE_TTL},
        "txt_versions": {
            "published": dnssd.TXT_VERSION,
            "legacy": dnssd.LEGACY_TXT_VERSION,
            "accepted": list(dnssd.ACCEPTED_TXT_VERSIONS),
        },
        "service": {
            "service_id": inst.service_id,
            "host": inst.host,
            "port": inst.port,
            "manifest_url": inst.manifest_url,
            "manifest_sha256": inst.manifest_sha256,
            "manifest_version": inst.manifest_version,
            "cells": cells,
            "apex": apex,
            "shard": dnssd.instance_shard(inst.service_id),
        },
        "records": [{"name": n, "ttl": t, "type": ty, "rdata": rd} for n, t, ty, rd in records],
        "legacy_records": [{"name": n, "ttl": t, "type": ty, "rdata": rd} for n, t, ty, rd in legacy],
        "shards": shards,
        "instance_names": [
            {"name": n, "ok": True, "service_id": sid, "shard": shard}
            for n in names_ok
            for sid, shard in [dnssd.parse_instance_name(n, apex)]
        ]
        + [{"name": n, "ok": False, "error": e} for n, e in names_bad],
        "txt_cases": txt_cases,
    }


def pose_vectors() -> dict:
    rng = np.random.default_rng(20261214)
    cases = []
    for _ in range(6):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R_cw = pose.quat_to_matrix(q)
        t_cw = rng.normal(size=3) * 5
        p = pose.from_cam_from_world(R_cw, t_cw)
        gl = p.with_camera_axes("opengl")
        cases.append(
            {
                "cam_from_world": {
                    "quaternion_xyzw": [float(v) for v in (q if q[3] >= 0 else -q)],
                    "translation": t_cw.tolist(),
                },
                "camera_to_map_opencv": {
                    "quaternion_xyzw": pose.matrix_to_quat(p.R).tolist(),
                    "position": p.t.tolist(),
                },
                "camera_to_map_opengl": {
                    "quaternion_xyzw": pose.matrix_to_quat(gl.R).tolist(),
                    "position": gl.t.tolist(),
                },
            }
        )
    anchor = pose.GeoPose(
        position=pose.GeoPosition(lat=40.4433, lon=-79.9436, h=281.0),
        quaternion=pose.QuaternionXYZW(x=0.0, y=0.0, z=0.0, w=1.0),
    )
    geo = []
    for t in ([0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 100.0, 1.5], [-250.0, 40.0, -3.0]):
        cam = pose.RigidPose(np.eye(3), np.array(t), "opencv")
        g = pose.map_pose_to_geopose(cam, anchor)
        geo.append(
            {"camera_to_map_position": t, "camera_to_map_quaternion_xyzw": [0, 0, 0, 1], "geopose": g.model_dump()}
        )
    return {
        "description": "pose conversions: COLMAP cam_from_world -> camera-to-map (OpenCV axes) -> "
        "OpenGL/WebXR axes; map poses -> OGC GeoPose Basic-Quaternion given an ENU anchor "
        "(map x=East, y=North, z=Up at the anchor)",
        "anchor": anchor.model_dump(),
        "conversions": cases,
        "geopose": geo,
    }


def node_request_vectors() -> dict:
    from openflame.protocol.registration import ServiceSpec, sign_node_request

    node = fixed_key("openflame test node key 1")
    m = sample_manifest()
    spec = ServiceSpec.model_validate(
        {
            "service_id": m.service_id,
            "name": "Lab A",
            "endpoint_url": m.endpoint.url,
            "coverage": m.coverage.model_dump(mode="json", exclude_none=True),
            "map": m.map.model_dump(mode="json", exclude_none=True),
            "capabilities": m.capabilities.model_dump(mode="json"),
        }
    )
    now = parse_vector_time(NOW)
    register = sign_node_request(
        node, "register", "vps.example.org", m.service_id, spec, now=now, nonce="vector-nonce-0001"
    )
    renew = sign_node_request(node, "renew", "vps.example.org", m.service_id, now=now, nonce="vector-nonce-0002")
    return {
        "description": "node requests signed by 'openflame test node key 1' at 'now'; verify against registry "
        "'vps.example.org' with a 300 s skew",
        "now": NOW,
        "node_keyid": node.keyid,
        "node_public_hex": node.public_key.public_hex,
        "register": register.decode(),
        "renew": renew.decode(),
    }


def access_token_vectors() -> dict:
    """Access tokens (protocol section 16): Ed25519 signatures are deterministic, so tokens are fixed."""
    import base64

    from openflame.protocol.access import issue_token

    issuer = fixed_key("openflame test token issuer 1")
    now = int(parse_vector_time(NOW).timestamp())
    iss = "https://tokens.example.org"
    good = issue_token(issuer, "lab-a", issuer=iss, ttl_s=3600, now=now, subject="device-1")
    h, payload, sig = good.split(".")
    # A payload changed after signing (audience swapped): the signature no longer verifies.
    tampered_payload = base64.urlsafe_b64encode(
        base64.urlsafe_b64decode(payload + "=" * (-len(payload) % 4)).replace(b"lab-a", b"lab-b")
    ).rstrip(b"=")
    century = issue_token(issuer, "lab-a", issuer=iss, ttl_s=100 * 365 * 86400, now=now)
    century_no_iat = _jwt_without_iat(issuer, {"aud": "lab-a", "exp": now + 100 * 365 * 86400, "iss": iss})
    unsigned = base64.urlsafe_b64encode(b'{"alg":"none","typ":"JWT"}').rstrip(b"=").decode() + "." + payload + "."
    claims = {"aud": "lab-a", "exp": now + 3600, "iat": now, "iss": iss, "sub": "device-1"}
    base = {"audience": "lab-a", "issuer": iss, "now": now + 60}
    return {
        "description": "EdDSA access tokens by 'openflame test token issuer 1'; verify with its public key, "
        "30 s leeway, at most 86400 s of lifetime; expect 'ok' (with the claims) or the AccessDenied reason",
        "issuer_public_hex": issuer.public_key.public_hex,
        "issuer_keyid": issuer.keyid,
        "cases": [
            {"name": "valid", "token": good, "expect": "ok", "claims": claims, **base},
            {
                "name": "valid_without_issuer_check",
                "token": good,
                "expect": "ok",
                "claims": claims,
                **base,
                "issuer": None,
            },
            {"name": "expired", "token": good, "expect": "expired", **base, "now": now + 3600 + 31},
            {"name": "in_leeway", "token": good, "expect": "ok", "claims": claims, **base, "now": now + 3600 + 29},
            {"name": "other_service", "token": good, "expect": "wrong_audience", **base, "audience": "lab-b"},
            {
                "name": "other_issuer",
                "token": good,
                "expect": "wrong_issuer",
                **base,
                "issuer": "https://other.example",
            },
            {"name": "tampered", "token": f"{h}.{tampered_payload.decode()}.{sig}", "expect": "bad_signature", **base},
            {"name": "alg_none", "token": unsigned, "expect": "malformed", **base},
            # Signed by the right key for the right service, but for a century: over the 1-day maximum.
            {"name": "century", "token": century, "expect": "too_long", **base},
            {"name": "century_no_iat", "token": century_no_iat, "expect": "too_long", **base},
        ],
    }


def _jwt_without_iat(key, claims: dict) -> str:
    import jwt

    return jwt.encode(claims, key._key, algorithm="EdDSA", headers={"kid": key.keyid})


def parse_vector_time(s: str):
    from openflame.protocol.timefmt import parse_time

    return parse_time(s)


def waypoint_vectors() -> dict:
    """The waypoint document with landmarks (protocol section 18): documents every reader accepts,
    ones it refuses (with a word of the reason), and landmark positions placed in an app frame."""
    from openflame.protocol.geometry import Sim3
    from openflame.protocol.waypoints import LandmarkError, landmark_position, parse_document

    t = "2026-06-01T12:00:00.000000Z"

    def wp(i, name, kind, x, y, z, **kw):
        d = {"id": i, "name": name, "tags": kw.pop("tags", []), "description": kw.pop("description", ""),
             "position": {"x": x, "y": y, "z": z}, "created": t, "updated": t}  # fmt: skip
        if kind is not None:
            d["kind"] = kind
        return d | kw

    doc = {
        "format": "openflame-waypoints/1", "service_id": "lab.example.org", "frame_id": "lab-scan", "revision": 7,
        "updated": t,
        "waypoints": [
            wp("door-main", "Main door", "door", 3.5, -0.2, 0.0, tags=["entrance"]),
            wp("wp-0a1b2c3d4e5f", "Poster", None, 1.25, 2.0, 1.5),
            wp("lift-2", "Lift", "elevator", -4.0, 1.0, 0.0),
            wp("stairs_b", "Stairs B", "stairs", 0.0, 5.5, -0.25),
            wp("exit-n", "North exit", "exit", 2.0, 6.0, 0.0),
            wp("room-101", "Room 101", "room", -1.0, -3.0, 0.0),
            wp("kiosk", "Kiosk", "custom", 0.5, 0.5, 0.0, description="tickets"),
        ],
    }  # fmt: skip
    plain = {"format": "openflame-waypoints/1", "frame_id": "f", "waypoints": [wp("a", "A", None, 0, 0, 0)]}
    documents = [{"document": doc}, {"document": plain}, {"document": {"frame_id": "empty", "waypoints": []}}]
    for d in documents:
        d["landmarks"] = [w.id for w in parse_document(d["document"]).waypoints if w.kind is not None]
    bad = [
        ({**plain, "format": "openflame-waypoints/2"}, "format"),
        ({**plain, "waypoints": [wp("a", "A", "window", 0, 0, 0)]}, "kind"),
        ({**plain, "waypoints": [wp("a b", "A", "door", 0, 0, 0)]}, "id"),
        ({**plain, "waypoints": [wp("a", "A", "door", 0, 0, 0), wp("a", "B", None, 1, 0, 0)]}, "twice"),
        ({k: v for k, v in plain.items() if k != "frame_id"}, "frame_id"),
        ({**plain, "waypoints": [{**wp("a", "A", "door", 0, 0, 0), "position": {"x": 0, "y": 0}}]}, "position"),
        ({**plain, "extra": 1}, "extra"),
    ]
    bad_documents = []
    for d, word in bad:
        try:
            parse_document(d)
        except ValueError as e:
            assert word in str(e), (word, str(e))
            bad_documents.append({"document": d, "error": word})
        else:  # pragma: no cover
            raise AssertionError(f"accepted: {d}")
    rng = np.random.default_rng(18)
    positions = []
    parsed = parse_document(doc)
    for i, lid in enumerate(["door-main", "lift-2", "stairs_b", "kiosk", "wp-0a1b2c3d4e5f"]):
        q = rng.normal(size=4)
        R = pose.quat_to_matrix(q / np.linalg.norm(q))
        T = Sim3(R, rng.uniform(-10, 10, 3), float(rng.uniform(0.5, 2.0)) if i % 2 else 1.0)
        p = landmark_position(parsed, lid, T, frame_id="lab-scan")
        positions.append({"landmark": lid, "frame_id": "lab-scan", "app_from_map": {
            "R": T.R.reshape(-1).tolist(), "t": T.t.tolist(), "s": T.s}, "app_position": p.tolist()})  # fmt: skip
    errors = []
    for lid, frame, word in [("nope", "lab-scan", "no landmark"), ("door-main", "other-frame", "frame")]:
        try:
            landmark_position(parsed, lid, Sim3(), frame_id=frame)
        except LandmarkError as e:
            assert word in str(e)
            errors.append({"landmark": lid, "frame_id": frame, "error": word})
    return {
        "description": "waypoint documents with landmarks (section 18): accepted, refused, landmarks placed "
        "in an app frame (app_position = s R position + t; R row-major)",
        "documents": documents,
        "bad_documents": bad_documents,
        "landmark_positions": [{"document": 0, **p} for p in positions],
        "landmark_errors": [{"document": 0, **e} for e in errors],
    }


def _expect_invalid(cov: dict) -> str:
    """The validation message the reference gives for an invalid coverage (the vector's error
    is a substring both implementations must include)."""
    from pydantic import ValidationError

    from openflame.protocol.manifest import Coverage

    try:
        Coverage.model_validate(cov)
    except ValidationError as e:
        return str(e)
    raise AssertionError(f"coverage unexpectedly valid: {cov}")


def levels_vectors() -> dict:
    """Buildings and levels in a coverage (protocol 1.3): coverages both implementations accept
    (and read back unchanged) and ones they refuse, each with a substring of the message."""
    from openflame.protocol.manifest import Coverage

    geom = room(-79.94360, 40.44330, 12, 10)
    b = {"id": "cmu-gates", "name": "Gates Hillman Center", "osm": "way/123456"}

    def lvl(name, ordinal, lo, hi, datum="wgs84-ellipsoid"):
        return {"name": name, "ordinal": ordinal, "altitude": {"min_m": lo, "max_m": hi, "datum": datum}}

    ground, first = lvl("Ground", 0, 280.0, 283.5), lvl("1", 1, 283.5, 287.0)
    valid = [
        ("no building, no levels (1.2 coverage)", {"geometry": geom}),
        (
            "deprecated altitude and floors only",
            {"geometry": geom, "altitude": {"min_m": 280.0, "max_m": 283.0}, "floors": ["1"]},
        ),
        ("building without levels", {"geometry": geom, "building": {"id": "cmu-gates"}}),
        ("one level", {"geometry": geom, "building": b, "levels": [ground]}),
        ("two levels sharing a boundary", {"geometry": geom, "building": b, "levels": [ground, first]}),
        (
            "basement, ground, gap, third floor",
            {
                "geometry": geom,
                "building": {"id": "campus:north.B-2"},
                "levels": [lvl("B1", -1, 276.0, 280.0), ground, lvl("3", 3, 290.5, 294.0)],
            },
        ),
        (
            "local-floor datum",
            {
                "geometry": geom,
                "building": b,
                "levels": [lvl("G", 0, 0.0, 3.5, "local-floor"), lvl("1", 1, 3.5, 7.0, "local-floor")],
            },
        ),
        (
            "egm96 datum, datum default on the old altitude",
            {
                "geometry": geom,
                "building": b,
                "altitude": {"min_m": 250.0, "max_m": 260.0},
                "levels": [lvl("Lobby", 0, 250.0, 255.0, "egm96-geoid")],
            },
        ),
        (
            "non-ASCII level name",
            {
                "geometry": geom,
                "building": {"id": "b", "name": "Musée"},
                "levels": [lvl("Rez-de-chaussée", 0, 30.0, 34.0), lvl("Étage 1", 1, 34.0, 38.0)],
            },
        ),
        (
            "deprecated fields beside levels",
            {
                "geometry": geom,
                "altitude": {"min_m": 280.0, "max_m": 287.0},
                "floors": ["G", "1"],
                "building": b,
                "levels": [ground, first],
            },
        ),
    ]
    invalid = [
        ("levels without a building", {"geometry": geom, "levels": [ground]}, "levels need a building"),
        ("empty levels list", {"geometry": geom, "building": b, "levels": []}, "at least 1 item"),
        (
            "ordinals not ascending",
            {"geometry": geom, "building": b, "levels": [first, ground]},
            "ordinals must be unique and ascending",
        ),
        (
            "duplicate ordinal",
            {"geometry": geom, "building": b, "levels": [ground, lvl("G2", 0, 284.0, 286.0)]},
            "ordinals must be unique and ascending",
        ),
        (
            "overlapping altitude ranges",
            {"geometry": geom, "building": b, "levels": [ground, lvl("1", 1, 283.0, 287.0)]},
            "ascend without overlapping",
        ),
        (
            "altitude descending with the ordinal",
            {"geometry": geom, "building": b, "levels": [ground, lvl("1", 1, 270.0, 275.0)]},
            "ascend without overlapping",
        ),
        (
            "mixed datums",
            {"geometry": geom, "building": b, "levels": [ground, lvl("1", 1, 3.5, 7.0, "local-floor")]},
            "share one altitude datum",
        ),
        (
            "empty level range",
            {"geometry": geom, "building": b, "levels": [lvl("G", 0, 280.0, 280.0)]},
            "min_m must be below max_m",
        ),
        (
            "inverted level range",
            {"geometry": geom, "building": b, "levels": [lvl("G", 0, 283.0, 280.0)]},
            "min_m is above max_m",
        ),
        (
            "altitude beyond the limit",
            {"geometry": geom, "building": b, "levels": [lvl("G", 0, 280.0, 200000.0)]},
            "within +-100000 m",
        ),
        (
            "unknown datum",
            {"geometry": geom, "building": b, "levels": [lvl("G", 0, 280.0, 283.0, "nn-datum")]},
            "datum",
        ),
        (
            "level without altitude",
            {"geometry": geom, "building": b, "levels": [{"name": "G", "ordinal": 0}]},
            "altitude",
        ),
        ("fractional ordinal", {"geometry": geom, "building": b, "levels": [lvl("G", 0.5, 280.0, 283.0)]}, "integer"),
        (
            "ordinal beyond the limit",
            {"geometry": geom, "building": b, "levels": [lvl("G", 1001, 280.0, 283.0)]},
            "ordinal",
        ),
        (
            "level name too long",
            {"geometry": geom, "building": b, "levels": [lvl("x" * 33, 0, 280.0, 283.0)]},
            "at most 32 characters",
        ),
        (
            "empty level name",
            {"geometry": geom, "building": b, "levels": [lvl("", 0, 280.0, 283.0)]},
            "at least 1 character",
        ),
        (
            "bidi override in a level name",
            {"geometry": geom, "building": b, "levels": [lvl("G\u202e1", 0, 280.0, 283.0)]},
            "bidirectional control U+202E",
        ),
        (
            "control character in a level name",
            {"geometry": geom, "building": b, "levels": [lvl("G\n", 0, 280.0, 283.0)]},
            "control character U+000A",
        ),
        (
            "zero-width space in a building name",
            {"geometry": geom, "building": {"id": "b", "name": "Ga\u200btes"}},
            "invisible character U+200B",
        ),
        ("building id with a space", {"geometry": geom, "building": {"id": "cmu gates"}}, "building.id"),
        ("building id too long", {"geometry": geom, "building": {"id": "b" * 65}}, "building.id"),
        ("empty building id", {"geometry": geom, "building": {"id": ""}}, "building.id"),
        ("bad OSM reference", {"geometry": geom, "building": {"id": "b", "osm": "way:123"}}, "building.osm"),
        ("OSM reference to element 0", {"geometry": geom, "building": {"id": "b", "osm": "way/0"}}, "building.osm"),
        (
            "unknown field in a level",
            {"geometry": geom, "building": b, "levels": [{**ground, "height": 3}]},
            "Extra inputs are not permitted",
        ),
        (
            "unknown field in the building",
            {"geometry": geom, "building": {"id": "b", "storeys": 2}},
            "Extra inputs are not permitted",
        ),
        (
            "too many levels",
            {"geometry": geom, "building": b, "levels": [lvl(f"L{i}", i, 280.0 + i, 281.0 + i) for i in range(65)]},
            "at most 64 items",
        ),
    ]
    out_valid = []
    for name, cov in valid:
        parsed = Coverage.model_validate(cov).model_dump(mode="json", exclude_none=True)
        out_valid.append({"name": name, "coverage": cov, "parsed": parsed})
    out_invalid = []
    for name, cov, err in invalid:
        msg = _expect_invalid(cov)
        assert err in msg, (name, err, msg)
        out_invalid.append({"name": name, "coverage": cov, "error": err})
    body = sample_manifest().to_dict()
    body["coverage"] = {"geometry": geom, "building": b, "levels": [ground, first]}
    return {
        "description": "coverages with a building and levels (protocol 1.3, docs/protocol.md section 8.1): "
        "'valid' ones parse to 'parsed' (defaults filled in); 'invalid' ones are refused with a message "
        "that contains 'error'; 'manifest' is a whole manifest body with levels that validates",
        "limits": {"max_levels": 64, "ordinal_limit": 1000, "altitude_limit_m": 100000.0, "level_name_max": 32},
        "valid": out_valid,
        "invalid": out_invalid,
        "manifest": body,
    }


def client_levels_vectors() -> dict:
    """The vertical rule (docs/protocol.md section 8.2): services on one footprint, devices with and
    without an altitude or a named level, each pair's verdict and the kept, ranked services."""
    from openflame.protocol.levels import K_SIGMA, MAX_VERTICAL_ACCURACY_M, NamedLevel, Vertical, keep_and_rank
    from openflame.protocol.manifest import Coverage

    geom = room(-79.94360, 40.44330, 12, 10)

    def lvl(name, ordinal, lo, hi, datum="wgs84-ellipsoid"):
        return {"name": name, "ordinal": ordinal, "altitude": {"min_m": lo, "max_m": hi, "datum": datum}}

    def cov(building, levels):
        c = {"geometry": geom}
        if building:
            c["building"] = {"id": building}
        if levels:
            c["levels"] = levels
        return Coverage.model_validate(c)

    services = {
        "ground": ("gates", [lvl("G", 0, 280.0, 283.5)]),
        "upstairs": ("gates", [lvl("1", 1, 283.5, 287.0)]),
        "both-floors": ("gates", [lvl("G", 0, 280.0, 283.5), lvl("1", 1, 283.5, 287.0)]),
        "no-levels": (None, None),
        "building-only": ("gates", None),
        "local-floor": ("gates", [lvl("G", 0, 0.0, 3.5, "local-floor"), lvl("1", 1, 3.5, 7.0, "local-floor")]),
        "geoid": ("gates", [lvl("G", 0, 314.0, 317.5, "egm96-geoid")]),
        "next-door": ("newell-simon", [lvl("G", 0, 280.0, 283.5), lvl("1", 1, 283.5, 287.0)]),
    }
    devices = {
        "ground floor, 0.5 m": Vertical(281.5, 0.5),
        "upstairs, 0.5 m": Vertical(285.2, 0.5),
        "no altitude": Vertical(),
        "altitude without accuracy": Vertical(281.5, None),
        "upstairs, 3 m (reaches the ground floor)": Vertical(285.2, 3.0),
        "on the slab, exact": Vertical(283.5, 0.0),
        "far above, accuracy too poor to use": Vertical(500.0, 2000.0),
        "on the roof": Vertical(300.0, 1.0),
        "geoid altitude": Vertical(315.5, 0.5, "egm96-geoid"),
        "local-floor altitude": Vertical(1.5, 0.2, "local-floor"),
        "names gates level 1": Vertical(level=NamedLevel("gates", 1)),
        "names gates level 0, altitude upstairs": Vertical(285.2, 0.5, level=NamedLevel("gates", 0)),
        "names gates level 5": Vertical(level=NamedLevel("gates", 5)),
        "names another building, altitude downstairs": Vertical(281.5, 0.5, level=NamedLevel("other", 1)),
    }

    def dev_json(d: Vertical) -> dict:
        out: dict = {"datum": d.datum}
        if d.altitude_m is not None:
            out["altitude_m"] = d.altitude_m
        if d.vertical_accuracy_m is not None:
            out["vertical_accuracy_m"] = d.vertical_accuracy_m
        if d.level is not None:
            out["level"] = {"building": d.level.building, "ordinal": d.level.ordinal}
        return out

    rows = [(sid, c.building.id if c.building else None, c.levels) for sid, c in
            ((sid, cov(b, lv)) for sid, (b, lv) in services.items())]  # fmt: skip
    from openflame.protocol.levels import hint_excludes, level_hint

    hints = {sid: level_hint(cov(b, lv)) for sid, (b, lv) in services.items()}
    cases = []
    for name, d in devices.items():
        kept, verdicts = keep_and_rank(rows, d)
        by_hint = [sid for sid in services if hint_excludes(hints[sid], d)]
        assert all(verdicts[sid].excluded for sid in by_hint), (name, by_hint)  # the hint is a superset
        cases.append(
            {
                "device": name,
                **dev_json(d),
                "verdicts": {sid: {"verdict": v.verdict, "ordinals": list(v.ordinals)} for sid, v in verdicts.items()},
                "kept": kept,
                "excluded_by_dns_hint": by_hint,
            }
        )
    from openflame.protocol.levels import level_at

    at_cases = []
    for sid, h, datum, dev in [
        ("both-floors", 281.5, "wgs84-ellipsoid", None),
        ("both-floors", 283.5, "wgs84-ellipsoid", None),
        ("both-floors", 287.0, "wgs84-ellipsoid", None),
        ("both-floors", 290.0, "wgs84-ellipsoid", None),
        ("both-floors", 279.9, "wgs84-ellipsoid", None),
        ("both-floors", None, "wgs84-ellipsoid", "upstairs, 0.5 m"),
        ("both-floors", None, "wgs84-ellipsoid", "upstairs, 3 m (reaches the ground floor)"),
        ("both-floors", None, "wgs84-ellipsoid", "no altitude"),
        ("both-floors", 285.0, "egm96-geoid", "ground floor, 0.5 m"),
        ("ground", None, "wgs84-ellipsoid", "no altitude"),
        ("ground", 300.0, "wgs84-ellipsoid", None),
        ("local-floor", 285.0, "wgs84-ellipsoid", "names gates level 1"),
        ("no-levels", 281.5, "wgs84-ellipsoid", None),
        ("building-only", 281.5, "wgs84-ellipsoid", None),
    ]:
        b, lv = services[sid]
        ref = level_at(cov(b, lv), h, datum, devices[dev] if dev else None)
        at_cases.append({"service_id": sid, "height_m": h, "datum": datum, "device": dev,
                         "level": ref.to_json() if ref else None})  # fmt: skip
    return {
        "level_at": at_cases,
        "description": "the vertical rule of docs/protocol.md section 8.2: for each device (altitude, vertical "
        "accuracy, datum, a named level) every service's verdict (meets / unknown / excluded, and the "
        "ordinals met), the services kept, same floor first, in the order of 'services', and those "
        "the DNS level hint of each service (docs/protocol.md section 6.1) already excludes; 'level_at': the "
        "level a pose is on (a GeoPose's height in a datum, or the device's case by name)",
        "k_sigma": K_SIGMA,
        "max_vertical_accuracy_m": MAX_VERTICAL_ACCURACY_M,
        "services": [
            {"service_id": sid, **cov(b, lv).model_dump(mode="json", exclude_none=True, include={"building", "levels"})}
            for sid, (b, lv) in services.items()
        ],
        "cases": cases,
    }


def client_floors_vectors() -> dict:
    """Two services on one footprint and two floors (openflame.testbed.floors' building), signed by
    test registry key 1 at fixed times: their manifest documents and DNS-SD instance data (with
    the level hint), and what discovery keeps for a fix on each floor and one without altitude."""
    from openflame.protocol import levels as _levels
    from openflame.protocol.manifest import ServiceManifest
    from openflame.testbed import floors

    reg = fixed_key("openflame test registry key 1")
    node = fixed_key("openflame test node key 1")
    geom = floors.footprint()
    services = []
    manifests = {}
    for sid, ordinal in (("ground", 0), ("upstairs", 1)):
        m = ServiceManifest.from_dict(
            {
                "service_id": sid,
                "version": 1,
                "issued": "2026-06-01T00:00:00Z",
                "expires": "2026-06-08T12:00:00Z",
                "registry": "vps.example.org",
                "organization": {"domain": f"{sid}.floors.example", "name": f"{sid} floor"},
                "endpoint": {"url": f"https://vps.{sid}.floors.example/"},
                "node_key": {"keyval": {"public": node.public_key.public_hex}},
                "coverage": {
                    "geometry": geom,
                    "building": {"id": floors.BUILDING},
                    "levels": [floors.level_json(ordinal)],
                },
                "map": {"frame_id": f"{sid}-map", "metric_scale": True, "up": {"x": 0.0, "y": 0.0, "z": 1.0}},
                "capabilities": {"apis": ["openflame-localize/1"]},
                "access": {"mode": "public"},
            }
        )
        doc = sign_manifest(m, [reg])
        manifests[sid] = m
        hint = _levels.level_hint(m.coverage)
        services.append(
            {
                "service_id": sid,
                "host": m.endpoint.host,
                "port": 443,
                "manifest_sha256": manifest_digest(doc),
                "manifest_version": 1,
                "hint_strings": hint.txt_strings() if hint else [],
                "document": doc.decode(),
            }
        )
    cells = list(covering.cover_polygon(coverage.parse_coverage(geom)).cells)
    lat, lon = floors.geo_of([15.0, 10.0, 0.0])
    g, up = floors.GROUND_ALT_M + floors.EYE_M, floors.GROUND_ALT_M + floors.STOREY_M + floors.EYE_M
    fixes = [
        ("ground floor", {"altitude_m": g, "vertical_accuracy_m": 0.5}),
        ("upstairs", {"altitude_m": up, "vertical_accuracy_m": 0.5}),
        ("no altitude", {}),
        ("names level 1", {"level": {"building": floors.BUILDING, "ordinal": 1}}),
    ]
    cases = []
    for name, fx in fixes:
        lv = fx.get("level")
        dev = _levels.Vertical(
            fx.get("altitude_m"), fx.get("vertical_accuracy_m"),
            level=_levels.NamedLevel(lv["building"], lv["ordinal"]) if lv else None,
        )  # fmt: skip
        rows = [(sid, m.coverage.building.id, m.coverage.levels) for sid, m in manifests.items()]
        kept, _ = _levels.keep_and_rank(rows, dev)
        by_hint = [
            x["service_id"]
            for x in services
            if _levels.hint_excludes(_levels.level_hint(manifests[x["service_id"]].coverage), dev)
        ]
        cases.append(
            {
                "fix": name, "lat": lat, "lon": lon, "accuracy_m": 5.0, **fx,
                "kept": sorted(kept),
                "fetched_with_hint": len(services) - len(by_hint),
                "fetched_without_hint": len(services),
            }
        )  # fmt: skip
    return {
        "description": "two services on one footprint and two floors, signed by test registry key 1 "
        "(manifest_signatures.json's keyset; verify at 'now'); serve each instance's SRV/TXT (txtvers=2, "
        "the manifest URL under your registry, 'hint_strings' appended or not) and documents, discover at "
        "each fix: 'kept' services, and the manifests fetched with and without the hint",
        "now": NOW,
        "apex": "vps.example.org",
        "cells": cells,
        "services": services,
        "cases": cases,
    }


def _body_cases(
    valid: list[tuple[str, dict]], invalid: list[tuple[str, dict, str]], models: dict, exclude_unset: bool = False
) -> dict:
    """Bodies every reader accepts, each checked here by its model (``exclude_unset``: keys a body
    leaves out stay out), and ones it refuses, each with the field path (or a word of the reason)
    the refusal names."""
    from pydantic import ValidationError

    for kind, body in valid:
        assert models[kind].model_validate(body).model_dump(mode="json", exclude_unset=exclude_unset) == body, kind
    bad = []
    for kind, body, word in invalid:
        try:
            models[kind].model_validate(body)
        except ValidationError as e:
            assert word in str(e), (word, str(e))
            bad.append({"kind": kind, "body": body, "error": word})
        else:  # pragma: no cover
            raise AssertionError(f"accepted: {word}")
    return {"valid": [{"kind": k, "body": b} for k, b in valid], "invalid": bad}


def nodeinfo_vectors() -> dict:
    """The node page's bodies (protocol section 19): GET /v1/node and GET /v1/map."""
    from openflame.protocol.nodeinfo import POINTS_LAYOUT, MapInfo, NodeInfo

    anchor = {"position": {"lat": 40.443347759578735, "lon": -79.94352787473672, "h": 279.75},
              "quaternion": {"x": 0.0, "y": 0.0, "z": -0.846116493166282, "w": 0.5329980112454359}}  # fmt: skip
    summary = {
        "frame_id": "lab-scan", "conf": "sift", "features": "sift", "retrieval": "none", "masking": None,
        "metric_scale": True, "geo_anchor": anchor, "geo_accuracy_m": 0.3, "version": 2, "up": None,
        "source": "posed", "created": 1798059701.091487, "created_utc": "2026-12-23T21:01:41Z", "images": 20,
        "points3D": 6302,
    }  # fmt: skip
    bare = {**summary, "geo_anchor": None, "geo_accuracy_m": None, "metric_scale": False, "features": None,
            "retrieval": None, "up": {"x": 0.0, "y": 0.0, "z": 1.0}, "version": None}  # fmt: skip
    node = {
        "service_id": "lab", "name": "The lab", "organization": {"name": "CMU", "domain": "cmu.example.org"},
        "endpoint_url": "https://lab.cmu.example.org", "map": summary,
        "coverage": {"geometry": {"type": "Polygon", "coordinates": [[[-79.9436, 40.4433], [-79.9434, 40.4433],
                     [-79.9434, 40.4435], [-79.9436, 40.4433]]]}, "building": {"id": "ghc", "name": "Gates Hall"},
                     "levels": [{"name": "Ground", "ordinal": 0, "altitude": {"min_m": 279.0, "max_m": 283.0,
                     "datum": "wgs84-ellipsoid"}}]},
        "access": {"mode": "token", "issuer": "https://id.cmu.example.org", "write_scope": "waypoints:write",
                   "waypoint_writes": True},
        "privacy": {"stores_images": True, "retention_days": 7},
        "limits": {"max_image_bytes": 8388608, "max_pixels": 12000000},
        "registration": {"registered": True, "registry": "https://registry.example.org", "last_error": None},
        "manifest": {"url": "https://registry.example.org/v1/manifests/lab", "version": 3,
                     "organization": {"name": "CMU", "domain": "cmu.example.org"}, "expires": "2026-12-30T00:00:00Z",
                     "registry": "vps.example.org"},
        "manifest_error": None,
        "tiles": {"url": "https://tiles.example.org/{z}/{x}/{y}.png", "attribution": "(c) OpenStreetMap"},
        "waypoints": {"count": 2, "revision": 5, "max": 1000, "geojson": True},
    }  # fmt: skip
    alone = {**node, "service_id": None, "name": None, "organization": None, "endpoint_url": None, "coverage": None,
             "map": bare, "access": {"mode": "public", "issuer": None, "write_scope": "waypoints:write",
             "waypoint_writes": False}, "privacy": {"stores_images": False, "retention_days": 0},
             "registration": None, "manifest": None, "manifest_error": "not registered yet",
             "tiles": {"url": None, "attribution": ""}, "waypoints": {"count": 0, "revision": 0, "max": 1000,
             "geojson": False}}  # fmt: skip
    cam = {"name": "img-000.jpg", "width": 640, "height": 480, "fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0,
           "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], "t": [0.5, -0.25, 1.5]}  # fmt: skip
    mapinfo = {**summary, "bounds": {"min": [-3.1, -2.0, -0.5], "max": [4.25, 6.0, 2.75]},
               "points": {"url": "/v1/map/points", "count": 5000, "total": 6302, "layout": POINTS_LAYOUT},
               "cameras": [cam, {**cam, "name": "img-001.jpg"}]}  # fmt: skip
    empty = {
        **bare,
        "images": 0,
        "points3D": 0,
        "bounds": {"min": [0.0, 0.0, 0.0], "max": [0.0, 0.0, 0.0]},
        "points": {"url": "/v1/map/points", "count": 0, "total": 0, "layout": POINTS_LAYOUT},
        "cameras": [],
    }

    def drop(d: dict, k: str) -> dict:
        return {x: v for x, v in d.items() if x != k}

    invalid = [
        ("node", {**node, "extra": 1}, "extra"),
        ("node", drop(node, "manifest_error"), "manifest_error"),
        ("node", {**node, "map": drop(summary, "frame_id")}, "map.frame_id"),
        ("node", {**node, "map": {**summary, "images": -1}}, "map.images"),
        ("node", {**node, "map": {**summary, "metric_scale": "yes"}}, "map.metric_scale"),
        ("node", {**node, "access": {**node["access"], "waypoint_writes": 1}}, "access.waypoint_writes"),
        ("node", {**node, "access": {**node["access"], "role": "admin"}}, "access.role"),
        ("node", {**node, "privacy": {"stores_images": False, "retention_days": 7}}, "stores_images must be true"),
        ("node", {**node, "limits": {**node["limits"], "max_pixels": "12000000"}}, "limits.max_pixels"),
        ("node", {**node, "coverage": [1, 2]}, "coverage"),
        ("node", {**node, "manifest": {**node["manifest"], "version": "3"}}, "manifest.version"),
        ("node", {**node, "tiles": {"url": None}}, "tiles.attribution"),
        ("node", {**node, "waypoints": {**node["waypoints"], "revision": -1}}, "waypoints.revision"),
        ("node", {**node, "service_id": 7}, "service_id"),
        ("map", drop(mapinfo, "cameras"), "cameras"),
        ("map", {**mapinfo, "bounds": {"min": [0.0, 0.0], "max": [1.0, 1.0, 1.0]}}, "bounds.min"),
        ("map", {**mapinfo, "points": {**mapinfo["points"], "count": -5}}, "points.count"),
        ("map", {**mapinfo, "cameras": [{**cam, "R": cam["R"][:8]}]}, "cameras.0.R"),
        ("map", {**mapinfo, "cameras": [{**cam, "width": 640.5}]}, "cameras.0.width"),
        ("map", {**mapinfo, "cameras": [{**cam, "K": [1.0]}]}, "cameras.0.K"),
        ("map", {**mapinfo, "points3D": None}, "points3D"),
    ]  # fmt: skip
    out = _body_cases([("node", node), ("node", alone), ("map", mapinfo), ("map", empty)], invalid,
                      {"node": NodeInfo, "map": MapInfo})  # fmt: skip
    return {"description": "bodies of GET /v1/node (kind node) and GET /v1/map (kind map), protocol section 19: "
            "accepted as they are, refused naming the field", **out}  # fmt: skip


def explorer_vectors() -> dict:
    """The explorer's answers (protocol section 19): GET /v1/explorer/services and /v1/explorer/config."""
    from openflame.protocol.explorer import ExplorerConfig, ExplorerServices

    building = {"id": "ghc", "name": "Gates Hall", "osm": "way/123"}
    levels = [
        {"name": "Ground", "ordinal": 0, "altitude": {"min_m": 280.0, "max_m": 283.0, "datum": "wgs84-ellipsoid"}}
    ]
    ring = [[-79.9436, 40.4433], [-79.9434, 40.4433], [-79.9434, 40.4435], [-79.9436, 40.4433]]
    svc = {
        "service_id": "lab", "name": "The lab",
        "organization": {"slug": "cmu", "name": "CMU", "domain": "cmu.example.org"},
        "coverage": {"geometry": {"type": "Polygon", "coordinates": [ring]}, "altitude": None, "floors": None,
                     "building": building, "levels": levels},
        "building": building, "levels": levels,
        "precision": 7, "cells": ["dppnhf6", "dppnhf7"], "version": 1,
        "manifest_url": "https://registry.example.org/v1/manifests/lab", "manifest_sha256": "ab" * 32,
        "lease_expires_at": 1798073504.658815, "host": "lab.cmu.example.org", "port": 443,
    }  # fmt: skip
    park = {**svc, "service_id": "park", "organization": {**svc["organization"], "domain": None},
            "coverage": None, "building": None, "levels": None, "cells": []}  # fmt: skip
    answer = {"apex": "vps.example.org", "precision": 7, "truncated": False, "services": [svc, park]}
    config = {"tiles": {"url": "https://tiles.example.org/{z}/{x}/{y}.png", "attribution": "(c) OpenStreetMap"}}
    invalid = [
        ("services", {**answer, "next": None}, "next"),
        ("services", {k: v for k, v in answer.items() if k != "truncated"}, "truncated"),
        ("services", {**answer, "truncated": "false"}, "truncated"),
        ("services", {**answer, "services": [{**svc, "port": 70000}]}, "services.0.port"),
        ("services", {**answer, "services": [{**svc, "manifest_sha256": "AB" * 32}]}, "services.0.manifest_sha256"),
        ("services", {**answer, "services": [{**svc, "organization": {"slug": "cmu", "name": "CMU"}}]},
         "services.0.organization.domain"),
        ("services", {**answer, "services": [svc, {**park, "cells": "dppnhf6"}]}, "services.1.cells"),
        ("services", {**answer, "services": [{**svc, "levels": {"name": "Ground"}}]}, "services.0.levels"),
        ("services", {**answer, "services": [{**svc, "version": 0}]}, "services.0.version"),
        ("services", {**answer, "services": [{**svc, "secret": "x"}]}, "services.0.secret"),
        ("config", {"tiles": {"url": 5, "attribution": ""}}, "tiles.url"),
        ("config", {}, "tiles"),
    ]  # fmt: skip
    out = _body_cases([("services", answer), ("services", {**answer, "truncated": True, "services": []}),
                       ("config", config), ("config", {"tiles": {"url": None, "attribution": ""}})], invalid,
                      {"services": ExplorerServices, "config": ExplorerConfig})  # fmt: skip
    return {"description": "answers of GET /v1/explorer/services (kind services) and GET /v1/explorer/config "
            "(kind config), protocol section 19: accepted as they are, refused naming the field", **out}  # fmt: skip


def build_all() -> dict[str, dict]:
    from tests.vectors.generate_bodies import build_bodies

    return {
        **build_bodies(),
        "nodeinfo_bodies.json": nodeinfo_vectors(),
        "explorer_answers.json": explorer_vectors(),
        "waypoints.json": waypoint_vectors(),
        "geocell_names.json": geocell_vectors(),
        "query_cells.json": query_vectors(),
        "coverings.json": covering_vectors(),
        "manifest_signatures.json": manifest_vectors(),
        "dnssd_records.json": dnssd_vectors(),
        "node_requests.json": node_request_vectors(),
        "access_tokens.json": access_token_vectors(),
        "pose_conversions.json": pose_vectors(),
        "coverage_levels.json": levels_vectors(),
        "client_levels.json": client_levels_vectors(),
        "client_floors.json": client_floors_vectors(),
    }


def render(data: dict) -> str:
    return json.dumps(data, indent=1, sort_keys=True, ensure_ascii=False) + "\n"


if __name__ == "__main__":
    sys.path.insert(0, str(HERE.parent.parent))
    from tests.vectors.generate_client import build_client  # client-side vectors, compared with a tolerance

    for name, data in {**build_all(), **build_client()}.items():
        (HERE / name).write_text(render(data), encoding="utf-8")
        print(f"wrote {name}", file=sys.stderr)
