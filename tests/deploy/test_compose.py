"""compose.yaml: the compose-spec schema, health checks, start order, volumes, env files, configs."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tests.deploy.deployfiles import COMPOSE, ROOT, env_files_of, example_of, interpolate, load_compose, volume_mounts

SERVICES = {"postgis", "registry", "coredns", "node"}


def check_jsonschema(path: Path) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("check-jsonschema")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "check_jsonschema"]
    return subprocess.run(
        [*cmd, "--builtin-schema", "vendor.compose-spec", str(path)], capture_output=True, text=True, timeout=120
    )


def test_compose_validates_against_the_vendored_compose_spec():
    r = check_jsonschema(COMPOSE)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "ok -- validation done" in r.stdout


def test_the_stack_test_override_validates_too():
    r = check_jsonschema(Path(__file__).with_name("compose.e2e.yaml"))
    assert r.returncode == 0, r.stdout + r.stderr


def test_schema_check_catches_a_broken_file(tmp_path):
    doc = load_compose()
    doc["services"]["registry"]["healthcheck"]["retries"] = [3]  # must be a number
    doc["services"]["node"]["depends_on"]["registry"]["condition"] = "service_happy"
    bad = tmp_path / "compose.yaml"
    bad.write_text(yaml.safe_dump(doc))
    r = check_jsonschema(bad)
    assert r.returncode == 1, r.stdout
    assert "retries" in r.stdout and "service_happy" in r.stdout


def test_schema_is_vendored_no_network_needed():
    """check-jsonschema ships the compose-spec schema inside the package."""
    import check_jsonschema

    vendored = Path(check_jsonschema.__file__).parent / "builtin_schemas" / "vendor" / "compose-spec.json"
    assert vendored.is_file() and vendored.stat().st_size > 10_000


@pytest.mark.skipif(shutil.which("unshare") is None, reason="util-linux unshare not installed")
def test_schema_check_runs_without_network():
    """Same validation inside a network namespace with no interfaces up (where user namespaces are allowed)."""
    probe = subprocess.run(["unshare", "-rn", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip("user/network namespaces not permitted here")
    exe = Path(sys.executable).with_name("check-jsonschema")
    r = subprocess.run(
        ["unshare", "-rn", str(exe), "--builtin-schema", "vendor.compose-spec", str(COMPOSE)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_four_services_are_there():
    assert set(load_compose()["services"]) == SERVICES


def check_healthchecks(doc: dict) -> list[str]:
    problems = []
    for name, svc in doc["services"].items():
        hc = svc.get("healthcheck")
        if not hc or hc.get("disable") or not hc.get("test") or hc["test"][0] == "NONE":
            problems.append(f"{name}: no health check")
            continue
        if hc["test"][0] not in ("CMD", "CMD-SHELL"):
            problems.append(f"{name}: health check test must start with CMD or CMD-SHELL")
        for key in ("interval", "timeout", "retries", "start_period"):
            if key not in hc:
                problems.append(f"{name}: health check has no {key}")
    return problems


def test_every_service_has_a_health_check():
    assert check_healthchecks(load_compose()) == []


def test_a_missing_health_check_is_detected():
    doc = load_compose()
    del doc["services"]["coredns"]["healthcheck"]
    doc["services"]["node"]["healthcheck"] = {"test": ["NONE"]}
    assert check_healthchecks(doc) == ["coredns: no health check", "node: no health check"]


def test_health_check_commands_are_the_intended_probes():
    s = load_compose()["services"]
    assert "pg_isready" in s["postgis"]["healthcheck"]["test"][1]
    # $$ keeps the variables for the container's shell (compose would interpolate a single $).
    assert "$${POSTGRES_USER}" in s["postgis"]["healthcheck"]["test"][1]
    assert s["registry"]["healthcheck"]["test"][-1] == "registry"
    assert s["node"]["healthcheck"]["test"][-1] == "node"
    dns = s["coredns"]["healthcheck"]["test"]
    assert dns[3] == "dns" and "--ready-port" in dns


def check_start_order(doc: dict) -> list[str]:
    """Each dependency waits for service_healthy, and the graph has no cycle."""
    problems = []
    services = doc["services"]
    for name, svc in services.items():
        deps = svc.get("depends_on") or {}
        if isinstance(deps, list):
            problems.append(f"{name}: depends_on must use the long form with condition: service_healthy")
            continue
        for dep, spec in deps.items():
            if dep not in services:
                problems.append(f"{name}: depends on unknown service {dep!r}")
            elif (spec or {}).get("condition") != "service_healthy":
                problems.append(f"{name}: depends on {dep} without condition service_healthy")
    done: set[str] = set()

    def visit(n: str, stack: tuple[str, ...]) -> None:
        if n in done:
            return
        if n in stack:
            problems.append(f"dependency cycle: {' -> '.join((*stack, n))}")
            return
        for dep in services.get(n, {}).get("depends_on") or {}:
            visit(dep, (*stack, n))
        done.add(n)

    for n in services:
        visit(n, ())
    return problems


def test_start_order_waits_for_health():
    doc = load_compose()
    assert check_start_order(doc) == []
    s = doc["services"]
    assert set(s["registry"]["depends_on"]) == {"postgis"}
    assert set(s["coredns"]["depends_on"]) == {"registry"}
    assert set(s["node"]["depends_on"]) == {"registry"}


def test_a_bad_dependency_is_detected():
    doc = load_compose()
    doc["services"]["registry"]["depends_on"]["postgis"]["condition"] = "service_started"
    doc["services"]["postgis"]["depends_on"] = {"node": {"condition": "service_healthy"}}
    problems = check_start_order(doc)
    assert "registry: depends on postgis without condition service_healthy" in problems
    assert any(p.startswith("dependency cycle:") for p in problems)


def test_state_lives_in_named_volumes():
    doc = load_compose()
    named = set(doc["volumes"])
    assert {"pgdata", "registry-data", "zones", "dnskeys", "maps", "models", "node-data"} <= named
    mounts = {n: volume_mounts(s) for n, s in doc["services"].items()}
    for svc, m in mounts.items():
        for target, (src, _ro) in m.items():
            assert src in named, f"{svc}: {target} is mounted from {src!r}, not a named volume"
    assert mounts["postgis"]["/var/lib/postgresql/data"][0] == "pgdata"
    assert mounts["registry"]["/var/lib/openflame/registry"][0] == "registry-data"
    # The registry writes the zones that CoreDNS reads: one volume, same path in both.
    assert mounts["registry"]["/var/lib/openflame/zones"] == ("zones", False)
    assert mounts["coredns"]["/var/lib/openflame/zones"] == ("zones", True)
    assert mounts["node"]["/maps"][0] == "maps"


def test_env_files_have_examples_and_configs_exist():
    doc = load_compose()
    for name, svc in doc["services"].items():
        for f in env_files_of(svc):
            assert f.parent == (ROOT / "deploy").resolve(), f"{name}: env file {f} outside deploy/"
            assert example_of(f).is_file(), f"{name}: {f.name} has no {example_of(f).name} in deploy/"
    for name, cfg in doc["configs"].items():
        src = (ROOT / interpolate(cfg["file"])).resolve()
        assert src.with_name(src.name + ".example").is_file(), f"config {name}: no example for {cfg['file']}"


def test_operator_copies_are_git_ignored():
    """deploy/*.env and deploy/dns.toml hold secrets and site settings."""

    def ignored(path: str) -> int:
        return subprocess.run(["git", "check-ignore", "-q", path], cwd=ROOT, capture_output=True).returncode

    if ignored("deploy/registry.env") == 128:
        pytest.skip("not a git checkout")
    for path in ("deploy/registry.env", "deploy/postgis.env", "deploy/node.env", "deploy/dns.toml"):
        assert ignored(path) == 0, f"{path} is not git-ignored"
    for path in ("deploy/registry.env.example", "deploy/dns.toml.example", "deploy/README.md"):
        assert ignored(path) == 1, f"{path} must stay tracked"


def test_images_are_built_from_the_repository_dockerfiles():
    s = load_compose()["services"]
    for name in ("registry", "coredns", "node"):
        b = s[name]["build"]
        assert b["context"] == "."
        assert (ROOT / b["dockerfile"]).is_file()
    assert s["postgis"]["image"] == "${POSTGIS_IMAGE:-postgis/postgis:16-3.5}"


def test_ports_are_published_on_loopback_unless_set():
    """Nothing is reachable from outside until the operator says so (PUBLISH_ADDRESS, DNS_ADDRESS)."""
    s = load_compose()["services"]
    ports = {n: [str(p) for p in svc.get("ports") or []] for n, svc in s.items()}
    assert ports["postgis"] == []
    assert ports["registry"] == ["${PUBLISH_ADDRESS:-127.0.0.1}:${REGISTRY_PORT:-8700}:8700"]
    assert ports["node"] == ["${PUBLISH_ADDRESS:-127.0.0.1}:${NODE_PORT:-8080}:8080"]
    assert ports["coredns"] == [f"${{DNS_ADDRESS:-127.0.0.1}}:${{DNS_PORT:-53}}:1053/{p}" for p in ("udp", "tcp")]
    from tests.deploy.deployfiles import interpolate

    for name, entries in ports.items():
        for e in entries:
            assert interpolate(e).startswith("127.0.0.1:"), f"{name}: {e}"


def test_settings_files_come_from_one_folder():
    """SETTINGS_DIR (default ./deploy) holds the env files and dns.toml: an operator can keep them
    outside the checkout, and the stack test uses its own."""
    doc = load_compose()
    for name, svc in doc["services"].items():
        for item in svc.get("env_file") or []:
            assert item["path"].startswith("${SETTINGS_DIR:-./deploy}/"), name
    assert doc["configs"]["dns-settings"]["file"] == "${SETTINGS_DIR:-./deploy}/dns.toml"
