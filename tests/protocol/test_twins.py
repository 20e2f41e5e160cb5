"""Every module of ``openflame.protocol`` (client-sdk/src/openflame/protocol/) has a TypeScript twin
of the same name in client-sdk/ts/src/protocol/, or a stated exemption with its reason; and every
TypeScript protocol module has a Python twin or an exemption. An exemption for a module that has a
twin, or for one that does not exist, is stale and fails too (the vector files are held to the
same rule: tests/protocol/test_vectors_current.py)."""

from __future__ import annotations

from pathlib import Path

from tests.conftest import ROOT

PY_DIR = ROOT / "client-sdk" / "src" / "openflame" / "protocol"
TS_DIR = ROOT / "client-sdk" / "ts" / "src" / "protocol"

#: Python protocol modules with no TypeScript twin, and why.
PYTHON_ONLY: dict[str, str] = {
    "access": "access tokens are issued by an organization's issuer and checked by its nodes; an app holds one "
    "as an opaque string (the vectors in access_tokens.json are checked by Python)",
    "api": "the registry API's bodies; the web SDK reads only the discovery answer, whose row is "
    "localization.ts's DiscoveryRow (no protocol/api.ts of its own yet)",
    "envelope": "the one envelope parser; TypeScript's is in verify.ts, beside the verifier that uses it",
    "geodesy": "ECEF and ENU by PROJ; the few formulas the web SDK needs are in pose.ts (geodeticToEcef, "
    "ecefFromEnuRotation), held to the same pose_conversions.json",
    "publication": "the registry-to-DNS-part contract: both ends are Python processes",
    "registration": "service specs and node-signed requests, written by organizations' tools and nodes (Python)",
    "signing": "manifest signing is the registry's; TypeScript only verifies (verify.ts is ManifestVerifier's twin)",
}
#: TypeScript protocol modules with no Python twin, and why.
TS_ONLY: dict[str, str] = {
    "bytes": "hex and SHA-256 (WebCrypto) helpers: Python has bytes.hex and hashlib",
    "errors": "the protocol layer's error classes: each Python module raises its own",
    "index": "the package's exports (export * as geocell from ...)",
    "validate": "a small validator in the style of pydantic, which the Python models use",
    "verify": "ManifestVerifier of signing.py with the envelope parser of envelope.py",
}


def modules(folder: Path, suffix: str) -> set[str]:
    return {p.stem for p in folder.glob(f"*{suffix}") if not p.stem.startswith("_") and not p.name.endswith(".d.ts")}


def twin_problems(py_dir: Path, ts_dir: Path, python_only: dict[str, str], ts_only: dict[str, str]) -> list[str]:
    py, ts = modules(py_dir, ".py"), modules(ts_dir, ".ts")
    out = []
    for name in sorted(py - ts - python_only.keys()):
        out.append(f"protocol/{name}.py has no twin {ts_dir.name}/{name}.ts and no exemption (PYTHON_ONLY)")
    for name in sorted(ts - py - ts_only.keys()):
        out.append(f"{ts_dir.name}/{name}.ts has no twin protocol/{name}.py and no exemption (TS_ONLY)")
    for name in sorted(python_only.keys() & ts):
        out.append(f"PYTHON_ONLY[{name!r}] is stale: {name}.ts exists")
    for name in sorted(python_only.keys() - py):
        out.append(f"PYTHON_ONLY[{name!r}] is stale: there is no protocol/{name}.py")
    for name in sorted(ts_only.keys() & py):
        out.append(f"TS_ONLY[{name!r}] is stale: {name}.py exists")
    for name in sorted(ts_only.keys() - ts):
        out.append(f"TS_ONLY[{name!r}] is stale: there is no {name}.ts")
    for name, why in [*python_only.items(), *ts_only.items()]:
        if len(why.split()) < 4:
            out.append(f"the exemption of {name} gives no reason")
    return out


def test_every_protocol_module_has_a_twin_or_a_stated_exemption() -> None:
    assert PY_DIR.is_dir() and TS_DIR.is_dir()
    problems = twin_problems(PY_DIR, TS_DIR, PYTHON_ONLY, TS_ONLY)
    assert not problems, "\n".join(problems)


def _tree(tmp_path: Path, py: list[str], ts: list[str]) -> tuple[Path, Path]:
    (tmp_path / "py").mkdir()
    (tmp_path / "ts").mkdir()
    for n in py:
        (tmp_path / "py" / f"{n}.py").write_text("")
    for n in ts:
        (tmp_path / "ts" / f"{n}.ts").write_text("")
    return tmp_path / "py", tmp_path / "ts"


def test_a_module_without_twin_or_exemption_fails(tmp_path: Path) -> None:
    py, ts = _tree(tmp_path, ["__init__", "geocell", "files", "landmarks"], ["geocell", "index", "x.d"])
    why = "a browser writes no files"
    problems = twin_problems(py, ts, {"files": why}, {"index": "the package's exports here"})
    assert problems == ["protocol/landmarks.py has no twin ts/landmarks.ts and no exemption (PYTHON_ONLY)"]
    (ts / "landmarks.ts").write_text("")
    assert twin_problems(py, ts, {"files": why}, {"index": "the package's exports here"}) == []


def test_a_stale_or_unexplained_exemption_fails(tmp_path: Path) -> None:
    py, ts = _tree(tmp_path, ["geocell", "files"], ["geocell", "files", "index"])
    problems = twin_problems(py, ts, {"files": "a browser writes no files", "gone": "a module since removed"},
                             {"index": "why"})  # fmt: skip
    assert problems == [
        "PYTHON_ONLY['files'] is stale: files.ts exists",
        "PYTHON_ONLY['gone'] is stale: there is no protocol/gone.py",
        "the exemption of index gives no reason",
    ]
