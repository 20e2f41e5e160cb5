"""Real processes on loopback for the demo, tests and benchmarks: one way to start a part, wait
until it answers, stop it (SIGTERM, then SIGKILL) or crash it (kill -9). :class:`Process` is any
command (a node, a registry); :class:`RegistryProcess` is ``openflame registry serve`` configured
by environment variables, with its operator CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import IO

import httpx

from openflame.common.processes import free_port, stop_process


def wait_healthy(url: str, proc: subprocess.Popen | None = None, timeout: float = 60.0, what: str = "server") -> None:
    """Wait until ``GET url`` answers 200 (a server's ``/health``); RuntimeError when ``proc`` exits
    first or nothing answers within ``timeout`` seconds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"{what} exited with {proc.returncode} before {url} answered")
        try:
            if httpx.get(url, timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise RuntimeError(f"{what} did not answer {url} within {timeout} s")


def cli(*args: str) -> list[str]:
    """The argv of ``openflame ARGS`` run by this interpreter."""
    return [sys.executable, "-m", "openflame.cli", *args]


class Process:
    """A command as a process: its output appended to ``log`` (or inherited when ``log`` is None),
    ``env`` over this process's environment; with ``own_session`` in a session of its own (a
    Ctrl-C at the terminal reaches the caller only, which then stops it in order)."""

    def __init__(
        self,
        name: str,
        args: list[str],
        log: Path | None = None,
        env: dict[str, str] | None = None,
        own_session: bool = True,
    ) -> None:
        self.name, self.args, self.log, self.env, self.own_session = name, list(args), log, dict(env or {}), own_session
        self.proc: subprocess.Popen | None = None
        self._out: IO[bytes] | None = None

    def start(self) -> Process:
        self._out = open(self.log, "ab") if self.log is not None else None
        self.proc = subprocess.Popen(
            self.args,
            stdout=self._out,
            stderr=subprocess.STDOUT if self._out is not None else None,
            env={**os.environ, **self.env},
            start_new_session=self.own_session,
        )
        return self

    def again(self) -> Process:
        """A new process of the same command, log and environment (not started)."""
        return Process(self.name, self.args, self.log, self.env, self.own_session)

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def wait_http(self, url: str, timeout: float = 90.0) -> None:
        """:func:`wait_healthy` on ``url``; the error names the log."""
        try:
            wait_healthy(url, self.proc, timeout, self.name)
        except RuntimeError as e:
            raise RuntimeError(f"{e}; see {self.log}" if self.log else str(e)) from None

    def kill(self) -> None:
        """SIGKILL (a crash, not a shutdown)."""
        if self.running:
            assert self.proc is not None
            self.proc.kill()
            self.proc.wait(10)
        self._close()

    def stop(self, timeout: float = 10.0) -> None:
        """SIGTERM (a clean shutdown), SIGKILL after ``timeout`` seconds."""
        if self.proc is not None:
            stop_process(self.proc, timeout)
        self._close()

    def _close(self) -> None:
        if self._out is not None:
            self._out.close()
            self._out = None


class RegistryProcess:
    """``openflame registry serve`` on a free loopback port: its data in ``data_dir``, PostGIS at
    ``db_url`` (or SQLite when None), dns-01 challenges asked of ``dns_address``; every other
    keyword is a setting (``lease_seconds="10"`` is ``OPENFLAME_REGISTRY_LEASE_SECONDS``). ``env``
    may be changed before :meth:`start`; ``log`` and ``own_session`` are :class:`Process`'s."""

    def __init__(
        self,
        data_dir: Path,
        db_url: str | None,
        dns_address: str,
        *,
        log: Path | None = None,
        own_session: bool = False,
        **settings: str,
    ) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log, self.own_session = log, own_session
        self.env = {
            **os.environ,
            "OPENFLAME_REGISTRY_DATA_DIR": str(data_dir),
            "OPENFLAME_REGISTRY_APEX": "vps.test.openflame.example",
            "OPENFLAME_REGISTRY_PUBLIC_URL": self.url,
            "OPENFLAME_REGISTRY_PORT": str(self.port),
            "OPENFLAME_REGISTRY_CHALLENGE_RESOLVERS": json.dumps([dns_address]),
            "OPENFLAME_REGISTRY_DEBOUNCE_SECONDS": "0.05",
        }
        if db_url:
            self.env["OPENFLAME_REGISTRY_DATABASE_URL"] = db_url
        self.env.update({f"OPENFLAME_REGISTRY_{k.upper()}": v for k, v in settings.items()})
        self.process: Process | None = None

    @property
    def proc(self) -> subprocess.Popen | None:
        return self.process.proc if self.process is not None else None

    def cli(self, *args: str) -> dict:
        """``openflame registry ARGS`` with this registry's settings; its JSON output."""
        out = subprocess.run(cli("registry", *args), env=self.env, capture_output=True, text=True, timeout=120)
        if out.returncode != 0:
            raise RuntimeError(f"registry {' '.join(args)} failed: {out.stderr}")
        return json.loads(out.stdout)

    def start(self, timeout: float = 60.0) -> None:
        serve = cli("registry", "serve", "--log-level", "warning")
        self.process = Process("registry", serve, self.log, self.env, self.own_session)
        self.process.start().wait_http(f"{self.url}/health", timeout)

    def kill(self) -> None:
        assert self.process is not None
        self.process.kill()

    def stop(self) -> None:
        if self.process is not None:
            self.process.stop()
