"""The openflame command, run as a user runs it (a real subprocess)."""

import json
import subprocess
import sys
from pathlib import Path

from tests.conftest import load_vectors

V = load_vectors("manifest_signatures.json")
COV = load_vectors("coverings.json")
OPENFLAME = [sys.executable, "-m", "openflame.cli"]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*OPENFLAME, *args], capture_output=True, text=True, timeout=120)


def test_help_lists_groups():
    out = run("--help")
    assert out.returncode == 0
    for group in ("geo", "manifest", "demo"):
        assert group in out.stdout


def test_geo_cells_prints_names():
    out = run("geo", "cells", "--lat", "40.4433", "--lon", "-79.9436", "--radius", "30", "--apex", "vps.example.org")
    assert out.returncode == 0, out.stderr
    names = json.loads(out.stdout)
    assert "d.vps.example.org" in names and all(n.endswith(".vps.example.org") for n in names)
    assert len([n for n in names if n.count(".") == 9]) >= 1  # precision-7 names: 7 labels + apex


def test_geo_cells_too_large_fails_with_reason():
    out = run("geo", "cells", "--lat", "89.999", "--lon", "0", "--radius", "300")
    assert out.returncode == 2 and "HTTP discovery" in out.stderr


def test_geo_cover(tmp_path: Path):
    case = next(c for c in COV["cases"] if c["name"] == "building_100m")
    f = tmp_path / "b.geojson"
    f.write_text(json.dumps({"type": "Feature", "properties": {}, "geometry": case["geometry"]}))
    out = run("geo", "cover", str(f), "--apex", "vps.example.org")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == [".".join(reversed(c)) + ".vps.example.org" for c in case["cells"]]
    bad = tmp_path / "bad.geojson"
    bad.write_text(json.dumps(COV["invalid"][0]["geometry"]))
    out = run("geo", "cover", str(bad))
    assert out.returncode == 2 and "Self-intersection" in out.stderr


def test_manifest_verify(tmp_path: Path):
    keys = tmp_path / "keys.json"
    keys.write_text(json.dumps(V["keyset"]))
    good = tmp_path / "m.json"
    good.write_text(V["valid"]["document"])
    out = run("manifest", "verify", str(good), "--keys", str(keys), "--sha256", V["valid"]["sha256"])
    # The vector manifest expired on 2026-06-08 (its vectors fix "now" at 2026-06-01): the real clock refuses it.
    assert out.returncode == 1 and "rejected: expired" in out.stderr
    tampered = tmp_path / "t.json"
    tampered.write_text(next(a for a in V["attacks"] if a["name"] == "tampered_body")["document"])
    out = run("manifest", "verify", str(tampered), "--keys", str(keys))
    assert out.returncode == 1 and "bad_signature" in out.stderr


def test_keygen_sign_verify_roundtrip(tmp_path: Path):
    key = tmp_path / "reg.pem"
    out = run("manifest", "keygen", str(key))
    assert out.returncode == 0, out.stderr
    (tmp_path / "keys.json").write_text(out.stdout)
    body = json.loads(V["valid"]["document"])["signed"]
    body["expires"] = "2099-01-01T00:00:00Z"
    (tmp_path / "body.json").write_text(json.dumps(body))
    out = run("manifest", "sign", str(tmp_path / "body.json"), "--key", str(key), "--out", str(tmp_path / "s.json"))
    assert out.returncode == 0, out.stderr
    out = run("manifest", "verify", str(tmp_path / "s.json"), "--keys", str(tmp_path / "keys.json"))
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["service_id"] == "cmu-lab-a"
    assert run("manifest", "keygen", str(key)).returncode == 2  # never overwrite a key
    body["version"] = 0
    (tmp_path / "bad.json").write_text(json.dumps(body))
    out = run("manifest", "sign", str(tmp_path / "bad.json"), "--key", str(key))
    assert out.returncode == 2 and "version" in out.stderr


def test_demo_runs():
    out = run("demo", "--protocol-only")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout.strip().splitlines()[-1].removeprefix("summary: "))
    assert summary["found"] == 3
    assert [s["meets_error_circle"] for s in summary["verified"]] == [True, True, False]
    assert "tampered manifest is refused: bad_signature" in out.stdout
