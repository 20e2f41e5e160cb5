"""Helpers for the tests that drive the TypeScript SDK (client-sdk/ts): its build and Node."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

TS = Path(__file__).resolve().parent.parent / "client-sdk" / "ts"


def npm() -> str:
    exe = shutil.which("npm")
    if exe is None:  # fail, never skip: CI must run the TypeScript suite
        pytest.fail("npm is not installed; the TypeScript SDK's tests need Node 20 and npm (make setup)")
    if not (TS / "node_modules").is_dir():
        pytest.fail(f"{TS}/node_modules is missing: run `npm ci` there (make setup does)")
    return exe


def build() -> Path:
    """Compile the SDK and its bundle (tsc + esbuild); returns client-sdk/ts/dist."""
    r = subprocess.run([npm(), "run", "--silent", "build"], cwd=TS, capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        pytest.fail(f"npm run build failed:\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}")
    return TS / "dist"
