"""Extracting an uploaded or downloaded zip (Polycam's export, Record3D's ``.r3d``) with bounds.

Refused before anything is written: a member name that is absolute, has a ``..`` part, a drive
letter or a NUL; a symbolic link; more than ``max_members`` members; more than ``max_bytes``
declared in all; a member whose declared size is over ``max_ratio`` times its compressed size
(a compression bomb). While extracting, each member is counted as it is inflated, so a member
that inflates past what it declared (a forged header) stops the extraction too.

Members are written into a temporary sibling of ``dest`` that is renamed into place when the
whole archive is out, so a refused or interrupted extraction leaves nothing at ``dest``. A
finished extraction records the archive's size and modification time (``.openflame-zip``):
extracting the same archive again reuses it (resumable work directories).
"""

from __future__ import annotations

import json
import os
import shutil
import stat
import tempfile
import zipfile
from pathlib import Path, PurePosixPath

from . import CaptureError

MAX_MEMBERS = 200_000
MAX_BYTES = 32 << 30
MAX_RATIO = 200.0
_STAMP = ".openflame-zip"
_CHUNK = 1 << 20


def _check_name(name: str, archive: Path) -> PurePosixPath:
    n = name.replace("\\", "/")
    p = PurePosixPath(n)
    if "\x00" in n or n.startswith("/") or (len(n) > 1 and n[1] == ":") or ".." in p.parts:
        raise CaptureError(f"{archive}: member {name!r} would be written outside the capture (refused)")
    return p


def extract(
    archive: Path,
    dest: Path,
    *,
    max_members: int = MAX_MEMBERS,
    max_bytes: int = MAX_BYTES,
    max_ratio: float = MAX_RATIO,
) -> Path:
    archive, dest = Path(archive), Path(dest)
    st = archive.stat()
    stamp = {"archive": str(archive.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    if (dest / _STAMP).is_file():
        try:
            if json.loads((dest / _STAMP).read_text(encoding="utf-8")) == stamp:
                return dest
        except ValueError:
            pass
        shutil.rmtree(dest)
    elif dest.exists():
        shutil.rmtree(dest)  # an unfinished earlier extraction (no stamp): start again
    try:
        zf = zipfile.ZipFile(archive)
    except (zipfile.BadZipFile, OSError) as e:
        raise CaptureError(f"{archive}: not a readable zip ({e})") from None
    with zf:
        infos = zf.infolist()
        if len(infos) > max_members:
            raise CaptureError(f"{archive}: {len(infos)} members, more than the {max_members} allowed")
        total = 0
        for i in infos:
            _check_name(i.filename, archive)
            mode = i.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise CaptureError(f"{archive}: member {i.filename!r} is a symbolic link (refused)")
            total += i.file_size
            if i.file_size > 1 << 16 and i.file_size > max_ratio * max(i.compress_size, 1):
                raise CaptureError(
                    f"{archive}: member {i.filename!r} inflates {i.file_size / max(i.compress_size, 1):.0f}x "
                    f"(over {max_ratio:.0f}x: a compression bomb?)"
                )
        if total > max_bytes:
            raise CaptureError(f"{archive}: {total} bytes uncompressed, more than the {max_bytes} allowed")
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=dest.parent, prefix=f".{dest.name}.tmp"))
        try:
            written = 0
            for i in infos:
                rel = _check_name(i.filename, archive)
                target = tmp.joinpath(*rel.parts)
                if i.is_dir():
                    target.mkdir(parents=True, exist_ok=True)
                    continue
                target.parent.mkdir(parents=True, exist_ok=True)
                n = 0
                try:
                    with zf.open(i) as src, open(target, "wb") as out:
                        while chunk := src.read(_CHUNK):
                            n += len(chunk)
                            written += len(chunk)
                            if n > i.file_size or written > max_bytes:
                                raise CaptureError(
                                    f"{archive}: member {i.filename!r} inflates past its declared size (refused)"
                                )
                            out.write(chunk)
                except (zipfile.BadZipFile, OSError, EOFError) as e:  # truncated archive, bad CRC
                    raise CaptureError(f"{archive}: member {i.filename!r} cannot be read ({e})") from None
            (tmp / _STAMP).write_text(json.dumps(stamp), encoding="utf-8")
            os.replace(tmp, dest)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return dest
