"""The QuickTime metadata of an MP4/MOV (``moov/meta`` with an ``mdta`` handler: ``keys`` +
``ilst``, the form iPhones and ``ffmpeg -movflags use_metadata_tags`` write), read without
decoding the video, with bounds (a ``moov`` over 64 MiB, or boxes that do not nest, give {}).

:func:`focal_35mm` reads ``com.apple.quicktime.camera.focal_length.35mm_equivalent``: the
focal length as on a 36 mm wide frame, so ``f_px = f35 / 36 x the long side`` (as the photos'
EXIF in ``node/images.py``).
"""

from __future__ import annotations

import struct
from pathlib import Path

MAX_MOOV = 64 << 20
FOCAL_KEY = "com.apple.quicktime.camera.focal_length.35mm_equivalent"


def _boxes(data: bytes, start: int = 0, end: int | None = None):
    """(type, payload start, payload end) of the boxes in ``data[start:end]``."""
    end = len(data) if end is None else end
    i = start
    while i + 8 <= end:
        size, typ = struct.unpack(">I4s", data[i : i + 8])
        head = 8
        if size == 1:
            if i + 16 > end:
                return
            size = struct.unpack(">Q", data[i + 8 : i + 16])[0]
            head = 16
        elif size == 0:
            size = end - i
        if size < head or i + size > end:
            return
        yield typ, i + head, i + size
        i += size


def _read_moov(path: Path) -> bytes | None:
    with open(path, "rb") as f:
        f.seek(0, 2)
        n = f.tell()
        pos = 0
        while pos + 8 <= n:
            f.seek(pos)
            h = f.read(16)
            size, typ = struct.unpack(">I4s", h[:8])
            head = 8
            if size == 1:
                size, head = struct.unpack(">Q", h[8:16])[0], 16
            elif size == 0:
                size = n - pos
            if size < head:
                return None
            if typ == b"moov":
                if size > MAX_MOOV:
                    return None
                f.seek(pos)
                return f.read(size)
            pos += size
    return None


def metadata(path: Path) -> dict[str, object]:
    """``mdta`` key -> value (str, int or float) of ``path``'s movie-level metadata."""
    try:
        moov = _read_moov(Path(path))
    except (OSError, struct.error):
        return {}
    if not moov:
        return {}
    out: dict[str, object] = {}
    try:
        for typ, a, b in _boxes(moov, 8):
            metas = [(a, b)] if typ == b"meta" else []
            if typ == b"udta":
                metas = [(x, y) for t, x, y in _boxes(moov, a, b) if t == b"meta"]
            for ma, mb in metas:
                # QuickTime's meta is a plain container; ISO's has 4 bytes of version and flags.
                if moov[ma + 4 : ma + 8] not in (b"hdlr", b"keys", b"ilst"):
                    ma += 4
                kids = {t: (x, y) for t, x, y in _boxes(moov, ma, mb)}
                if b"keys" not in kids or b"ilst" not in kids:
                    continue
                ka, kb = kids[b"keys"]
                count = struct.unpack(">I", moov[ka + 4 : ka + 8])[0]
                keys, i = [], ka + 8
                for _ in range(min(count, 10_000)):
                    if i + 8 > kb:
                        break
                    size = struct.unpack(">I", moov[i : i + 4])[0]
                    if size < 8 or i + size > kb:
                        break
                    keys.append(moov[i + 8 : i + size].decode("utf-8", "replace"))
                    i += size
                la, lb = kids[b"ilst"]
                for t, x, y in _boxes(moov, la, lb):
                    idx = struct.unpack(">I", t)[0]
                    if not 1 <= idx <= len(keys):
                        continue
                    for dt, da, db in _boxes(moov, x, y):
                        if dt != b"data" or db - da < 8:
                            continue
                        kind = struct.unpack(">I", moov[da : da + 4])[0] & 0xFFFFFF
                        raw = moov[da + 8 : db]
                        out[keys[idx - 1]] = _value(kind, raw)
    except (struct.error, IndexError):
        return out
    return out


def _value(kind: int, raw: bytes) -> object:
    if kind == 1:
        return raw.decode("utf-8", "replace")
    if kind == 23 and len(raw) == 4:
        return struct.unpack(">f", raw)[0]
    if kind == 24 and len(raw) == 8:
        return struct.unpack(">d", raw)[0]
    if kind in (21, 22) and len(raw) in (1, 2, 4, 8):
        return int.from_bytes(raw, "big", signed=kind == 21)
    return raw


def focal_35mm(path: Path) -> float | None:
    v = metadata(path).get(FOCAL_KEY)
    try:
        f = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return f if 1.0 <= f <= 1000.0 else None
