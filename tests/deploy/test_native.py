"""The compose services' processes, run natively on loopback (no Docker engine here).

The container paths of compose.yaml are mapped to a temporary directory, the ports to free
ones; the commands, environment (env-file examples + compose ``environment``), entrypoint and
health checks are otherwise the ones compose.yaml and the Dockerfiles use.
"""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from openflame.common.processes import free_port, stop_process
from tests.deploy.deployfiles import DEPLOY, as_list, container_env, load_compose, parse_env_file

VENV_BIN = Path(sys.executable).parent
OPENFLAME = str(VENV_BIN / "openflame")


class Layout:
    """Container paths -> directories under tmp; ports -> free loopback ports."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.paths = {
            "/etc/openflame/dns.toml": tmp / "etc" / "dns.toml",
            "/opt/openflame/healthcheck.py": DEPLOY / "healthcheck.py",
            "/var/lib/openflame/registry": tmp / "registry",
            "/var/lib/openflame/zones": tmp / "zones",
            "/var/lib/openflame/dnskeys": tmp / "dnskeys",
            "/usr/local/bin/coredns": None,  # set by the CoreDNS tests
        }
        self.ports: dict[str, str] = {}
        self.paths["/etc/openflame/dns.toml"].parent.mkdir()
        shutil.copy(DEPLOY / "dns.toml.example", self.paths["/etc/openflame/dns.toml"])

    def value(self, v: str) -> str:
        for container, native in self.paths.items():
            if native is not None:
                v = v.replace(container, str(native))
        return self.ports.get(v, v)

    def argv(self, argv: list[str], resolve: bool = True) -> list[str]:
        out = [self.value(a) for a in argv]
        if resolve and out and out[0] == "openflame":
            out[0] = OPENFLAME
        if out and out[0] == "python":
            out[0] = sys.executable
        return ["127.0.0.1" if a == "0.0.0.0" else a for a in out]

    def env(self, env: dict[str, str]) -> dict[str, str]:
        base = {k: v for k, v in os.environ.items() if not k.startswith("OPENFLAME_")}
        base["PATH"] = f"{VENV_BIN}{os.pathsep}{base.get('PATH', '')}"
        base.update({k: self.value(v) for k, v in env.items()})
        for k, v in list(base.items()):
            if v == "0.0.0.0":
                base[k] = "127.0.0.1"
        return base


def wait_healthy(check: list[str], env: dict[str, str], proc: subprocess.Popen, timeout: float = 90.0) -> str:
    deadline = time.monotonic() + timeout
    last = ""
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"{check[2:]}: the service exited with {proc.returncode}:\n{read_log(proc)}")
        r = subprocess.run(check, env=env, capture_output=True, text=True, timeout=30)
        if r.returncode == 0:
            return r.stdout
        last = r.stderr
        time.sleep(0.3)
    raise AssertionError(f"not healthy after {timeout} s: {last}\n{read_log(proc)}")


def read_log(proc: subprocess.Popen) -> str:
    path = getattr(proc, "log_path", None)
    return Path(path).read_text(errors="replace")[-4000:] if path else ""


def start(argv: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    f = open(log, "wb")
    proc = subprocess.Popen(argv, env=env, stdout=f, stderr=subprocess.STDOUT, cwd=log.parent)
    proc.log_path = log  # type: ignore[attr-defined]
    f.close()
    return proc


@pytest.fixture
def coredns_binary() -> Path:
    from openflame.dns.coredns import CoreDnsError, build_coredns

    try:
        return build_coredns(log=lambda m: None)
    except CoreDnsError as e:
        pytest.skip(f"no CoreDNS binary: {e}")


@pytest.fixture
def layout(tmp_path) -> Layout:
    return Layout(tmp_path)


def coredns_process(layout: Layout, binary: Path) -> tuple[subprocess.Popen, list[str], dict[str, str]]:
    svc = load_compose()["services"]["coredns"]
    layout.paths["/usr/local/bin/coredns"] = binary
    layout.ports.update({"1053": str(free_port()), "8181": str(free_port())})
    env = layout.env({**container_env(svc), "COREFILE": str(layout.tmp / "Corefile")})
    argv = ["sh", str(DEPLOY / "coredns" / "entrypoint.sh"), *layout.argv(as_list(svc["command"]), resolve=False)]
    proc = start(argv, env, layout.tmp / "coredns.log")
    return proc, layout.argv(svc["healthcheck"]["test"][1:]), env


def test_coredns_entrypoint_initialises_an_empty_zone_volume_and_serves(layout, coredns_binary):
    proc, check, env = coredns_process(layout, coredns_binary)
    try:
        out = wait_healthy(check, env, proc)
        assert "SOA of vps.example.org" in out
        zones = sorted(p.name for p in (layout.tmp / "zones").glob("db.*"))
        assert len(zones) == 1026, zones  # apex, 1 024 two-character shards, the version-1 instance zone
        corefile = (layout.tmp / "Corefile").read_text()
        # one block: ofzones serves every zone file of the volume (docs/dns.md, "Serving")
        assert corefile.count("    ofzones ") == 1 and "    file " not in corefile and corefile.count("    ready ") == 1
        # exec: the entrypoint's process is now CoreDNS itself (PID 1 in the container).
        assert Path(os.readlink(f"/proc/{proc.pid}/exe")).resolve() == coredns_binary.resolve()
        # An empty cell answers NXDOMAIN with the shard's SOA, as the protocol says.
        import dns.message
        import dns.query
        import dns.rcode

        port = int(layout.ports["1053"])
        q = dns.message.make_query("_openflame._tcp.7.u.r.5.r.d.vps.example.org.", "PTR")
        r = dns.query.udp(q, "127.0.0.1", port=port, timeout=3)
        assert r.rcode() == dns.rcode.NXDOMAIN
        assert r.authority and r.authority[0].name.to_text() == "r.d.vps.example.org."
    finally:
        stop_process(proc)
    # The health check fails once CoreDNS is gone.
    r = subprocess.run(check, env=env, capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and "unhealthy: dns" in r.stderr


def test_entrypoint_passes_other_commands_through(layout):
    keys = layout.tmp / "dnskeys"
    env = layout.env({"OPENFLAME_DNS_CONFIG": "/etc/openflame/dns.toml"})
    r = subprocess.run(
        ["sh", str(DEPLOY / "coredns" / "entrypoint.sh"), "openflame", "dns", "keygen", "--keys", str(keys)],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert "IN DS" in r.stdout and len(list(keys.glob("K*.key"))) == 1


def test_entrypoint_refuses_serve_without_zones(layout):
    r = subprocess.run(
        ["sh", str(DEPLOY / "coredns" / "entrypoint.sh"), "openflame", "dns", "serve", "--port", "1053"],
        env=layout.env({}),
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and "needs --zones" in r.stderr


@pytest.fixture
def postgis_url() -> Iterator[str]:
    """A throwaway PostGIS cluster with the role and database of deploy/postgis.env.example, made
    the way the postgis/postgis image does it (POSTGRES_USER a superuser, postgis extension in
    POSTGRES_DB); returns OPENFLAME_REGISTRY_DATABASE_URL of the example pointed at it."""
    if not glob.glob("/usr/lib/postgresql/*/bin/initdb"):
        pytest.skip("PostgreSQL server binaries missing (make setup installs postgresql-15-postgis-3)")
    from openflame.testbed.postgis import PostgisCluster

    pg = parse_env_file(DEPLOY / "postgis.env.example").active
    cluster = PostgisCluster()
    try:
        user, password, db = pg["POSTGRES_USER"], pg["POSTGRES_PASSWORD"], pg["POSTGRES_DB"]
        cluster.psql(f"CREATE ROLE {user} LOGIN SUPERUSER PASSWORD '{password}'")
        cluster.psql(f"CREATE DATABASE {db} OWNER {user}")
        cluster.psql("CREATE EXTENSION IF NOT EXISTS postgis", db=db)
        url = parse_env_file(DEPLOY / "registry.env.example").active["OPENFLAME_REGISTRY_DATABASE_URL"]
        yield url.replace("@postgis:5432/", f"@127.0.0.1:{cluster.port}/")
    finally:
        cluster.stop()


@pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")
def test_registry_on_postgis_publishes_zones_that_coredns_serves(layout, coredns_binary, postgis_url):
    doc = load_compose()
    svc = doc["services"]["registry"]
    port = free_port()
    env = layout.env(
        {**container_env(svc), "OPENFLAME_REGISTRY_DATABASE_URL": postgis_url, "OPENFLAME_REGISTRY_PORT": str(port)}
    )
    registry = start(layout.argv(as_list(svc["command"])), env, layout.tmp / "registry.log")
    dns_proc = None
    try:
        out = wait_healthy(layout.argv(svc["healthcheck"]["test"][1:]), env, registry)
        assert out.startswith("registry ok")
        assert len(list((layout.tmp / "zones").glob("db.*"))) == 1026  # apex, 1 024 shards, version-1 zone
        assert (layout.tmp / "registry" / "keys" / "keys.json").is_file()

        # First-time step of deploy/README.md: `openflame registry init` next to the running server.
        init = subprocess.run([OPENFLAME, "registry", "init"], env=env, capture_output=True, text=True, timeout=120)
        assert init.returncode == 0, init.stderr
        assert '"admin_token": "' in init.stdout and '"apex": "vps.example.org"' in init.stdout
        assert '"database": "127.0.0.1:' in init.stdout  # the PostGIS cluster, not a SQLite fallback
        org = subprocess.run(
            [OPENFLAME, "registry", "org", "create", "cmu", "Carnegie Mellon"],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert org.returncode == 0 and '"slug": "cmu"' in org.stdout, org.stderr

        dns_proc, check, dns_env = coredns_process(layout, coredns_binary)
        wait_healthy(check, dns_env, dns_proc)
        log = Path(dns_proc.log_path).read_text()  # type: ignore[attr-defined]
        assert "already holds zones" in log  # the registry's zones, not an empty init
    finally:
        if dns_proc is not None:
            stop_process(dns_proc)
        stop_process(registry)
