"""Map versions: a map directory that ``openflame node update`` / ``align --replace`` give new
versions without touching the one being served.

A map directory is a bundle (``bundle.py``). It is version 1 as ``node build`` wrote it. Each
later version is a whole bundle in ``versions/<N>/`` inside it, and ``current.json`` names the
one in service::

    MAP/metadata.json, reconstruction/, features/ ...   version 1 (what build wrote)
    MAP/versions/2/ ...                                   version 2 (a whole bundle)
    MAP/current.json   {"format": "openflame-map-versions/1", "version": 2, "path": "versions/2"}

A new version is written completely (a temporary sibling renamed into ``versions/``) before the
pointer is replaced with ``os.replace``, so a reader sees the old version or the new one, never a
part; the older versions stay where they are (a rollback is a pointer write, ``set_current``).
Writers hold an exclusive lock (``.versions.lock``), so two updates of one map run one after the
other. Waypoints live beside the map directory (``MAP.waypoints.json``), not in a version.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from openflame.common.files import write_atomic_text

POINTER = "current.json"
VERSIONS = "versions"
POINTER_FORMAT = "openflame-map-versions/1"
#: The pointer is a few dozen bytes; anything larger is not one.
MAX_POINTER_BYTES = 4096


@dataclass(frozen=True)
class Resolved:
    root: Path  # the map directory as configured
    path: Path  # the bundle of the version in service
    version: int


def _version_of_meta(path: Path) -> int:
    try:
        v = json.loads((path / "metadata.json").read_text(encoding="utf-8")).get("version", 1)
    except (OSError, ValueError):
        return 1
    return v if isinstance(v, int) and v >= 1 else 1


def resolve(root: Path) -> Resolved:
    """The version in service of the map directory ``root`` (``root`` itself without a pointer)."""
    root = Path(root)
    ptr = root / POINTER
    if not ptr.exists():
        return Resolved(root, root, _version_of_meta(root))
    try:
        raw = ptr.read_bytes()[: MAX_POINTER_BYTES + 1]
        if len(raw) > MAX_POINTER_BYTES:
            raise ValueError("too large")
        doc = json.loads(raw)
        version, rel = doc["version"], doc["path"]
        if doc.get("format") != POINTER_FORMAT or not isinstance(version, int) or version < 1:
            raise ValueError("not a version pointer")
        if not isinstance(rel, str) or (rel != "." and rel != f"{VERSIONS}/{version}"):
            raise ValueError(f"path {rel!r} is not '.' or '{VERSIONS}/{version}'")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{ptr}: not a map version pointer ({e}); fix or remove it") from None
    path = root if rel == "." else root / rel
    if not (path / "metadata.json").is_file():
        raise ValueError(f"{ptr} names version {version} at {path}, which holds no bundle")
    return Resolved(root, path, version)


def version_dir(root: Path, version: int) -> Path:
    return Path(root) / VERSIONS / str(version)


def known_versions(root: Path) -> list[int]:
    """Every version the map directory holds (1 is the directory itself)."""
    root = Path(root)
    out = [1] if (root / "metadata.json").is_file() else []
    d = root / VERSIONS
    if d.is_dir():
        out += sorted(int(p.name) for p in d.iterdir() if p.name.isdigit() and (p / "metadata.json").is_file())
    return sorted(set(out))


def next_version(root: Path) -> int:
    have = known_versions(root)
    return max([*have, resolve(root).version]) + 1 if have else 1


def set_current(root: Path, version: int) -> Resolved:
    """Serve ``version`` (it must exist): the pointer replaced atomically."""
    root = Path(root)
    rel = "." if version == 1 and not version_dir(root, 1).exists() else f"{VERSIONS}/{version}"
    if not (root / rel / "metadata.json").is_file():
        raise ValueError(f"{root} has no version {version} (it has {known_versions(root)})")
    body = {"format": POINTER_FORMAT, "version": version, "path": rel}
    write_atomic_text(root / POINTER, json.dumps(body) + "\n")
    return resolve(root)


@contextlib.contextmanager
def writer_lock(root: Path) -> Iterator[None]:
    """One writer of a map directory's versions at a time (a second waits for the first)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".versions.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
