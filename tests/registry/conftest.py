"""Registry fixtures: both backends (SQLite file and a throwaway PostGIS cluster), real servers."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from openflame.registry.api import create_app
from openflame.registry.db import migrate
from openflame.registry.settings import RegistrySettings
from openflame.registry.store import RegistryStore
from openflame.testbed.clock import FakeClock
from openflame.testbed.peers import TxtDnsServer, WellKnownServer
from openflame.testbed.postgis import PostgisCluster


@pytest.fixture(scope="session")
def postgis() -> Iterator[PostgisCluster]:
    cluster = PostgisCluster()
    try:
        yield cluster
    finally:
        cluster.stop()


@pytest.fixture(params=["sqlite", "postgis"])
def backend(request) -> str:
    return request.param


@pytest.fixture
def dns_server() -> Iterator[TxtDnsServer]:
    s = TxtDnsServer()
    yield s
    s.close()


@pytest.fixture
def web_server() -> Iterator[WellKnownServer]:
    s = WellKnownServer()
    yield s
    s.close()


@pytest.fixture
def settings(backend, request, tmp_path: Path, dns_server: TxtDnsServer) -> RegistrySettings:
    url = request.getfixturevalue("postgis").new_database() if backend == "postgis" else None
    return RegistrySettings(
        data_dir=tmp_path / "registry",
        database_url=url,
        apex="vps.test.openflame.example",
        public_url="http://registry.test.openflame.example",
        lease_seconds=60,
        debounce_seconds=0.05,
        sweep_seconds=0.2,
        challenge_resolvers=[dns_server.address],
    )


@pytest.fixture
def clock() -> FakeClock:
    """The registry's clock in these tests: leases and expiries are tested by moving it."""
    return FakeClock()


@pytest.fixture
def store(settings: RegistrySettings, clock: FakeClock) -> Iterator[RegistryStore]:
    st = RegistryStore(settings, clock=clock)
    migrate(st.engine)
    yield st
    st.close()


@pytest.fixture
def client(settings: RegistrySettings, store: RegistryStore) -> Iterator[TestClient]:
    with TestClient(create_app(settings, store), raise_server_exceptions=False) as c:
        yield c
