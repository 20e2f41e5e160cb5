"""Drive one compose project of compose.yaml from the host (tests/deploy/test_stack.py).

Everything goes through the ``docker compose`` command and the ports compose publishes on
127.0.0.1; nothing here looks up or talks to a container's bridge address.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tests.deploy.deployfiles import COMPOSE, DEPLOY, ROOT

E2E_OVERRIDE = Path(__file__).with_name("compose.e2e.yaml")
IMAGES = {"registry": "openflame/registry:0.1.0", "coredns": "openflame/coredns:0.1.0", "node": "openflame/node:0.1.0"}


class StackError(AssertionError):
    pass


def edit_env(example: str, values: dict[str, str]) -> str:
    """The operator's step "copy the example and edit it": each NAME gets its value, on the
    line that sets it or documents it (``# NAME=...``), else appended."""
    lines = example.splitlines()
    for name, value in values.items():
        pat = re.compile(rf"^#?\s*{re.escape(name)}=")
        for i, line in enumerate(lines):
            if pat.match(line):
                lines[i] = f"{name}={value}"
                break
        else:
            lines.append(f"{name}={value}")
    return "\n".join(lines) + "\n"


def base_images(local: bool = False) -> dict[str, str]:
    """deploy/base-images.sh: the public base images where they can be pulled, else local ones."""
    r = subprocess.run(
        ["bash", str(DEPLOY / "base-images.sh"), *(["--local"] if local else [])],
        capture_output=True,
        text=True,
        timeout=1800,
    )
    if r.returncode != 0:
        raise StackError(f"deploy/base-images.sh failed ({r.returncode}):\n{r.stderr[-4000:]}")
    return dict(line.split("=", 1) for line in r.stdout.split() if "=" in line)


def image_info(ref: str) -> dict[str, Any]:
    r = subprocess.run(["docker", "image", "inspect", ref], capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        raise StackError(f"no image {ref}: {r.stderr}")
    return json.loads(r.stdout)[0]


@dataclass
class Stack:
    """One compose project: compose.yaml plus the test override, settings in ``settings_dir``."""

    project: str
    settings_dir: Path
    variables: dict[str, str]
    files: Sequence[Path] = (COMPOSE, E2E_OVERRIDE)
    log: Path | None = None
    timings: dict[str, float] = field(default_factory=dict)

    def env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("COMPOSE_")}
        env.update(self.variables)
        env["SETTINGS_DIR"] = str(self.settings_dir)
        return env

    def compose(
        self, *args: str, check: bool = True, timeout: float = 900, input: bytes | None = None
    ) -> subprocess.CompletedProcess:
        cmd = ["docker", "compose", "--project-directory", str(ROOT), "-p", self.project]
        for f in self.files:
            cmd += ["-f", str(f)]
        # The project's own variables file: an operator's .env beside compose.yaml is not read.
        cmd += ["--env-file", str(self.settings_dir / "compose.env"), *args]
        t0 = time.monotonic()
        try:
            r = subprocess.run(cmd, env=self.env(), capture_output=True, timeout=timeout, input=input, cwd=ROOT)
        except subprocess.TimeoutExpired as e:
            raise StackError(f"{' '.join(args)}: no answer in {timeout} s") from e
        if self.log is not None:
            with open(self.log, "ab") as f:
                head = f"$ docker compose {' '.join(args)}  ({time.monotonic() - t0:.1f} s, rc {r.returncode})\n"
                f.write(head.encode())
                f.write(r.stdout[-20000:] + r.stderr[-20000:] + b"\n")
        if check and r.returncode != 0:
            raise StackError(
                f"docker compose {' '.join(args)} failed ({r.returncode}):\n"
                f"{r.stdout.decode(errors='replace')[-3000:]}\n{r.stderr.decode(errors='replace')[-3000:]}"
            )
        return r

    def text(self, *args: str, **kw: Any) -> str:
        return self.compose(*args, **kw).stdout.decode()

    def exec(self, service: str, *argv: str, **kw: Any) -> str:
        return self.text("exec", "-T", service, *argv, **kw)

    def run(self, service: str, *argv: str, input: bytes | None = None, entrypoint: str | None = None) -> str:
        extra = ["--entrypoint", entrypoint] if entrypoint else []
        return self.text("run", "--rm", "--no-deps", "-T", *extra, service, *argv, input=input)

    def container(self, service: str) -> str:
        cid = self.text("ps", "-a", "-q", service).strip()
        if not cid:
            raise StackError(f"no container for {service}")
        return cid.splitlines()[0]

    def inspect(self, service: str) -> dict[str, Any]:
        r = subprocess.run(["docker", "inspect", self.container(service)], capture_output=True, text=True, timeout=60)
        if r.returncode != 0:
            raise StackError(r.stderr)
        return json.loads(r.stdout)[0]

    def health(self, service: str) -> str:
        state = self.inspect(service)["State"]
        return (state.get("Health") or {}).get("Status") or state["Status"]

    def wait_health(self, service: str, status: str = "healthy", timeout: float = 180) -> float:
        t0 = time.monotonic()
        last = ""
        while time.monotonic() - t0 < timeout:
            last = self.health(service)
            if last == status:
                return time.monotonic() - t0
            time.sleep(0.5)
        raise StackError(f"{service} is {last!r}, not {status!r}, after {timeout} s:\n{self.logs(service)}")

    def logs(self, service: str, tail: int = 60) -> str:
        return self.text("logs", "--no-color", "--tail", str(tail), service, check=False)

    def published(self, service: str) -> list[tuple[str, str, str]]:
        """(container port/proto, host ip, host port) of every published port of the service."""
        ports = self.inspect(service)["NetworkSettings"]["Ports"] or {}
        return [(k, b["HostIp"], b["HostPort"]) for k, bs in ports.items() for b in bs or []]

    def down(self, volumes: bool = False) -> None:
        self.compose("down", "--remove-orphans", *(["-v"] if volumes else []), "--timeout", "20", timeout=300)


def write_settings(
    settings_dir: Path, *, ports: dict[str, int], node_registration: dict[str, Any], extra: dict[str, dict[str, str]]
) -> dict[str, str]:
    """Copy the four examples into ``settings_dir`` and edit them as an operator would; returns
    the secrets chosen (the database password)."""
    settings_dir.mkdir(parents=True, exist_ok=True)
    password = secrets.token_urlsafe(18)
    pg = edit_env((DEPLOY / "postgis.env.example").read_text(), {"POSTGRES_PASSWORD": password})
    (settings_dir / "postgis.env").write_text(pg)
    reg_values = {
        "OPENFLAME_REGISTRY_DATABASE_URL": f"postgresql+pg8000://openflame:{password}@postgis:5432/openflame",
        "OPENFLAME_REGISTRY_PUBLIC_URL": f"http://127.0.0.1:{ports['registry']}",
        **extra.get("registry", {}),
    }
    (settings_dir / "registry.env").write_text(edit_env((DEPLOY / "registry.env.example").read_text(), reg_values))
    node_values = {"OPENFLAME_NODE_REGISTRATION": "'" + json.dumps(node_registration) + "'", **extra.get("node", {})}
    (settings_dir / "node.env").write_text(edit_env((DEPLOY / "node.env.example").read_text(), node_values))
    shutil.copy(DEPLOY / "dns.toml.example", settings_dir / "dns.toml")
    for p in settings_dir.iterdir():
        p.chmod(0o644)  # compose bind-mounts dns.toml as is: the containers' users must read it
    settings_dir.chmod(0o755)
    return {"postgres_password": password}
