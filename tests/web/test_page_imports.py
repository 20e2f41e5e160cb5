"""Where each page's code may import from (docs/decisions.md, "Each page with its part"): a page's
TypeScript imports files of its own npm workspace only (the folder with its package.json), and
other code by package name, a package that workspace's package.json declares. So the node page
and the explorer reach the SDK as ``@openflame/sdk`` and the shared code as
``@openflame/web-common/...``, never by a path into another part's folder. No browser, no build:
the sources are read as text."""

from __future__ import annotations

import json
import re
from pathlib import Path

from tests.conftest import ROOT

#: The workspaces that hold pages (and the shared code), relative to the root.
WORKSPACES = ("vps-node/web", "registry/web", "client-sdk/web-common", "client-sdk/ts")
#: Where their page code is (client-sdk/ts: its example pages only; src/ is the SDK itself).
PAGE_CODE = {"client-sdk/ts": "web"}
SPEC = re.compile(r"""^(?:import|export)\s+(?:type\s+)?(?:[\w*{}\s,$]+?\s+from\s+)?["']([^"']+)["']""", re.M)


def package_of(spec: str) -> str:
    parts = spec.split("/")
    return "/".join(parts[:2]) if spec.startswith("@") else parts[0]


def violations(root: Path) -> list[str]:
    out = []
    root_ws = json.loads((root / "package.json").read_text())["workspaces"]
    for ws in WORKSPACES:
        if ws not in root_ws:
            out.append(f"{ws}: not a workspace of the root package.json")
        pkg = json.loads((root / ws / "package.json").read_text())
        declared = {*pkg.get("dependencies", {}), *pkg.get("devDependencies", {})}
        files = sorted((root / ws / PAGE_CODE.get(ws, "")).rglob("*.ts"))
        if not files:
            out.append(f"{ws}: no TypeScript (the rule checks nothing)")
        for f in files:
            if "node_modules" in f.parts:
                continue
            for spec in SPEC.findall(f.read_text(encoding="utf-8")):
                where = f"{f.relative_to(root)}: {spec!r}"
                if spec.startswith("."):
                    target = (f.parent / spec).resolve()
                    if not target.is_relative_to((root / ws).resolve()):
                        out.append(f"{where} leaves the workspace {ws}")
                elif package_of(spec) not in declared:
                    out.append(f"{where}: {package_of(spec)} is not declared in {ws}/package.json")
    return out


def test_pages_import_their_own_workspace_and_declared_packages_only():
    assert violations(ROOT) == []


def test_a_path_into_another_part_and_an_undeclared_package_are_caught(tmp_path: Path):
    for ws in WORKSPACES:
        (tmp_path / ws / PAGE_CODE.get(ws, "")).mkdir(parents=True, exist_ok=True)
        (tmp_path / ws / "package.json").write_text(json.dumps({"dependencies": {"@openflame/sdk": "0.1.0"}}))
        (tmp_path / ws / PAGE_CODE.get(ws, "") / "ok.ts").write_text(
            'import { x } from "./near.js";\nimport type { nodeinfo } from "@openflame/sdk";\n')
    (tmp_path / "package.json").write_text(json.dumps({"workspaces": list(WORKSPACES)}))
    assert violations(tmp_path) == []
    (tmp_path / "vps-node/web/page.ts").write_text(
        'import "../../client-sdk/web-common/common.css";\nimport * as L from "leaflet";\n')
    found = violations(tmp_path)
    assert len(found) == 2, found
    assert "leaves the workspace vps-node/web" in found[0] and "leaflet is not declared" in found[1]
