"""Zone rendering, settings, keys, Corefile and the CLI, without a running CoreDNS."""

from __future__ import annotations

import json
import os
import random
from pathlib import Path

import dns.name
import dns.rdatatype
import dns.zone
import pytest
from typer.testing import CliRunner

from openflame.cli.main import app
from openflame.dns.coredns import CorefileOptions, render_corefile, served_origins
from openflame.dns.keys import KeyFileError, find_keys, generate_key, load_key
from openflame.dns.settings import SettingsError, load_settings
from openflame.dns.zones import ZonePublisher, instance_zone, publisher_from_registry, shard_origin, zone_file_name
from openflame.protocol.dnssd import NEGATIVE_TTL, browse_name, instance_name
from openflame.protocol.publication import PublishedSet

from .conftest import APEX, make_settings
from .test_coredns import service


def _load(zone_dir: Path, origin: str) -> dns.zone.Zone:
    return dns.zone.from_file(str(zone_dir / zone_file_name(origin)), origin=origin + ".", relativize=False)


def test_layout_every_zone_parses_and_holds_what_it_should(tmp_path: Path):
    pub = ZonePublisher(tmp_path, make_settings())
    svc = service("lab-a")
    pub.publish(PublishedSet(APEX, 1, (svc,)))
    origins = pub.origins()
    assert len(origins) == 2 + 31  # apex, instances, 32 shards less the delegated "9"
    assert shard_origin("9", APEX) not in origins
    assert set(served_origins(tmp_path)) == set(origins)
    for origin in origins:
        z = _load(tmp_path, origin)
        soa = z.find_rdataset(origin + ".", "SOA")[0]
        assert soa.minimum == NEGATIVE_TTL
    shard = _load(tmp_path, shard_origin("d", APEX))
    for cell in svc.cells:
        assert shard.find_rdataset(browse_name(cell, APEX) + ".", "PTR")
    inst = _load(tmp_path, instance_zone(APEX))
    assert inst.find_rdataset(instance_name("lab-a", APEX) + ".", "SRV")[0].port == 443
    apex = _load(tmp_path, APEX)
    # The apex delegates to each child zone it serves itself, and to the other registry for "9".
    assert apex.find_rdataset(shard_origin("d", APEX) + ".", "NS")
    assert {r.target.to_text() for r in apex.find_rdataset(f"9.{APEX}.", "NS")} == {f"ns.9.{APEX}."}
    assert apex.find_rdataset(f"ns.9.{APEX}.", "A")[0].address == "192.0.2.9"
    assert apex.find_rdataset(f"ns1.{APEX}.", "A")[0].address == "127.0.0.1"


def test_serials_bump_only_for_changed_zones_and_survive_a_restart(tmp_path: Path):
    settings = make_settings()
    pub = ZonePublisher(tmp_path, settings)
    a, b = service("lab-a"), service("lab-b", lat=-33.86, lon=151.2)  # Pittsburgh (d), Sydney (r)
    first = pub.publish(PublishedSet(APEX, 1, (a,)))
    assert len(first.written) == len(pub.origins())
    second = pub.publish(PublishedSet(APEX, 2, (a, b)))
    assert set(second.written) == {instance_zone(APEX), shard_origin("r", APEX)}
    assert second.serials[shard_origin("r", APEX)] > first.serials[shard_origin("r", APEX)]
    assert second.serials[shard_origin("d", APEX)] == first.serials[shard_origin("d", APEX)]
    assert second.serials[APEX] == first.serials[APEX]
    # A new process on the same directory: same snapshot writes nothing, a change continues the serial.
    again = ZonePublisher(tmp_path, settings)
    assert again.publish(PublishedSet(APEX, 3, (a, b))).written == ()
    moved = service("lab-b", lat=-33.87, lon=151.2, version=2)
    third = again.publish(PublishedSet(APEX, 4, (a, moved)))
    assert third.serials[shard_origin("r", APEX)] > second.serials[shard_origin("r", APEX)]


def _bodies(zone_dir: Path) -> dict[str, str]:
    return {p.name: p.read_text().split("\n", 6)[6] for p in zone_dir.glob("db.*")}


def test_incremental_publishes_equal_a_fresh_render(tmp_path: Path):
    """After many random changes, the files say exactly what a fresh publisher writes for the last set."""
    rng = random.Random(4)
    places = [(40.44, -79.94), (40.70, -73.70), (-33.86, 151.2), (48.85, 2.35), (37.77, -122.42)]
    pub = ZonePublisher(tmp_path / "inc", make_settings())
    current: dict[str, object] = {}
    for gen in range(40):
        for _ in range(rng.randint(1, 3)):
            sid = f"s{rng.randrange(12)}"
            if sid in current and rng.random() < 0.3:
                del current[sid]
            else:
                lat, lon = rng.choice(places)
                current[sid] = service(sid, lat + rng.uniform(0, 0.01), lon, version=gen + 1)
        pub.publish(PublishedSet(APEX, gen, tuple(current.values())))
    fresh = ZonePublisher(tmp_path / "fresh", make_settings())
    fresh.publish(PublishedSet(APEX, 99, tuple(current.values())))
    assert _bodies(tmp_path / "inc") == _bodies(tmp_path / "fresh")
    assert any("PTR" in b for b in _bodies(tmp_path / "inc").values())


def test_delegating_a_first_character_removes_its_shard_file(tmp_path: Path):
    pub = ZonePublisher(tmp_path, make_settings(delegations=[]))
    pub.publish(PublishedSet(APEX, 1, ()))
    assert (tmp_path / zone_file_name(shard_origin("9", APEX))).exists()
    later = ZonePublisher(tmp_path, make_settings())
    result = later.publish(PublishedSet(APEX, 2, ()))
    assert result.removed == (shard_origin("9", APEX),)
    assert not (tmp_path / zone_file_name(shard_origin("9", APEX))).exists()
    (tmp_path / "db.unrelated.example").write_text("; someone else's file\n")
    later.publish(PublishedSet(APEX, 3, (service("lab-a"),)))
    assert (tmp_path / "db.unrelated.example").exists()  # files without our marker are never touched


def test_dnssec_publishes_ds_for_each_child(tmp_path: Path):
    key = generate_key(tmp_path / "keys", APEX)
    pub = ZonePublisher(tmp_path / "z", make_settings(), [key])
    pub.publish(PublishedSet(APEX, 1, ()))
    apex = _load(tmp_path / "z", APEX)
    for child in pub.origins()[1:]:
        ds = apex.find_rdataset(child + ".", "DS")
        assert key.ds(child) in set(ds)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"apex": "bad..name"}, "apex"),
        ({"nameservers": []}, "nameservers"),
        ({"nameservers": [{"name": f"ns1.{APEX}"}]}, "needs addresses"),
        ({"nameservers": [{"name": "ns1.other.example", "addresses": ["300.1.1.1"]}]}, "not an IPv4 or IPv6"),
        ({"nameservers": [{"name": "ns1.other.example", "addresses": ["192.0.2.1"]}]}, "outside the apex"),
        ({"delegations": [{"prefix": "dr5!", "nameservers": [{"name": "ns.x.example"}]}]}, "geohash alphabet"),
        (
            {
                "delegations": [
                    {"prefix": "dr5", "nameservers": [{"name": "ns.x.example"}]},
                    {"prefix": "dr5x", "nameservers": [{"name": "ns.y.example"}]},
                ]
            },
            "nest",
        ),
        (
            {
                "delegations": [
                    {"prefix": "dr5x", "nameservers": [{"name": "ns.x.example", "addresses": ["192.0.2.1"]}]}
                ]
            },
            "no glue",
        ),
        ({"refresh": 1}, "refresh"),
        ({"colour": "blue"}, "colour"),
    ],
)
def test_bad_settings_name_the_problem(change: dict, message: str):
    with pytest.raises(SettingsError, match=message):
        make_settings(**change)


def test_apex_name_server_inside_a_child_zone_is_refused(tmp_path: Path):
    settings = make_settings(nameservers=[{"name": f"ns1.d.{APEX}", "addresses": ["192.0.2.1"]}])
    with pytest.raises(SettingsError, match="inside the child zone"):
        ZonePublisher(tmp_path, settings)


def test_settings_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    toml = tmp_path / "dns.toml"
    toml.write_text(f'apex = "{APEX}"\n[[nameservers]]\nname = "ns1.{APEX}"\naddresses = ["127.0.0.1", "::1"]\n')
    assert load_settings(toml).nameservers[0].addresses == ("127.0.0.1", "::1")
    js = tmp_path / "dns.json"
    js.write_text(json.dumps({"apex": APEX, "nameservers": [{"name": "ns.other.example"}]}))
    monkeypatch.setenv("OPENFLAME_DNS_CONFIG", str(js))
    assert load_settings().apex == APEX
    (tmp_path / "broken.toml").write_text("apex = ")
    with pytest.raises(SettingsError, match="does not parse"):
        load_settings(tmp_path / "broken.toml")
    monkeypatch.delenv("OPENFLAME_DNS_CONFIG")
    with pytest.raises(SettingsError, match="OPENFLAME_DNS_CONFIG"):
        load_settings()
    pub = publisher_from_registry(object(), str(tmp_path / "z"), config=str(toml))
    assert pub.apex == APEX

    class Reg:
        apex = "elsewhere.example.org"

    with pytest.raises(SettingsError, match="differs"):
        publisher_from_registry(Reg(), str(tmp_path / "z"), config=str(toml))


def test_keys_round_trip_and_bad_key_files(tmp_path: Path):
    key = generate_key(tmp_path, APEX)
    assert os.stat(f"{key.base}.private").st_mode & 0o777 == 0o600
    assert load_key(f"{key.base}.key") == key
    assert find_keys(tmp_path) == [key]
    os.unlink(f"{key.base}.private")
    with pytest.raises(KeyFileError, match="missing"):
        load_key(key.base)
    with pytest.raises(KeyFileError, match="does not exist"):
        find_keys(tmp_path / "nothing-here")
    (tmp_path / "empty").mkdir()
    with pytest.raises(KeyFileError, match="no K"):
        find_keys(tmp_path / "empty")
    (tmp_path / "Kbad.key").write_text("not a key\n")
    (tmp_path / "Kbad.private").write_text("")
    with pytest.raises(KeyFileError, match="not a DNSKEY"):
        load_key(tmp_path / "Kbad")


def test_corefile_serves_every_zone_with_its_own_block(tmp_path: Path):
    key = generate_key(tmp_path, APEX)
    text = render_corefile(
        CorefileOptions(tmp_path, [APEX, f"d.{APEX}"], 5300, transfer_to=["192.0.2.53"], keys=[key], ready_port=8181)
    )
    assert f"{APEX}:5300 {{" in text and f"d.{APEX}:5300 {{" in text
    assert text.count("    file ") == 2 and text.count("reload 1s") == 2
    assert text.count("ready 127.0.0.1:8181") == 1  # only one ready per listener
    assert "to 192.0.2.53" in text and f"key file {key.base}" in text


def test_cli_init_keygen_and_print_corefile(tmp_path: Path):
    cfg = tmp_path / "dns.json"
    cfg.write_text(json.dumps({"apex": APEX, "nameservers": [{"name": f"ns1.{APEX}", "addresses": ["127.0.0.1"]}]}))
    runner = CliRunner()
    r = runner.invoke(app, ["dns", "keygen", "--keys", str(tmp_path / "keys"), "--config", str(cfg)])
    assert r.exit_code == 0, r.output
    assert "IN DS" in r.output
    r = runner.invoke(app, ["dns", "init", "--zones", str(tmp_path / "z"), "--config", str(cfg)])
    assert r.exit_code == 0, r.output
    assert len(served_origins(tmp_path / "z")) == 34
    args = ["dns", "serve", "--zones", str(tmp_path / "z"), "--port", "5399", "--keys", str(tmp_path / "keys")]
    r = runner.invoke(app, [*args, "--print-corefile"])
    assert r.exit_code == 0, r.output
    assert f"{APEX}:5399" in r.output and "dnssec" in r.output
    r = runner.invoke(app, ["dns", "serve", "--zones", str(tmp_path / "missing"), "--port", "5399"])
    assert r.exit_code == 2 and "does not exist" in r.output
    r = runner.invoke(app, ["dns", "init", "--zones", str(tmp_path / "z2"), "--config", str(tmp_path / "nope.json")])
    assert r.exit_code == 2 and "cannot read" in r.output


def test_cli_build_uses_the_cached_binary_or_says_what_is_wrong(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    runner = CliRunner()
    r = runner.invoke(app, ["dns", "build"])
    assert r.exit_code == 0, r.output
    assert os.access(r.output.strip().splitlines()[-1], os.X_OK)
    not_exec = tmp_path / "coredns"
    not_exec.write_text("")
    monkeypatch.setenv("OPENFLAME_COREDNS", str(not_exec))
    r = runner.invoke(app, ["dns", "build"])
    assert r.exit_code == 2 and "not an executable" in r.output


def test_registry_finds_the_dns_publisher_by_entry_point(tmp_path: Path):
    from importlib.metadata import entry_points

    (ep,) = [e for e in entry_points(group="openflame.publishers") if e.name == "dns"]
    cfg = tmp_path / "dns.json"
    cfg.write_text(json.dumps({"apex": APEX, "nameservers": [{"name": "ns.other.example"}]}))

    class RegistrySettings:
        apex = APEX

    pub = ep.load()(RegistrySettings(), zone_dir=str(tmp_path / "z"), config=str(cfg))
    pub.publish(PublishedSet(APEX, 1, (service("lab-a"),)))
    assert (tmp_path / "z" / zone_file_name(instance_zone(APEX))).exists()
