"""Real processes on loopback for tests and benchmarks: a registry (``openflame registry serve``)
configured by environment variables, its operator CLI, kill -9 and restart."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from openflame.dns.coredns import free_port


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


class RegistryProcess:
    def __init__(self, data_dir: Path, db_url: str | None, dns_address: str, **env: str) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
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
        self.env.update({f"OPENFLAME_REGISTRY_{k.upper()}": v for k, v in env.items()})
        self.proc: subprocess.Popen | None = None

    def cli(self, *args: str) -> dict:
        out = subprocess.run(
            [sys.executable, "-m", "openflame.cli", "registry", *args],
            env=self.env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        if out.returncode != 0:
            raise RuntimeError(f"registry {' '.join(args)} failed: {out.stderr}")
        return json.loads(out.stdout)

    def start(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "openflame.cli", "registry", "serve", "--log-level", "warning"], env=self.env
        )
        wait_healthy(f"{self.url}/health", self.proc, 60.0, "registry")

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)
