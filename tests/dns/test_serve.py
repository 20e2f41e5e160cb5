"""`openflame dns serve` as an operator runs it: a real process tree, stopped by signals."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import dns.exception
import dns.message
import dns.query
import pytest

from openflame.common.processes import free_port

from .conftest import APEX


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(x) for x in text.split()]


def _alive(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "\nState:\tZ" not in status  # a zombie has exited


def _wait(cond, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


@pytest.fixture
def zones(tmp_path: Path) -> Path:
    cfg = tmp_path / "dns.json"
    cfg.write_text(json.dumps({"apex": APEX, "nameservers": [{"name": f"ns1.{APEX}", "addresses": ["127.0.0.1"]}]}))
    openflame = Path(sys.executable).with_name("openflame")
    subprocess.run([str(openflame), "dns", "init", "--zones", str(tmp_path / "z"), "--config", str(cfg)], check=True)
    return tmp_path / "z"


def _serve(zones: Path, coredns_binary: Path) -> tuple[subprocess.Popen, int, int]:
    port = free_port()
    openflame = Path(sys.executable).with_name("openflame")
    env = dict(os.environ, OPENFLAME_COREDNS=str(coredns_binary))
    proc = subprocess.Popen(
        [str(openflame), "dns", "serve", "--zones", str(zones), "--port", str(port)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )

    def answers() -> bool:
        try:
            q = dns.message.make_query(APEX + ".", "SOA")
            return bool(dns.query.udp(q, "127.0.0.1", port=port, timeout=0.3).answer)
        except Exception:
            return False

    assert _wait(answers, 30), proc.stderr.read1().decode() if proc.poll() is not None else "no answer"
    (child,) = _children(proc.pid)
    return proc, child, port


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_a_signal_to_serve_stops_coredns(zones: Path, coredns_binary: Path, sig: int):
    """What systemd and docker send (SIGTERM), Ctrl-C (SIGINT), a closed terminal (SIGHUP): serve
    stops its CoreDNS and exits 0, and no child outlives it."""
    proc, child, _ = _serve(zones, coredns_binary)
    assert _alive(child)
    proc.send_signal(sig)
    assert proc.wait(timeout=15) == 0
    assert _wait(lambda: not _alive(child), 5), f"CoreDNS {child} outlived serve after signal {sig}"


def test_coredns_does_not_outlive_a_killed_serve(zones: Path, coredns_binary: Path):
    """Even SIGKILL, which no handler sees: the kernel stops CoreDNS (PR_SET_PDEATHSIG)."""
    proc, child, port = _serve(zones, coredns_binary)
    proc.kill()
    proc.wait(timeout=5)
    assert _wait(lambda: not _alive(child), 5), f"CoreDNS {child} outlived a killed serve"
    with pytest.raises((dns.exception.Timeout, ConnectionRefusedError)):  # nothing answers on the port any more
        dns.query.udp(dns.message.make_query(APEX + ".", "SOA"), "127.0.0.1", port=port, timeout=0.5)


@pytest.mark.parametrize("verbose", [False, True])
def test_coredns_info_lines_reach_the_terminal_only_when_verbose(zones, coredns_binary, verbose):
    """A zone reload makes CoreDNS log an [INFO] line (and it prints a start banner): an operator
    sees them with --verbose; by default only serve's own line, and CoreDNS's warnings and errors."""
    port = free_port()
    openflame = Path(sys.executable).with_name("openflame")
    env = {k: v for k, v in os.environ.items() if k != "OPENFLAME_VERBOSE"}
    env["OPENFLAME_COREDNS"] = str(coredns_binary)
    cmd = [str(openflame), "dns", "serve", "--zones", str(zones), "--port", str(port), "--reload", "200ms"]
    proc = subprocess.Popen([*cmd, *(["--verbose"] if verbose else [])], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)  # fmt: skip
    apex_file = zones / f"db.{APEX}"

    def soa_serial() -> int | None:
        try:
            q = dns.message.make_query(APEX + ".", "SOA")
            ans = dns.query.udp(q, "127.0.0.1", port=port, timeout=0.3).answer
            return ans[0][0].serial if ans else None
        except dns.exception.DNSException:
            return None

    try:
        assert _wait(lambda: soa_serial() is not None, 30)
        old = soa_serial()
        text = apex_file.read_text()
        apex_file.write_text(text.replace(f" {old} ", f" {old + 1} ", 1))
        assert _wait(lambda: soa_serial() == old + 1, 10), "CoreDNS did not reload the zone"
        time.sleep(0.3)
    finally:
        proc.send_signal(signal.SIGTERM)
        err = proc.communicate(timeout=20)[1].decode()
    assert proc.returncode == 0, err
    lines = err.splitlines()
    assert any(ln.startswith("serving ") for ln in lines), err
    reloaded = [ln for ln in lines if ln.startswith("[INFO]") and "reloaded" in ln]
    if verbose:
        assert reloaded and any("CoreDNS-" in ln for ln in lines), err
    else:
        assert not reloaded and not any(ln.startswith("[INFO]") or "CoreDNS-" in ln for ln in lines), err
