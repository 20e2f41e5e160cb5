"""Edit a registry's zone files as an attacker who controls the zone would: every file holding a
changed record gets a higher SOA serial, so CoreDNS loads it. Under the version-2 layout a
service's records sit in its instance shard's zone and, while version-1 names are published, in
the version-1 zone too: the edit is applied to every zone file."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

from openflame.dns.signer import expand_lines


def rewrite_zones(zone_dir: Path, edit: Callable[[str], str]) -> list[Path]:
    """Apply ``edit`` to every record of every ``db.*`` file, each record as one line in full form
    (``<owner>. <ttl> IN <type> <rdata>``: the files write each owner once, relative to their
    ``$ORIGIN``); a changed file is written back in that form. Returns the files it changed."""
    changed = []
    for path in sorted(zone_dir.glob("db.*")):
        text = path.read_text()
        head = [ln for ln in text.splitlines() if ln.startswith((";", "$"))]
        lines = list(expand_lines(text))
        edited = [ln if " SOA " in ln else edit(ln) for ln in lines]
        if edited == lines:
            continue
        out = head + edited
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
