"""What every part of the store shares: the engines and sessions, the clock, errors and views."""

from __future__ import annotations

import hashlib
import os
import re
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import Engine, event
from sqlalchemy.orm import Session

from ..db import is_postgis, make_engine
from ..keystore import KeyStore
from ..settings import RegistrySettings

SLUG_RE = re.compile(r"^[a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?$")
DOMAIN_RE = re.compile(r"^(?=.{1,253}$)([a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?\.)+[a-z]([a-z0-9-]{0,61}[a-z0-9])?$")
SCOPES = frozenset({"admin", "read", "write"})


class RegistryError(Exception):
    """A refused operation: HTTP status, stable code, and a message saying what was wrong."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(message)
        self.status, self.code, self.message = status, code, message


@dataclass(frozen=True)
class Principal:
    token_id: str
    org_id: int | None  # None: the operator
    scopes: frozenset[str]

    @property
    def is_admin(self) -> bool:
        return "admin" in self.scopes


def private_dir(path: Path) -> None:
    """Create ``path`` (and parents) readable by the owner only (0700)."""
    path.mkdir(parents=True, exist_ok=True)
    path.chmod(0o700)


def private_file(path: Path) -> None:
    """Create ``path`` empty, owner-only (0600), if it does not exist; tighten it if it does.
    SQLite gives its -wal and -shm files the database file's permissions."""
    fd = os.open(path, os.O_CREAT | os.O_WRONLY, 0o600)
    os.close(fd)
    path.chmod(0o600)


def hash_secret(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


class StoreBase:
    """Engines, sessions and the clock. Every public method of the store is one transaction: it
    either happens whole or not at all. ``clock`` gives the time (seconds since the epoch) for
    every lease, expiry and timestamp, so tests move time instead of sleeping."""

    def __init__(
        self, settings: RegistrySettings, keys: KeyStore | None = None, clock: Callable[[], float] = time.time
    ) -> None:
        self.settings = settings
        self.clock = clock
        private_dir(settings.data_dir)
        if settings.db_url.startswith("sqlite:///"):
            private_file(Path(settings.db_url[len("sqlite:///") :]))
        self.engine: Engine = make_engine(settings.db_url)
        self.postgis = is_postgis(self.engine)
        if not self.postgis:
            # SQLite: writers take the write lock at BEGIN, so read-modify-write (version
            # bumps) cannot interleave; readers use a second engine with deferred BEGIN.
            self.read_engine: Engine = make_engine(settings.db_url)

            @event.listens_for(self.engine, "connect")
            def _autocommit(dbapi_conn, _rec) -> None:
                dbapi_conn.isolation_level = None

            @event.listens_for(self.engine, "begin")
            def _immediate(conn) -> None:
                conn.exec_driver_sql("BEGIN IMMEDIATE")
        else:
            self.read_engine = self.engine
        self.keys = keys or KeyStore(settings.key_dir)

    def close(self) -> None:
        self.engine.dispose()
        if self.read_engine is not self.engine:
            self.read_engine.dispose()

    @contextmanager
    def _write(self) -> Iterator[Session]:
        # info["openflame_store"]: the publication part tracks DNS-visible changes at flush time.
        with Session(self.engine, expire_on_commit=False, info={"openflame_store": self}) as s, s.begin():
            yield s

    @contextmanager
    def _read(self) -> Iterator[Session]:
        with Session(self.read_engine, expire_on_commit=False) as s:
            yield s
