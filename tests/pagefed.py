"""The demo federation the browser tests run against: the registry, CoreDNS with its DoH front and
the demo building's three room nodes on the cached demo maps; each node accepts waypoint writes
from one token issuer and keeps its waypoints in the run's folder (never beside the cached map)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from openflame.protocol.keys import SigningKey
from openflame.testbed.federation import DEMO_NODE_ENV, LocalFederation


@contextmanager
def page_federation(
    work: Path,
    building: Any,
    demo_maps: dict[str, Path],
    *,
    issuer: str,
    issuer_key: SigningKey,
    assets_dir: Path | None = None,
) -> Iterator[LocalFederation]:
    """The started federation, its rooms published (``f.sids``: the rooms' service ids in order);
    ``assets_dir``: the built pages the nodes serve (else the nodes' default)."""
    f = LocalFederation(work / "fed", DEMO_NODE_ENV, doh=True).start()
    try:
        sids = []
        for room in building.rooms:
            settings: dict[str, Any] = {
                "access": {"issuer_keys": [issuer_key.public_key.public_hex], "issuer": issuer},
                "waypoints": {"file": str(work / f"{room.name}.waypoints.json")},
            }
            if assets_dir is not None:
                settings["web"] = {"assets_dir": str(assets_dir)}
            sids.append(f.add_room(room, demo_maps[room.name], node_settings=settings))
        for sid, room in zip(sids, building.rooms, strict=True):
            f.wait_published(sid, room)
        f.sids = sids  # type: ignore[attr-defined]
        yield f
    finally:
        f.stop()
