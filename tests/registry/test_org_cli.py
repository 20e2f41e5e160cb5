"""``openflame org``: an organization's whole side of a registry through the command, against a
real registry process, with its own dns-01 challenge served by the command itself."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from openflame.common.processes import free_port
from openflame.protocol.keys import SigningKey
from openflame.testbed.onboarding import spec
from openflame.testbed.processes import RegistryProcess


def _org(env: dict[str, str], *args: str, check: bool = True) -> subprocess.CompletedProcess:
    out = subprocess.run([sys.executable, "-m", "openflame.cli", "org", *args], capture_output=True, text=True,
                         env=env, timeout=60)  # fmt: skip
    if check:
        assert out.returncode == 0, out.stdout + out.stderr
    return out


def test_an_organization_onboards_with_the_org_command(tmp_path: Path) -> None:
    dns_port = free_port()
    reg = RegistryProcess(tmp_path / "reg", None, f"127.0.0.1:{dns_port}")
    env = {**os.environ, "OPENFLAME_ORG_CONFIG": str(tmp_path / "org.json")}
    try:
        token = reg.cli("org", "create", "acme", "ACME Offices")["token"]
        reg.start()
        # A wrong token is refused at login, in one line.
        bad = _org(env, "login", reg.url, "--token", "oft_0000000000000000_" + "x" * 43, check=False)
        assert bad.returncode == 1 and "refused the token" in bad.stderr and "Traceback" not in bad.stderr
        assert "logged in" in _org(env, "login", reg.url, "--token", token).stdout
        assert (tmp_path / "org.json").stat().st_mode & 0o777 == 0o600

        added = _org(env, "domain", "add", "acme.test").stdout
        assert "_openflame-challenge.acme.test" in added and "pending" in added
        server = subprocess.Popen(
            [sys.executable, "-m", "openflame.cli", "org", "domain", "serve-challenge", "acme.test",
             "--dns-port", str(dns_port)], env=env, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            assert "dns-01" in server.stdout.readline()
            verified = json.loads(_org(env, "domain", "verify", "acme.test", "--json").stdout)
            assert verified["status"] == "verified" and verified["covers"] == "domain and subdomains"
        finally:
            server.send_signal(signal.SIGTERM)
            server.wait(10)

        key = SigningKey.generate()
        key.save(tmp_path / "node.pem")
        out = _org(env, "node-key", "enroll", str(tmp_path / "node.pem"), "--label", "n1", "--json")
        enrolled = json.loads(out.stdout)
        assert enrolled["keyid"] == key.keyid
        (tmp_path / "spec.json").write_text(json.dumps(spec("hall", "acme.test")))
        svc = json.loads(_org(env, "service", "register", str(tmp_path / "spec.json"), "--node-key", key.keyid,
                              "--json").stdout)  # fmt: skip
        assert svc["live"] and svc["version"] == 1
        assert "hall: live" in _org(env, "service", "list").stdout
        # The registry's refusals come through as its code and message, exit 1.
        other = spec("yard", "elsewhere.test")
        (tmp_path / "other.json").write_text(json.dumps(other))
        refused = _org(env, "service", "register", str(tmp_path / "other.json"), "--node-key", key.keyid, check=False)
        assert refused.returncode == 1 and "domain_not_verified" in refused.stderr
        # Building and levels as flags: put in the spec's coverage, shown back.
        lv = ["--building", "acme-hq", "--building-name", "ACME HQ", "--osm", "way/42",
              "--level", "Ground:0:280:283.5", "--level", "Mezz:1:283.5:286:wgs84-ellipsoid"]  # fmt: skip
        shown = _org(env, "service", "register", str(tmp_path / "spec.json"), *lv).stdout
        assert "building acme-hq (ACME HQ), OSM way/42" in shown, shown
        assert "level Ground (ordinal 0): 280.0 to 283.5 m, wgs84-ellipsoid" in shown, shown
        assert "level Mezz (ordinal 1): 283.5 to 286.0 m" in shown, shown
        # Another of the organization's services on the same floor: refused, naming "hall".
        (tmp_path / "hall2.json").write_text(json.dumps(spec("hall-2", "acme.test")))
        clash = _org(env, "service", "register", str(tmp_path / "hall2.json"), "--node-key", key.keyid,
                     "--building", "acme-hq", "--level", "Upper:1:285:288", check=False)  # fmt: skip
        assert clash.returncode == 1 and "level_overlap" in clash.stderr and "'hall'" in clash.stderr, clash.stderr
        assert "285 to 288 m" in clash.stderr and "283.5 to 286 m" in clash.stderr, clash.stderr
        # Flags written wrong: exit 2, the form to write, no traceback, nothing sent.
        for bad, says in ((["--level", "Ground:0:280"], "NAME:ORDINAL:MIN_M:MAX_M"),
                          (["--level", "Ground:zero:280:283"], "not an integer"),
                          (["--level", "Ground:0:low:283"], "must be numbers"),
                          (["--building-name", "HQ"], "need --building"),
                          (["--level", "Ground:0:280:283"], "levels need a building"),
                          (["--building", "acme hq"], "coverage.building.id")):  # fmt: skip
            out = _org(env, "service", "register", str(tmp_path / "hall2.json"), *bad, check=False)
            assert out.returncode == 2 and says in out.stderr and "Traceback" not in out.stderr, (bad, out.stderr)
        assert "deregistered hall" in _org(env, "service", "deregister", "hall").stdout
        assert "not_found: no service 'hall'" in _org(env, "service", "show", "hall", check=False).stderr
    finally:
        reg.stop()
