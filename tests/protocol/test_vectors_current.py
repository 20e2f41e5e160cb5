from tests.conftest import VECTORS
from tests.vectors.generate import build_all, render


def test_vectors_are_current():
    """The committed vector files are what the implementation produces (run generate.py to refresh)."""
    for name, data in build_all().items():
        assert (VECTORS / name).read_text(encoding="utf-8") == render(data), f"{name} is stale"
