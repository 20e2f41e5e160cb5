"""Environment variables of the deployment: every name is real, every value parses, every field is documented."""

from __future__ import annotations

from pathlib import Path
from urllib.parse import urlsplit

import pytest

from openflame.dns.settings import load_settings as load_dns_settings
from openflame.node.config import load_settings as load_node_settings
from openflame.registry.settings import RegistrySettings
from tests.deploy.deployfiles import (
    DEPLOY,
    check_variable_names,
    container_env,
    deployment_texts,
    load_compose,
    node_fields,
    openflame_variables,
    parse_dockerfile,
    parse_env_file,
    registry_fields,
    service_environment,
    volume_mounts,
)


def _image_env(name: str) -> dict[str, str]:
    return parse_dockerfile(DEPLOY / name / "Dockerfile").final_stage().env()


def _set_env(monkeypatch, env: dict[str, str]) -> None:
    import os

    for k in list(os.environ):
        if k.startswith("OPENFLAME_REGISTRY_") or k.startswith("OPENFLAME_NODE_") or k == "OPENFLAME_DNS_CONFIG":
            monkeypatch.delenv(k)
    for k, v in env.items():
        monkeypatch.setenv(k, v)


def test_every_openflame_variable_in_the_deployment_is_real():
    used: dict[str, set[str]] = {}
    for path, text in deployment_texts():
        for name in openflame_variables(text):
            used.setdefault(name, set()).add(path.name)
    assert check_variable_names(used) == []
    # The check saw the variables that matter.
    assert {"OPENFLAME_REGISTRY_DATABASE_URL", "OPENFLAME_NODE_REGISTRATION", "OPENFLAME_DNS_CONFIG"} <= set(used)


def test_an_unknown_variable_is_detected(tmp_path):
    env = (DEPLOY / "registry.env.example").read_text(encoding="utf-8")
    tampered = env.replace("OPENFLAME_REGISTRY_PUBLIC_URL=", "OPENFLAME_REGISTRY_PUBLIC_URI=")
    tampered += "\nOPENFLAME_NODE_GPU=1\nOPENFLAME_DNS_CONFIGFILE=/x\n"
    problems = check_variable_names(openflame_variables(tampered))
    assert problems == [
        "OPENFLAME_DNS_CONFIGFILE: no part's code reads this variable",
        "OPENFLAME_NODE_GPU: NodeSettings has no field 'gpu'",
        "OPENFLAME_REGISTRY_PUBLIC_URI: RegistrySettings has no field 'public_uri'",
    ]


def test_env_examples_parse_and_only_set_their_own_service():
    prefixes = {"registry": "OPENFLAME_REGISTRY_", "node": "OPENFLAME_NODE_", "postgis": "POSTGRES_"}
    for name, prefix in prefixes.items():
        env = parse_env_file(DEPLOY / f"{name}.env.example")
        assert env.active, name
        for key in [*env.active, *env.commented]:
            assert key.startswith(prefix), f"{name}.env.example sets {key}"


@pytest.mark.parametrize(("example", "fields", "prefix", "service"), [
    ("registry.env.example", registry_fields, "OPENFLAME_REGISTRY_", "registry"),
    ("node.env.example", node_fields, "OPENFLAME_NODE_", "node"),
])  # fmt: skip
def test_every_settings_field_is_documented(example, fields, prefix, service):
    env = parse_env_file(DEPLOY / example)
    documented = {k[len(prefix) :].lower() for k in [*env.active, *env.commented]}
    documented |= {k[len(prefix) :].lower() for k in service_environment(load_compose()["services"][service])}
    missing = sorted(fields() - documented)
    assert not missing, f"{example} documents no variable for the settings field(s) {missing}"


def registry_settings(env: dict[str, str], monkeypatch) -> RegistrySettings:
    _set_env(monkeypatch, env)
    return RegistrySettings.load()


def test_registry_container_settings_are_valid(monkeypatch):
    svc = load_compose()["services"]["registry"]
    env = container_env(svc, _image_env("registry"))
    s = registry_settings(env, monkeypatch)
    assert s.host == "0.0.0.0" and s.port == 8700
    assert s.publisher == "dns"
    assert s.database_url.startswith("postgresql+pg8000://")
    mounts = volume_mounts(svc)
    # The publisher writes where the zones volume is mounted, and the data dir is the data volume.
    assert mounts[s.publisher_options["zone_dir"]] == ("zones", False)
    assert mounts[str(s.data_dir)] == ("registry-data", False)
    assert env["OPENFLAME_DNS_CONFIG"] in {c["target"] for c in svc["configs"]}


def test_each_documented_registry_default_parses(monkeypatch):
    svc = load_compose()["services"]["registry"]
    base = container_env(svc, _image_env("registry"))
    env = parse_env_file(DEPLOY / "registry.env.example")
    assert len(env.commented) >= 15
    for key, value in env.commented.items():
        if key == "OPENFLAME_REGISTRY_CONFIG":
            continue  # names a file the operator would write
        s = registry_settings({**base, key: value}, monkeypatch)
        field = key[len("OPENFLAME_REGISTRY_") :].lower()
        assert getattr(s, field) is not None, key


def test_a_bad_registry_value_is_detected(monkeypatch):
    base = container_env(load_compose()["services"]["registry"], _image_env("registry"))
    with pytest.raises(ValueError, match="publisher_options"):
        registry_settings({**base, "OPENFLAME_REGISTRY_PUBLISHER_OPTIONS": '{"zone_dir": '}, monkeypatch)


def node_settings(env: dict[str, str], monkeypatch, map_: str | None = None):
    _set_env(monkeypatch, env)
    return load_node_settings(None, {"map": map_})


def test_node_container_settings_are_valid(monkeypatch):
    svc = load_compose()["services"]["node"]
    env = container_env(svc, _image_env("node"))
    s = node_settings(env, monkeypatch, "/maps/default")
    assert s.host == "0.0.0.0" and s.port == 8080
    assert s.service_id
    assert env["OPENFLAME_MODELS"] in volume_mounts(svc)


def test_each_documented_node_example_parses(monkeypatch, tmp_path):
    base = container_env(load_compose()["services"]["node"], _image_env("node"))
    env = parse_env_file(DEPLOY / "node.env.example")
    assert {"OPENFLAME_NODE_ACCESS", "OPENFLAME_NODE_PRIVACY", "OPENFLAME_NODE_REGISTRATION"} <= set(env.commented)
    for key, value in env.commented.items():
        if key == "OPENFLAME_NODE_ACCESS":
            value = value.replace("<64 hex>", "ab" * 32)  # a placeholder for the operator's issuer key
        s = node_settings({**base, key: value}, monkeypatch)
        assert s is not None, key
    s = node_settings(
        {**base, "OPENFLAME_NODE_REGISTRATION": env.commented["OPENFLAME_NODE_REGISTRATION"]}, monkeypatch
    )
    assert s.registration.registry_url == "http://registry:8700"  # the compose service name and port


def test_a_bad_node_value_is_detected(monkeypatch):
    base = container_env(load_compose()["services"]["node"], _image_env("node"))
    with pytest.raises(ValueError, match="registration"):
        node_settings({**base, "OPENFLAME_NODE_REGISTRATION": '{"registry_url": "http://registry:8700"}'}, monkeypatch)


def test_database_url_matches_the_postgis_service():
    reg = parse_env_file(DEPLOY / "registry.env.example").active
    pg = parse_env_file(DEPLOY / "postgis.env.example").active
    u = urlsplit(reg["OPENFLAME_REGISTRY_DATABASE_URL"])
    assert u.scheme == "postgresql+pg8000"
    assert (u.username, u.password, u.path.lstrip("/")) == (
        pg["POSTGRES_USER"],
        pg["POSTGRES_PASSWORD"],
        pg["POSTGRES_DB"],
    )
    assert u.hostname in load_compose()["services"] and u.hostname == "postgis"
    assert u.port == 5432


def test_dns_settings_example_is_valid_and_matches_the_registry_apex(tmp_path):
    example = DEPLOY / "dns.toml.example"
    copy = tmp_path / "dns.toml"  # load_settings reads TOML only for a .toml suffix, as deployed
    copy.write_bytes(example.read_bytes())
    s = load_dns_settings(copy)
    reg = parse_env_file(DEPLOY / "registry.env.example").active
    assert s.apex == reg["OPENFLAME_REGISTRY_APEX"]
    node = parse_env_file(DEPLOY / "node.env.example").commented["OPENFLAME_NODE_REGISTRATION"]
    assert f'"apex": "{s.apex}"' in node


def test_dns_config_path_is_the_mounted_config():
    doc = load_compose()
    for name in ("registry", "coredns"):
        svc = doc["services"][name]
        targets = {c["target"] for c in svc["configs"]}
        assert service_environment(svc)["OPENFLAME_DNS_CONFIG"] in targets, name
        assert Path(next(iter(targets))).suffix == ".toml"
