"""`make test`: the whole suite as two pytest processes side by side, one per core.

The suite is mostly single-threaded Python waiting on its own servers, so one process leaves a
core idle. Each group is a set of test folders chosen so the two take about the same time and
share nothing they would both build: group ``a`` is the OpenAPI fuzzing (the suite's longest
tests), the registry, DNS, the Python client, and the node tests that build maps of their own
(``NODE_IN_A``: capture imports, update, align); group ``b`` is everything else, where the maps
and the TypeScript SDK are built (the node, federation, web, deploy and TypeScript tests). Each
process has its own ``--basetemp`` (in ``/tmp``) and PostGIS cluster; the demo maps, shared with
the compose stack test, are built under a lock per map.

Usage: ``python -m tests.run_groups [pytest arguments]``. Arguments go to both processes. With
``--junitxml=F`` each writes its own report and the two are merged into ``F``. When the arguments
name test paths, pytest runs once, as usual (no split). Each group's output goes to
``out/test-<group>.log`` and is printed, prefixed, line by line as it comes.

Exit status: 0 when both groups pass. A group that collects nothing (pytest's 5) fails the run,
unless the arguments select tests (``-k``/``-m``) and the other group ran some.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: Group ``a``'s folders; group ``b`` is the rest of ``tests/`` (a new folder lands there).
GROUP_A = ("tests/e2e", "tests/registry", "tests/dns")
#: Node tests that build maps of their own (the capture imports; the living maps of update, align and
#: geo-registration), not the demo's, moved to group ``a`` so the two groups take about the same
#: time (``.ci/run``'s ``--durations`` shows the balance).
NODE_IN_A = ("test_capture_*.py", "test_update*.py", "test_align.py", "test_georegister.py")
#: Files of tests/client that go to group ``b`` with the browser tests: they build the TypeScript
#: SDK and the pages (tests/ts_sdk.py), which the pages under test are served from.
CLIENT_IN_B = ("test_ts_sdk.py", "test_web_example.py", "test_ts_package.py", "test_webxr_iwer.py")
NO_TESTS = 5


def group_a_paths() -> list[str]:
    """Group ``a``: its folders, and the client tests that do not touch the TypeScript build."""
    client = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "tests" / "client").glob("test_*.py"))
    node = sorted(
        p.relative_to(ROOT).as_posix() for pattern in NODE_IN_A for p in (ROOT / "tests" / "node").glob(pattern)
    )
    return [*GROUP_A, *(p for p in client if Path(p).name not in CLIENT_IN_B), *node]


def _split(args: list[str]) -> tuple[list[str], str | None, bool]:
    """(the arguments without --junitxml, the report path, whether they name test paths)."""
    rest, report, paths = [], None, False
    it = iter(args)
    takes_value = {"-k", "-m", "-p", "-c", "-o", "--basetemp", "--durations", "--maxfail", "--rootdir", "-W"}
    for a in it:
        if a.startswith("--junitxml=") or a.startswith("--junit-xml="):
            report = a.split("=", 1)[1]
        elif a in ("--junitxml", "--junit-xml"):
            report = next(it)
        elif a in takes_value:
            rest += [a, next(it)]
        else:
            if not a.startswith("-") and (ROOT / a.split("::")[0]).exists():
                paths = True
            rest.append(a)
    return rest, report, paths


def _merge(parts: list[Path], out: Path) -> None:
    suites = ET.Element("testsuites")
    for p in parts:
        if p.is_file():
            root = ET.parse(p).getroot()
            suites.extend(root.iter("testsuite") if root.tag == "testsuites" else [root])
    tmp = out.with_name(out.name + ".tmp")
    ET.ElementTree(suites).write(tmp, encoding="utf-8", xml_declaration=True)
    tmp.replace(out)


def _stream(name: str, proc: subprocess.Popen, log: Path) -> None:
    assert proc.stdout is not None
    with log.open("wb") as f:
        for line in proc.stdout:
            f.write(line)
            f.flush()
            sys.stdout.buffer.write(f"[{name}] ".encode() + line)
            sys.stdout.buffer.flush()


def main(argv: list[str]) -> int:
    args, report, paths = _split(argv)
    python = sys.executable
    if paths:
        cmd = [python, "-m", "pytest", *argv]
        return subprocess.call(cmd, cwd=ROOT)
    out = ROOT / "out"
    out.mkdir(exist_ok=True)
    a_paths = group_a_paths()
    groups = {"a": a_paths, "b": ["tests", *(f"--ignore={g}" for g in a_paths)]}
    has_basetemp = any(a == "--basetemp" or a.startswith("--basetemp=") for a in args)
    procs: dict[str, tuple[subprocess.Popen, threading.Thread, Path | None]] = {}
    t0 = time.monotonic()
    for name, selection in groups.items():
        # A short path of its own (unix sockets of PostGIS and the browser live under it).
        extra = [] if has_basetemp else [f"--basetemp={tempfile.mkdtemp(prefix=f'openflame-tests-{name}-')}/t"]
        part = Path(f"{report}.{name}") if report else None
        if part is not None:
            part.unlink(missing_ok=True)
            extra.append(f"--junitxml={part}")
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OPENFLAME_TEST_GROUP": name}
        proc = subprocess.Popen(
            [python, "-m", "pytest", *selection, *args, *extra],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        thread = threading.Thread(target=_stream, args=(name, proc, out / f"test-{name}.log"), daemon=True)
        thread.start()
        procs[name] = (proc, thread, part)
    try:
        codes = {}
        for name, (proc, thread, _) in procs.items():
            codes[name] = proc.wait()
            thread.join()
    except KeyboardInterrupt:
        for proc, _, _ in procs.values():
            proc.terminate()
        raise
    if report:
        _merge([part for _, _, part in procs.values() if part is not None], Path(report))
    took = time.monotonic() - t0
    print(f"run_groups: {', '.join(f'{n} exited {c}' for n, c in codes.items())} after {took:.0f} s")
    selects = any(a in ("-k", "-m") or a.startswith(("-k=", "-m=")) for a in args)
    real = [c for c in codes.values() if c != NO_TESTS]
    if selects and real:
        return max(real)
    return max(codes.values())


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
