"""Helpers for the tests that drive the TypeScript SDK (client-sdk/ts) and the pages (the Node
workspaces of the root package.json): their build and Node."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TS = ROOT / "client-sdk" / "ts"
#: Each page folder the build writes: the parts' package data, the SDK's examples in its dist.
PAGES = {
    "node": ROOT / "vps-node" / "src" / "openflame" / "node" / "pages",
    "registry": ROOT / "registry" / "src" / "openflame" / "registry" / "pages",
    "ar": TS / "dist" / "web" / "ar",
    "bench": TS / "dist" / "web" / "bench",
}


def npm() -> str:
    exe = shutil.which("npm")
    if exe is None:  # fail, never skip: CI must run the TypeScript suite
        pytest.fail("npm is not installed; the TypeScript SDK's tests need Node 20 and npm (make setup)")
    if not (ROOT / "node_modules").is_dir():
        pytest.fail(f"{ROOT}/node_modules is missing: run `npm ci` at the repository root (make setup does)")
    return exe


def build() -> Path:
    """Compile the SDK, its bundle and every page (tsc + esbuild: `npm run build` at the repository
    root); returns client-sdk/ts/dist."""
    r = subprocess.run([npm(), "run", "--silent", "build"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        pytest.fail(f"npm run build failed:\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}")
    return TS / "dist"


def pages(into: Path) -> Path:
    """Build everything (:func:`build`) and copy each page folder to ``into/<page>/``: a folder the
    parts' web assets setting (and ``$OPENFLAME_WEB_DIR``) can name, one subfolder per part."""
    build()
    for name, src in PAGES.items():
        shutil.copytree(src, into / name)
    return into
