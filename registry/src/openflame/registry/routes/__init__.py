"""The registry's HTTP routes, one router per resource; :func:`openflame.registry.api.create_app`
mounts them. Routes are thin: the work is in :mod:`openflame.registry.store`."""

from __future__ import annotations

from . import discovery, explorer, health, nodes, operator, organization, services

ROUTERS = [
    health.router, operator.router, organization.router, services.router, nodes.router, discovery.router,
    explorer.router,
]  # fmt: skip
