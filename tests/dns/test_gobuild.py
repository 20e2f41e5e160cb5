"""The Go side of the DNS part: `go vet` and `go test` of the CoreDNS build's packages (main and
the plugins ofzones and dohfront), run by the suite so that `make test` reports them; and a
pip-installed `openflame-dns` ships every Go source and builds the same CoreDNS as the checkout.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import venv
from pathlib import Path

import pytest

from openflame.dns.coredns import GOBUILD_DIR, go_sources

REPO = Path(__file__).resolve().parents[2]


def go() -> str:
    path = shutil.which("go")
    if path is None:  # fail loudly: CoreDNS is built with Go, so the suite's machines have it
        pytest.fail("the Go toolchain is missing (deploy/dev-setup.sh installs it)")
    return path


def run_go(*args: str, cwd: Path = GOBUILD_DIR, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, CGO_ENABLED="0", GOFLAGS="-buildvcs=false")
    return subprocess.run([go(), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def test_go_vet_and_go_test_pass():
    vet = run_go("vet", "./...")
    assert vet.returncode == 0, f"go vet:\n{vet.stdout}{vet.stderr}"
    tests = run_go("test", "-count=1", "./...")
    assert tests.returncode == 0, f"go test:\n{tests.stdout}{tests.stderr}"
    # The plugins' tests ran (not "no test files"), the committed fuzz corpus among them.
    assert "ok  \tgithub.com/openflame/openflame/dns/coredns/plugin/ofzones" in tests.stdout, tests.stdout
    assert "ok  \tgithub.com/openflame/openflame/dns/coredns/plugin/dohfront" in tests.stdout, tests.stdout


def test_the_build_key_covers_every_go_source():
    names = {p.relative_to(GOBUILD_DIR).as_posix() for p in go_sources()}
    on_disk = {
        p.relative_to(GOBUILD_DIR).as_posix()
        for p in GOBUILD_DIR.rglob("*.go")
        if not p.name.endswith("_test.go") and "testdata" not in p.parts
    }
    assert on_disk <= names
    assert {"main.go", "plugin/ofzones/lookup.go", "plugin/dohfront/setup.go", "go.mod", "go.sum"} <= names


def plugins(binary: Path) -> list[str]:
    out = subprocess.run([str(binary), "-plugins"], capture_output=True, text=True, timeout=30, check=True)
    return sorted(line.strip() for line in out.stdout.splitlines() if line.strip() and ":" not in line)


def test_pip_install_ships_every_go_source_and_builds_the_same_coredns(coredns_binary: Path, tmp_path: Path):
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    # From a copy: setuptools writes build/ and *.egg-info beside the sources it builds.
    src = tmp_path / "dns-src"
    shutil.copytree(REPO / "dns", src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    pip = subprocess.run(
        [str(py), "-m", "pip", "install", "--no-deps", "--quiet", str(src)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert pip.returncode == 0, pip.stderr[-3000:]
    site = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    installed = Path(site) / "openflame" / "dns" / "gobuild"
    missing, changed = [], []
    for src in go_sources():
        rel = src.relative_to(GOBUILD_DIR)
        dst = installed / rel
        if not dst.is_file():
            missing.append(str(rel))
        elif dst.read_bytes() != src.read_bytes():
            changed.append(str(rel))
    assert not missing and not changed, f"missing {missing}, different {changed}"
    # Built from the installed sources, the same plugins are compiled in.
    out = tmp_path / "coredns"
    build = run_go("build", "-trimpath", "-ldflags", "-s -w", "-o", str(out), ".", cwd=installed)
    assert build.returncode == 0, build.stderr[-3000:]
    got, want = plugins(out), plugins(coredns_binary)
    assert "ofzones" in got and "dohfront" in got, got
    assert got == want
