"""The node page and the data it shows (docs/node-guide.md "The node page"): ``/`` and its
assets, ``GET /v1/node`` (the service as the page shows it), ``GET /v1/map`` (statistics and
the map cameras), ``GET /v1/map/points`` (the 3D points, binary) and the waypoints API
(``/v1/waypoints``, docs/protocol.md §18).

Who may do what: ``/``, its assets and ``/v1/node`` are public (they say what the manifest
says). The map data and the waypoints are read by whoever may use the map: anyone for a
public map, a holder of a valid access token (§16) for a token map. Waypoint writes need a
token from the configured issuer (``access.issuer_keys``, audience ``service_id``) whose
``scope`` claim holds ``access.write_scope``, in any access mode; a node without issuer keys
or a service id accepts no writes. Each write body is bounded (``waypoints.max_body_bytes``),
checked before it is parsed, and every refusal is an ErrorOut (§17).

The page is :mod:`.page`, the waypoints API :mod:`.waypointapi`, the token checks both use
:mod:`.tokens`; this module puts them on the app (and keeps the names other modules import).

The pages themselves (vps-node/web) are built at build time into this package's ``pages/``
(``npm run build`` at the repository root) and served from there, or from ``web.assets_dir``;
they load nothing from any other host.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import FastAPI

from .config import NodeSettings
from .page import install_page
from .tokens import NodeTokens
from .waypointapi import WaypointReadCORS, _inline_schema, install_waypoints, read_bounded
from .waypoints import WaypointError, WaypointStore, default_path, map_bounds

# What server.py, georoutes.py and scan.py import from here.
__all__ = ["WaypointError", "WaypointReadCORS", "_inline_schema", "install", "read_bounded"]


def install(app: FastAPI, settings: NodeSettings, localizer: Any, registrar: Any = None) -> None:
    """Add the waypoints API to ``app``, and with ``web.enabled`` the node page and the map data
    routes. A localizer without a map bundle (a test's stub) gets none of them."""
    bundle = getattr(localizer, "bundle", None)
    if bundle is None:
        return
    meta = bundle.meta
    tokens = NodeTokens(settings)
    root = getattr(bundle, "root", bundle.path)  # a map with versions keeps one waypoints file (versions.py)
    wp_path = Path(settings.waypoints.file) if settings.waypoints.file else default_path(root)
    store = WaypointStore(
        wp_path, meta.frame_id, settings.service_id, settings.waypoints.max_waypoints, map_bounds(bundle.xyz)
    )
    app.state.waypoints = store
    app.state.may_write = tokens.may_write  # the map's geo-registration route (georoutes.py) asks the same

    if settings.web.enabled:
        install_page(app, settings, bundle, registrar, tokens.may_read, store, tokens.writes)
    install_waypoints(app, settings, bundle, store, tokens.may_read, tokens.may_write)
