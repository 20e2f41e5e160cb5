"""docs/walkthrough.md, run as written: every ``sh`` block, in order, in one bash, from an empty
folder (the four port numbers swapped for free ones). It passes only if every command succeeds,
the app discovers the node through DNS and localizes through the discovered endpoint, no command
prints a traceback or a third-party log line, and no process outlives the walk-through."""

from __future__ import annotations

import itertools
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from openflame.common.processes import free_port

from .conftest import ROOT, SHARED

DOC = ROOT / "docs" / "walkthrough.md"
PORTS = ("18400", "18453", "18454", "18481")

#: Lines that would be a third-party log line or a traceback at the default verbosity. Our own
#: lines ("<time> INFO openflame.<part>: ...") and progress bars are fine.
NOISE = [
    re.compile(r"Traceback \(most recent call last\)"),
    re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+ (DEBUG|INFO|WARNING|ERROR) (?!openflame)"),
    re.compile(r"^(INFO|WARNING|ERROR|DEBUG):\s"),  # uvicorn's and logging's default formats
    re.compile(r"^\[(INFO|WARNING|ERROR)\]"),  # CoreDNS
    re.compile(r"^[IWEF]\d{8} "),  # COLMAP's glog
    re.compile(r"alembic|Context impl|Will assume"),
    re.compile(r"^\S+:\d+: \w*Warning: "),  # Python's warnings (a leaked semaphore at exit, a deprecation)
]


def blocks(text: str) -> list[str]:
    return re.findall(r"^```sh\n(.*?)^```", text, flags=re.S | re.M)


def test_the_doc_has_the_steps():
    b = blocks(DOC.read_text(encoding="utf-8"))
    assert len(b) >= 6
    joined = "\n".join(b)
    for step in ("registry serve", "dns serve", "node build", "domain verify", "node-key enroll", "node serve",
                 "openflame discover", "node localize"):  # fmt: skip
        assert step in joined, step


@pytest.mark.skipif(not (SHARED / "data" / "sacre_coeur" / "mapping").is_dir(), reason="shared data missing")
def test_the_walkthrough_runs_as_written(tmp_path: Path) -> None:
    text = DOC.read_text(encoding="utf-8")
    for old in PORTS:
        text = text.replace(old, str(free_port()))
    parts = blocks(text)
    script = ["exec 2>&1"]
    for i, b in enumerate(parts):
        script += [f'echo "@@block {i} $(date +%s.%N)"', b]
    script.append('echo "@@block end $(date +%s.%N)"')
    env = {**os.environ, "SHARED": str(SHARED), "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    env.pop("OPENFLAME_ORG_CONFIG", None)
    env["XDG_STATE_HOME"] = str(tmp_path / "xdg-state")  # a newcomer's state: nothing seen before
    log = tmp_path / "walkthrough.log"  # a file, not a pipe: a process that outlives bash must not hang the test
    with open(log, "w") as f:
        proc = subprocess.Popen(
            ["bash", "-c", "\n".join(script)], cwd=tmp_path, env=env, stdout=f, stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip
        try:
            proc.wait(timeout=600)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            pytest.fail(f"the walk-through did not finish in 600 s:\n{log.read_text()[-6000:]}")
    out = log.read_text(encoding="utf-8", errors="replace")
    times = [(m.group(1), float(m.group(2))) for m in re.finditer(r"^@@block (\S+) (\S+)$", out, flags=re.M)]
    took = {name: round(t1 - t0, 1) for (name, t0), (_, t1) in itertools.pairwise(times)}
    print(f"\nwalk-through: seconds per block {took}, total {times[-1][1] - times[0][1]:.0f} s" if times else "")
    assert proc.returncode == 0, out[-8000:]
    # Nothing outlives the walk-through: every process it started (CoreDNS included) is gone.
    deadline = time.monotonic() + 10
    while True:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        if time.monotonic() > deadline:
            left = subprocess.run(["ps", "-o", "pid,args", "-g", str(proc.pid)], capture_output=True, text=True).stdout
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail(f"a process of the walk-through outlived it:\n{left}")
        time.sleep(0.2)
    noisy = [ln for ln in out.splitlines() if any(p.search(ln) for p in NOISE)]
    assert not noisy, "third-party log lines or tracebacks:\n" + "\n".join(noisy[:20])
    # The app found the node through DNS, verified, and the node localized through that endpoint.
    assert '"service_id": "lab"' in out and '"via": "dns"' in out, out[-6000:]
    assert '"status": "ok"' in out, out[-6000:]
