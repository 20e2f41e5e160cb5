"""The client-side vector files (selector, stitcher, geometry, the client's checks) are what the
Python SDK produces now, within a tolerance (numpy's last bits may differ between machines); the
TypeScript SDK checks every case of them too (client-sdk/ts/test/client-vectors.test.ts)."""

import json
import math

import pytest

from tests.conftest import VECTORS
from tests.vectors.generate_client import build_client


def _close(a, b, path="") -> None:
    if isinstance(a, float) or isinstance(b, float):
        assert isinstance(a, (int, float)) and isinstance(b, (int, float)), path
        assert math.isclose(a, b, rel_tol=1e-7, abs_tol=1e-9), f"{path}: {a} != {b}"
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{path}: keys differ"
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), f"{path}: lengths differ"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _close(x, y, f"{path}[{i}]")
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


@pytest.mark.parametrize("name", sorted(build_client()))
def test_client_vectors_are_current(name):
    """Regenerate with `python tests/vectors/generate.py` after a deliberate change."""
    committed = json.loads((VECTORS / name).read_text(encoding="utf-8"))
    _close(json.loads(json.dumps(build_client()[name])), committed, name)


def test_close_can_fail():
    with pytest.raises(AssertionError):
        _close({"x": [1.0, 2.0]}, {"x": [1.0, 2.001]})
