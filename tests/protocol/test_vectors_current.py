import json
import math

from tests.conftest import ROOT, VECTORS
from tests.vectors.generate import build_all, render

#: Floats may differ in their last bits between CPUs and numpy/BLAS builds (CI's machine and this
#: one disagree on the 16th digit of one pose); any real change to a wire format or a computation
#: moves a value far more than this, or changes a key, a string, an integer or a length.
REL, ABS = 1e-12, 1e-12


def _differences(old, new, path="$"):
    if type(old) is not type(new):
        yield f"{path}: {type(old).__name__} -> {type(new).__name__}"
    elif isinstance(old, dict):
        if old.keys() != new.keys():
            yield f"{path}: keys {sorted(old.keys() ^ new.keys())}"
        for k in old.keys() & new.keys():
            yield from _differences(old[k], new[k], f"{path}.{k}")
    elif isinstance(old, list):
        if len(old) != len(new):
            yield f"{path}: length {len(old)} -> {len(new)}"
        for i, (a, b) in enumerate(zip(old, new, strict=False)):
            yield from _differences(a, b, f"{path}[{i}]")
    elif isinstance(old, float):
        if not math.isclose(old, new, rel_tol=REL, abs_tol=ABS):
            yield f"{path}: {old!r} -> {new!r}"
    elif old != new:
        yield f"{path}: {old!r} -> {new!r}"


def test_vectors_are_current():
    """The committed vector files are what the implementation produces (run generate.py to
    refresh): byte for byte, or equal but for floats' last bits."""
    for name, data in build_all().items():
        committed = (VECTORS / name).read_text(encoding="utf-8")
        fresh = render(data)
        if committed == fresh:
            continue
        diff = list(_differences(json.loads(committed), json.loads(fresh)))
        assert not diff, f"{name} is stale: " + "; ".join(diff[:10])


def test_the_comparison_catches_a_real_change():
    """The tolerance is for last bits only: a changed digit, key, type or length is stale."""
    base = {"p": [1.0, 2.5], "n": 3, "s": "x"}
    assert not list(_differences(base, {"p": [1.0 + 1e-15, 2.5], "n": 3, "s": "x"}))
    for changed in (
        {"p": [1.0 + 1e-9, 2.5], "n": 3, "s": "x"},
        {"p": [1.0], "n": 3, "s": "x"},
        {"p": [1.0, 2.5], "n": 4, "s": "x"},
        {"p": [1.0, 2.5], "n": 3.0, "s": "x"},
        {"p": [1.0, 2.5], "n": 3, "s": "y"},
        {"p": [1.0, 2.5], "n": 3},
    ):
        assert list(_differences(base, changed)), changed


def test_protocol_version_is_the_documents():
    """``PROTOCOL_VERSION`` is the version docs/protocol.md's heading states."""
    from openflame.protocol import PROTOCOL_VERSION

    heading = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8").splitlines()[0]
    assert heading.endswith(f"version {PROTOCOL_VERSION}"), heading
