"""Local processes of every part's tools, tests and benchmarks: a loopback port free for both UDP
and TCP (a DNS server needs both), and stopping a child process cleanly (SIGTERM, then SIGKILL)."""

from __future__ import annotations

import socket
import subprocess


def free_port() -> int:
    """A port free for both UDP and TCP on loopback (DNS needs both)."""
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as t:
            t.bind(("127.0.0.1", 0))
            port = t.getsockname()[1]
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
                try:
                    u.bind(("127.0.0.1", port))
                except OSError:
                    continue
            return port
    raise OSError("no port free for both UDP and TCP on 127.0.0.1")


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> int:
    """Stop ``proc``: SIGTERM (a clean shutdown), SIGKILL when it is still running after
    ``timeout`` seconds; its exit status."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode
