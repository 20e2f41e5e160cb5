"""The data layer: every read and write of registry state goes through :class:`RegistryStore`.

One code path for both backends (SQLite and PostGIS); where PostGIS can do better (validity,
geodesic area, distance queries on a GiST-indexed geography column), the branch is explicit
and small. Every public method is one transaction. The store is one class made of one part per
concern: organizations and tokens, domains, node keys, services, publication, discovery.
"""

from __future__ import annotations

from .base import Principal, RegistryError, StoreBase, hash_secret
from .discovery import DiscoveryMixin
from .domains import DomainsMixin
from .explorer import ExplorerMixin
from .nodekeys import NodeKeysMixin
from .orgs import OrgsMixin
from .publication import PublicationMixin
from .services import ServicesMixin


class RegistryStore(
    OrgsMixin, DomainsMixin, NodeKeysMixin, ServicesMixin, PublicationMixin, DiscoveryMixin, ExplorerMixin, StoreBase
):
    """The registry's state; see the module docstring."""


__all__ = ["Principal", "RegistryError", "RegistryStore", "hash_secret"]
