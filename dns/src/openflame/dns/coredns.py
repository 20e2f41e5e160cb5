"""The slim CoreDNS build, its Corefile, and a managed CoreDNS process.

The Go module in ``gobuild/`` imports only the plugins the Corefile uses. The binary is cached
outside the repository, keyed by the CoreDNS version and a hash of the module's files, so a
set-up or CI run builds it once per machine:

- ``$OPENFLAME_COREDNS``: use this binary as is (no build);
- otherwise ``$OPENFLAME_CACHE_DIR`` (default ``$XDG_CACHE_HOME/openflame`` or ``~/.cache/openflame``)
  ``/coredns/<version>-<hash>/coredns``.
"""

from __future__ import annotations

import atexit
import ctypes
import fcntl
import hashlib
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import urllib.request
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import dns.exception
import dns.message
import dns.query
import dns.rdatatype
from openflame.common.files import write_atomic
from openflame.common.processes import stop_process

from .zones import ZONE_MARKER, zone_file_name

COREDNS_VERSION = "v1.15.0"
GOBUILD_DIR = Path(__file__).parent / "gobuild"
BINARY_ENV = "OPENFLAME_COREDNS"
CACHE_ENV = "OPENFLAME_CACHE_DIR"
#: Go's GC target for CoreDNS unless the environment sets GOGC: 50 holds 22 % less memory than
#: Go's 100 at 100k services for the same queries/s (bench/dns_choices.py; docs/dns.md).
DEFAULT_GOGC = "50"


def coredns_env(env: dict[str, str] | None = None) -> dict[str, str]:
    out = dict(os.environ if env is None else env)
    out.setdefault("GOGC", DEFAULT_GOGC)
    return out


class CoreDnsError(RuntimeError):
    """CoreDNS could not be built, configured or started; the message says why."""


def cache_root() -> Path:
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "openflame"


def go_sources() -> list[Path]:
    """The files the build compiles: go.mod, go.sum and every non-test ``.go`` file of the module
    (main.go and the plugins' packages under ``plugin/``), in a stable order."""
    files = [GOBUILD_DIR / "go.mod", GOBUILD_DIR / "go.sum"]
    files += sorted(
        p for p in GOBUILD_DIR.rglob("*.go") if not p.name.endswith("_test.go") and "testdata" not in p.parts
    )
    return files


def build_key() -> str:
    """CoreDNS version plus a hash of the Go module's sources, so editing any of them rebuilds."""
    h = hashlib.sha256()
    for path in go_sources():
        name = path.relative_to(GOBUILD_DIR).as_posix()
        h.update(name.encode() + b"\0" + path.read_bytes())
    return f"{COREDNS_VERSION}-{h.hexdigest()[:12]}"


def cached_binary_path() -> Path:
    if os.environ.get(BINARY_ENV):
        return Path(os.environ[BINARY_ENV])
    return cache_root() / "coredns" / build_key() / "coredns"


def build_coredns(force: bool = False, log=print) -> Path:
    """Return the path of a runnable CoreDNS, building it (a few minutes) if the cache lacks it."""
    target = cached_binary_path()
    if os.environ.get(BINARY_ENV):
        if not os.access(target, os.X_OK):
            raise CoreDnsError(f"${BINARY_ENV}={target} is not an executable file")
        return target
    if target.is_file() and not force:
        return target
    go = shutil.which("go")
    if go is None:
        raise CoreDnsError(
            "CoreDNS is not built and the Go toolchain is missing: install Go >= 1.26 (Debian: golang-go) "
            f"or point ${BINARY_ENV} at a CoreDNS binary"
        )
    target.parent.mkdir(parents=True, exist_ok=True)
    # One build at a time per cache entry: parallel set-ups wait for the first one.
    with open(target.parent / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if target.is_file() and not force:
            return target
        tmp = target.parent / f".coredns.{os.getpid()}.tmp"
        log(f"building CoreDNS {COREDNS_VERSION} into {target} (takes minutes the first time)")
        t0 = time.monotonic()
        env = dict(os.environ, CGO_ENABLED="0")
        cmd = [go, "build", "-trimpath", "-buildvcs=false", "-ldflags", "-s -w", "-o", str(tmp), "."]
        proc = subprocess.run(cmd, cwd=GOBUILD_DIR, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            tmp.unlink(missing_ok=True)
            raise CoreDnsError(f"go build of CoreDNS failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
        os.replace(tmp, target)
        log(f"built CoreDNS in {time.monotonic() - t0:.0f} s: {target.stat().st_size / 1e6:.1f} MB")
    return target


@dataclass(frozen=True)
class DohOptions:
    """The DoH front (``dohfront`` in the slim build, gobuild/plugin/dohfront): RFC 8484 on
    ``https://<listen>/dns-query`` with CORS, forwarding to the DNS listener. Without ``cert`` and
    ``key`` it serves plain HTTP (behind a TLS proxy, or on loopback)."""

    listen: str  # host:port
    cert: Path | None = None
    key: Path | None = None
    origins: Sequence[str] = ("*",)  # allowed browser origins; "*" = any (the zones are public data)

    def __post_init__(self) -> None:
        if (self.cert is None) != (self.key is None):
            raise CoreDnsError("the DoH front needs both a certificate and its key, or neither")
        host, _, port = self.listen.rpartition(":")
        if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            raise CoreDnsError(f"DoH listen address {self.listen!r} must be host:port")
        for o in self.origins:
            if o != "*" and not o.startswith(("https://", "http://")):
                raise CoreDnsError(f"DoH origin {o!r} must be * or an http(s) origin such as https://app.example")

    @property
    def url(self) -> str:
        return f"{'https' if self.cert else 'http'}://{self.listen}/dns-query"


#: How zones are served: ``ofzones`` (gobuild/plugin/ofzones: one server block, every zone file of the
#: directory in one compact index) or ``file`` (CoreDNS's file plugin, one server block per zone).
BACKENDS = ("ofzones", "file")
DEFAULT_BACKEND = "ofzones"


@dataclass
class CorefileOptions:
    zone_dir: Path
    origins: Sequence[str]  # every zone to serve; the shortest is the apex
    port: int
    bind: str = "127.0.0.1"
    reload: str = "1s"  # how often CoreDNS checks each zone file
    reload_by_mtime: bool = True  # check the file's mtime (one stat) rather than open it and parse its SOA
    ready_port: int | None = None
    transfer_to: Sequence[str] = ()  # addresses allowed to AXFR/IXFR and sent NOTIFY ("*" for anyone)
    log_queries: bool = False
    cache_seconds: int = 0  # > 0: CoreDNS's cache in front of each zone, answers at most this old
    extra: dict[str, str] = field(default_factory=dict)
    doh: DohOptions | None = None  # a DoH front for browsers, in the apex block
    backend: str = DEFAULT_BACKEND  # "ofzones" (one index for the directory) or "file" (a block per zone)


def apex_of(origins: Sequence[str]) -> str:
    """The registry's apex among the zones served: the origin with the most zones under it (the
    shortest among equals), so an operator's own shorter zone beside it is not taken for it."""
    if not origins:
        raise CoreDnsError("no zones to serve")
    under: Counter[str] = Counter()  # name -> how many origins lie below it (one pass over labels)
    for o in set(origins):
        labels = o.split(".")
        for i in range(1, len(labels)):
            under[".".join(labels[i:])] += 1
    return max(origins, key=lambda a: (under[a], -len(a), a))


def render_corefile(opts: CorefileOptions) -> str:
    """The Corefile for the zones of ``opts.zone_dir``. Signed zones are served as they are (the
    publisher signs them; no ``dnssec`` plugin).

    ``ofzones`` (default): one server block for the apex; the plugin serves every zone file of the
    publisher in the directory, finds the zone by a map lookup per label, routes a child zone's DS
    to its parent and checks each file's mtime every ``reload``. Origins outside the apex (zones
    of the operator's own, not the publisher's) get a ``file`` block each. ``file``: one server block per zone (CoreDNS
    finds a block by a map lookup per label; the ``file`` and ``auto`` plugins scan their zones
    linearly), each block reloads its own zone file, and DS queries for a child zone are routed
    to the apex block that holds the DS."""
    if not opts.origins:
        raise CoreDnsError("no zones to serve")
    if opts.backend not in BACKENDS:
        raise CoreDnsError(f"unknown DNS backend {opts.backend!r}; known: {', '.join(BACKENDS)}")
    apex = apex_of(opts.origins)
    snippet = ["(openflame) {", f"    bind {opts.bind}", "    errors"]
    if opts.log_queries:
        snippet.append("    log")
    snippet.append("}")
    out = ["# Rendered by openflame-dns; regenerate rather than edit.", *snippet, ""]
    if opts.backend == "ofzones":
        out += _block(opts, apex, apex)
        # Zones outside the apex (an organization's own zone beside the registry's, as in the
        # demo): the file plugin, a block each, as with the file backend.
        for origin in sorted(o for o in opts.origins if o != apex and not o.endswith("." + apex)):
            out += _block(opts, origin, apex, backend="file")
    else:
        for origin in sorted(opts.origins, key=lambda o: (len(o), o)):
            out += _block(opts, origin, apex)
    return "\n".join(out) + "\n"


def _block(opts: CorefileOptions, origin: str, apex: str, backend: str | None = None) -> list[str]:
    out = [f"{origin}:{opts.port} {{", "    import openflame"]
    if origin == apex and opts.ready_port:
        out.append(f"    ready {opts.bind}:{opts.ready_port}")
    if origin == apex and opts.doh is not None:
        out.append(_doh_block(opts))
    if opts.cache_seconds > 0:
        t = opts.cache_seconds
        body = f"success 20000 {t} {t}\n        denial 20000 {t} {t}\n        keepttl"
        out.append(f"    cache {t} {{\n        {body}\n    }}")
    if opts.transfer_to:
        out.append(f"    transfer {{\n        to {' '.join(opts.transfer_to)}\n    }}")
    if (backend or opts.backend) == "ofzones":
        out.append(f"    ofzones {Path(opts.zone_dir).resolve()} {{\n        reload {opts.reload}\n    }}")
    else:
        path = (Path(opts.zone_dir) / zone_file_name(origin)).resolve()
        mtime = "\n        reload_by_mtime" if opts.reload_by_mtime else ""
        out.append(f"    file {path} {origin} {{\n        reload {opts.reload}{mtime}\n    }}")
    out.append("}")
    return out


def _doh_block(opts: CorefileOptions) -> str:
    d = opts.doh
    assert d is not None
    upstream = "127.0.0.1" if opts.bind in ("0.0.0.0", "::", "") else opts.bind
    lines = ["    dohfront {", f"        listen {d.listen}", f"        upstream {upstream}:{opts.port}"]
    if d.cert is not None and d.key is not None:
        lines.append(f"        tls {Path(d.cert).resolve()} {Path(d.key).resolve()}")
    lines.append(f"        origins {' '.join(d.origins)}")
    lines.append("    }")
    return "\n".join(lines)


def die_with_parent() -> None:
    """``preexec_fn`` for children: the kernel sends SIGTERM when the parent dies, even by SIGKILL
    (Linux ``PR_SET_PDEATHSIG``), so no CoreDNS outlives the process that started it."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def served_origins(zone_dir: Path) -> list[str]:
    """The zones the publisher wrote in ``zone_dir`` (files ``db.<origin>`` with its marker)."""
    origins = []
    for p in sorted(Path(zone_dir).glob("db.*")):
        with open(p, encoding="utf-8", errors="replace") as f:
            if f.readline().startswith(ZONE_MARKER):
                origins.append(p.name[3:])
    return origins


def answers_soa(zone: str, host: str, port: int, timeout: float = 0.3) -> bool:
    """Whether the DNS server at host:port answers the SOA of ``zone`` over UDP."""
    q = dns.message.make_query(zone.rstrip(".") + ".", dns.rdatatype.SOA)
    try:
        r = dns.query.udp(q, host, port=port, timeout=timeout)
    except (dns.exception.Timeout, OSError):
        return False
    return any(rr.rdtype == dns.rdatatype.SOA for rr in r.answer)


class ServerProcess:
    """A server process with its output in ``log_path``: started and waited on until it is ready,
    stopped with SIGTERM, then SIGKILL. CoreDnsServer is one; so are the tests' NSD and Knot
    (tests/dns/authservers.py)."""

    name: str  # in the errors
    proc: subprocess.Popen | None
    log_path: Path

    def _launch(
        self, cmd: Sequence[str], cwd: Path, ready: Callable[[], bool], timeout: float, **popen: Any
    ) -> None:
        """Start ``cmd`` and wait until ``ready()``; a process that exits or is not ready within
        ``timeout`` seconds raises CoreDnsError with the end of its log (and is stopped)."""
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(list(cmd), stdout=self._log, stderr=subprocess.STDOUT, cwd=cwd, **popen)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise CoreDnsError(f"{self.name} exited with {self.proc.returncode}:\n{self.log_text()[-3000:]}")
            if ready():
                return
            time.sleep(0.05)
        self._terminate()
        raise CoreDnsError(f"{self.name} did not answer within {timeout} s:\n{self.log_text()[-3000:]}")

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def _terminate(self, timeout: float = 5.0) -> None:
        if self.proc is not None:
            stop_process(self.proc, timeout)
        if getattr(self, "_log", None):
            self._log.close()


class CoreDnsServer(ServerProcess):
    """A CoreDNS process on a zone directory; start() waits until it answers for the apex."""

    name = "CoreDNS"

    def __init__(
        self,
        opts: CorefileOptions,
        binary: Path | None = None,
        workdir: Path | None = None,
        env: dict[str, str] | None = None,
    ) -> None:
        self.opts = opts
        self.env = env
        self.binary = binary or build_coredns()
        self._own_workdir = workdir is None
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix="openflame-coredns-"))
        self.proc: subprocess.Popen | None = None
        self.log_path = self.workdir / "coredns.log"

    @property
    def apex(self) -> str:
        return apex_of(self.opts.origins)

    def start(self, timeout: float = 20.0) -> CoreDnsServer:
        corefile = self.workdir / "Corefile"
        write_atomic(corefile, render_corefile(self.opts).encode())
        atexit.register(self.stop)  # a caller that crashes before stop() must not leave CoreDNS running
        self._launch(
            [str(self.binary), "-conf", str(corefile)],
            self.workdir,
            lambda: self._answers() and self._ready() and self._doh_ready(),
            timeout,
            env=coredns_env(self.env),
            preexec_fn=die_with_parent,
        )
        return self

    def _answers(self) -> bool:
        return answers_soa(self.apex, self.opts.bind, self.opts.port)

    def _ready(self) -> bool:
        if not self.opts.ready_port:
            return True
        try:
            with urllib.request.urlopen(f"http://{self.opts.bind}:{self.opts.ready_port}/ready", timeout=0.5) as r:
                return r.status == 200
        except OSError:
            return False

    def _doh_ready(self) -> bool:
        if self.opts.doh is None:
            return True
        host, _, port = self.opts.doh.listen.rpartition(":")
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=0.3):
                return True
        except OSError:
            return False

    def stop(self) -> None:
        self._terminate()
        atexit.unregister(self.stop)
        if self._own_workdir:
            shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> CoreDnsServer:
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.stop()
