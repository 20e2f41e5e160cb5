"""The SDK is what an app installs: its declared dependencies cover what its code imports, and
it installs and discovers services on its own, with no server part, OpenCV, matplotlib,
pycolmap or tqdm in the environment."""

from __future__ import annotations

import ast
import json
import re
import shutil
import subprocess
import sys
import tomllib
import venv
from datetime import timedelta
from importlib.metadata import packages_distributions
from pathlib import Path

import pytest

from openflame.protocol import covering, dnssd
from openflame.protocol.coverage import parse_coverage
from openflame.protocol.keys import KeySet
from openflame.protocol.signing import manifest_digest, sign_manifest
from openflame.testbed.peers import DnsServer, HttpServer
from tests.conftest import ROOT

from .helpers import APEX, LAT, LON, REG, room_polygon, service_manifest

SDK = ROOT / "client-sdk"
NEVER = {"cv2", "matplotlib", "pycolmap", "tqdm", "fastapi", "sqlalchemy", "onnxruntime"}


def _declared() -> set[str]:
    deps = tomllib.loads((SDK / "pyproject.toml").read_text())["project"]["dependencies"]
    return {re.split(r"[<>=!~ \[;]", d, maxsplit=1)[0].lower().replace("_", "-") for d in deps}


def _imports() -> dict[str, set[str]]:
    """Top-level modules the SDK's code imports, with the files that import them."""
    out: dict[str, set[str]] = {}
    for path in (SDK / "src").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for n in names:
                out.setdefault(n, set()).add(str(path.relative_to(SDK)))
    return out


def test_declared_dependencies_cover_what_the_sdk_imports() -> None:
    imports = _imports()
    dists = packages_distributions()
    declared = _declared()
    missing, forbidden = {}, {}
    for module, files in imports.items():
        top = module.split(".")[0]
        if top in sys.stdlib_module_names or top == "__future__":
            continue
        if top == "openflame":
            part = module.split(".")[1] if "." in module else ""
            if part not in ("protocol", "common", "client", "cli"):
                forbidden[module] = sorted(files)  # a server part, the servers' plumbing or the testbed
            continue
        if top in NEVER:
            forbidden[module] = sorted(files)
        owners = {d.lower().replace("_", "-") for d in dists.get(top, [top])}
        if not owners & declared:
            missing[module] = sorted(files)
    assert not forbidden, f"the SDK imports what an app must not need: {forbidden}"
    assert not missing, f"imported but not declared in client-sdk/pyproject.toml: {missing}"
    # And nothing declared that the code does not use (every dependency is imported somewhere).
    used = {d.lower().replace("_", "-") for m in imports for d in dists.get(m.split(".")[0], [])}
    assert declared <= used, f"declared but never imported: {sorted(declared - used)}"


@pytest.mark.slow
def test_the_sdk_alone_installs_and_discovers(tmp_path: Path) -> None:
    env_dir = tmp_path / "app-venv"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    src = shutil.copytree(SDK, tmp_path / "client-sdk", ignore=shutil.ignore_patterns("build", "*.egg-info", "ts"))
    pip = subprocess.run(  # from a copy: a build writes into the source tree
        [str(py), "-m", "pip", "install", "-q", "-c", str(ROOT / "constraints.txt"), str(src)],
        capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert pip.returncode == 0, pip.stderr[-3000:]
    listed = subprocess.run([str(py), "-m", "pip", "list", "--format=json"], capture_output=True, text=True)
    installed = {p["name"].lower() for p in json.loads(listed.stdout)}
    assert "openflame-sdk" in installed
    bad = installed & {"opencv-python-headless", "opencv-python", "matplotlib", "pycolmap", "tqdm",
                       "openflame-registry", "openflame-dns", "openflame-vps-node", "openflame-testbed",
                       "openflame-server", "pydantic-settings", "fastapi", "starlette"}  # fmt: skip
    assert not bad, f"the SDK pulled in {sorted(bad)}"
    imp = subprocess.run([str(py), "-c", "import openflame.client.session, openflame.protocol"], capture_output=True)
    assert imp.returncode == 0, imp.stderr

    # A real discovery: the SDK's `openflame discover` against DNS and manifest servers on loopback.
    docs: dict[str, bytes] = {}
    http = HttpServer({("GET", "/v1/manifests/"): lambda h, b: (200, "application/json", docs["lab-a"])})
    geom = room_polygon(-79.94380)
    doc = sign_manifest(service_manifest("lab-a", "robotics.example.edu", geom, expires_in=timedelta(days=1)), [REG])
    docs["lab-a"] = doc
    inst = dnssd.ServiceInstance("lab-a", "vps.robotics.example.edu", 443, f"{http.url}/v1/manifests/lab-a",
                                 manifest_digest(doc), 1)  # fmt: skip
    cells = covering.cover_polygon(parse_coverage(geom)).cells
    dns_server = DnsServer(APEX, dnssd.records_for_service(inst, cells, APEX))
    ks = KeySet()
    ks.add(REG.public_key)
    (tmp_path / "keys.json").write_text(json.dumps(ks.to_dict()))
    try:
        out = subprocess.run(
            [str(env_dir / "bin" / "openflame"), "discover", "--lat", str(LAT), "--lon", str(LON), "--radius", "20",
             "--apex", APEX, "--keys", str(tmp_path / "keys.json"), "--registry-url", http.url,
             "--nameserver", "127.0.0.1", "--port", str(dns_server.port), "--state-dir", str(tmp_path / "state")],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    finally:
        dns_server.close()
        http.close()
    assert out.returncode == 0, out.stderr
    found = json.loads(out.stdout)
    assert [s["service_id"] for s in found["services"]] == ["lab-a"], found
