"""Shared fixtures: where the protocol test vectors and the shared data live."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
VECTORS = ROOT / "tests" / "vectors"
SHARED = Path(os.environ.get("OPENFLAME_SHARED", ROOT.parent / "shared"))


def load_vectors(name: str) -> Any:
    return json.loads((VECTORS / name).read_text(encoding="utf-8"))


@pytest.fixture(scope="session")
def vectors():
    return load_vectors
