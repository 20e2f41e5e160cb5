"""Edit a registry's zone files as an attacker who controls the zone would: every file holding a
changed record gets a higher SOA serial, so CoreDNS loads it. Under the version-2 layout a
service's records sit in its instance shard's zone and, while version-1 names are published, in
the version-1 zone too: the edit is applied to every zone file."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path


def rewrite_zones(zone_dir: Path, edit: Callable[[str], str]) -> list[Path]:
    """Apply ``edit`` to every record line of every ``db.*`` file; returns the files it changed."""
    changed = []
    for path in sorted(zone_dir.glob("db.*")):
        text = path.read_text()
        lines = text.splitlines()
        out = [ln if ln.startswith((";", "$")) or " SOA " in ln else edit(ln) for ln in lines]
        if out == lines:
            continue
        m = re.search(r"^; serial: (\d+)$", text, re.M)
        for i, ln in enumerate(out):
            if " SOA " in ln and " RRSIG " not in ln:
                parts = ln.split()
                serial = int(parts[-5])
                parts[-5] = str(serial + 1)
                out[i] = " ".join(parts)
        new = "\n".join(out) + "\n"
        if m:
            new = new.replace(f"; serial: {m.group(1)}", f"; serial: {int(m.group(1)) + 1}", 1)
        path.write_text(new)
        changed.append(path)
    return changed
