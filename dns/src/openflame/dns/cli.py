"""``openflame dns``: build CoreDNS, create DNSSEC keys, initialise and serve a zone directory."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import typer

from openflame.common.files import write_atomic
from openflame.protocol.publication import PublishedSet

from .coredns import (
    DEFAULT_BACKEND,
    CoreDnsError,
    CorefileOptions,
    DohOptions,
    apex_of,
    build_coredns,
    cache_root,
    coredns_env,
    die_with_parent,
    render_corefile,
    served_origins,
    stop_process,
)
from .keys import KeyFileError, find_keys, generate_key
from .settings import SettingsError, load_settings
from .zones import RenderError, ZonePublisher, legacy_instance_zone, zone_file_name

dns_app = typer.Typer(help="Geohash zones served by CoreDNS: build, keygen, init, serve.", no_args_is_help=True)


def _fail(msg: str) -> None:
    typer.echo(f"openflame dns: {msg}", err=True)
    raise typer.Exit(2)


@dns_app.command()
def build(force: bool = typer.Option(False, help="rebuild even if the cached binary exists")) -> None:
    """Build the slim CoreDNS (cached outside the repository) and print its path."""
    try:
        path = build_coredns(force=force, log=lambda m: typer.echo(m, err=True))
    except CoreDnsError as e:
        _fail(str(e))
    typer.echo(str(path))


@dns_app.command()
def keygen(
    keys: Path = typer.Option(..., "--keys", help="directory for the key files"),
    config: Path | None = typer.Option(None, help="DNS settings (TOML/JSON); default $OPENFLAME_DNS_CONFIG"),
    apex: str | None = typer.Option(None, help="apex, if no settings file"),
) -> None:
    """Create an Ed25519 DNSSEC key (BIND file format) and print the DS for the parent zone."""
    try:
        name = apex or load_settings(config).apex
        key = generate_key(keys, name)
    except (SettingsError, KeyFileError, ValueError) as e:
        _fail(str(e))
    typer.echo(f"{key.base}.key")
    typer.echo(f"DS for the parent of {name}: {name}. IN DS {key.ds(name).to_text()}")


@dns_app.command()
def init(
    zones: Path = typer.Option(..., "--zones", help="zone directory"),
    config: Path | None = typer.Option(None, help="DNS settings (TOML/JSON); default $OPENFLAME_DNS_CONFIG"),
    keys: Path | None = typer.Option(None, "--keys", help="DNSSEC key directory: sign the zones"),
) -> None:
    """Write the zones of an empty published set (the registry fills them later); keeps existing files."""
    try:
        settings = load_settings(config)
        pub = ZonePublisher(zones, settings, find_keys(keys) if keys else ())
        if served_origins(zones):
            typer.echo(f"{zones} already holds zones; left as they are", err=True)
            return
        result = pub.publish(PublishedSet(settings.apex, 0, ()))
    except (SettingsError, KeyFileError, RenderError, OSError) as e:
        _fail(str(e))
    typer.echo(f"wrote {len(result.written)} zones into {zones}")


@dns_app.command("local-cert")
def local_cert(
    out: Path | None = typer.Option(None, "--out", help="directory (default: <cache>/doh, as --doh-local-cert uses)"),
) -> None:
    """Make (once) the self-signed certificate for a local DoH front; prints its paths and the
    SPKI hash that Chromium's --ignore-certificate-errors-spki-list takes."""
    from .tlscert import ensure_local_cert, spki_sha256_b64

    cert, key = ensure_local_cert(out or cache_root() / "doh")
    typer.echo(f"cert {cert}\nkey {key}\nspki-sha256 {spki_sha256_b64(cert)}")


def _check_signed(zones: Path, origins: list[str], keys_dir: Path) -> list[str]:
    """``serve --keys``: whether the zones are signed (by the publisher) with these keys. Warnings
    only: the publisher signs every zone at its first publication, which may come after CoreDNS
    starts (a container's ``dns init`` writes unsigned zones)."""
    tags = {str(k.tag) for k in find_keys(keys_dir)}
    legacy = legacy_instance_zone(apex_of(origins))
    out = []
    for origin in origins:
        text = (zones / zone_file_name(origin)).read_text(encoding="utf-8", errors="replace")
        if "; resign-after: " not in text[:2000]:
            if origin != legacy:  # unsigned by design (docs/dns.md#dnssec)
                out.append(f"zone {origin} is not signed (yet): the publishing registry signs it when configured "
                           "with the keys (publisher_options.keys)")  # fmt: skip
            continue
        # RRSIG SOA <alg> <labels> <ttl> <expiration> <inception> <key tag> (the owner may be left out)
        marker = " IN RRSIG SOA "
        found = {line.split(marker, 1)[1].split()[5] for line in text.splitlines() if marker in line}
        if not tags <= found:
            out.append(f"zone {origin} is signed with key tags {sorted(found)}, not {sorted(tags)}")
    return out


@dns_app.command()
def serve(
    zones: Path = typer.Option(..., "--zones", help="the registry's zone directory"),
    port: int = typer.Option(53, "--port", min=1, max=65535),
    bind: str = typer.Option("127.0.0.1", "--bind", help="address to listen on"),
    keys: Path | None = typer.Option(
        None, "--keys", help="DNSSEC key directory: warn about zones not signed with these keys"
    ),
    transfer_to: list[str] = typer.Option(
        [], "--transfer-to", help="address allowed to AXFR and sent NOTIFY (repeat; ADDR[:PORT]; '*' = any)"
    ),
    reload: str = typer.Option("1s", help="how often each zone file is checked (its mtime)"),
    backend: str = typer.Option(
        DEFAULT_BACKEND, "--backend", help="ofzones: one compact index for the directory; file: CoreDNS's file plugin"
    ),
    ready_port: int | None = typer.Option(None, help="serve CoreDNS's /ready on this port"),
    log_queries: bool = typer.Option(False, "--log", help="log every query"),
    print_corefile: bool = typer.Option(False, "--print-corefile", help="print the Corefile and exit"),
    verbose: bool = typer.Option(
        False, "--verbose", "-v", help="show CoreDNS's [INFO] lines (zone reloads) too; as `openflame --verbose` does"
    ),
    doh_port: int | None = typer.Option(
        None, "--doh-port", min=1, max=65535, help="also serve DNS over HTTPS (RFC 8484, with CORS) on this port"
    ),
    doh_bind: str | None = typer.Option(None, "--doh-bind", help="address of the DoH front (default: --bind)"),
    doh_cert: Path | None = typer.Option(None, "--doh-cert", help="TLS certificate (PEM) of the DoH front"),
    doh_key: Path | None = typer.Option(None, "--doh-key", help="its private key (PEM)"),
    doh_local_cert: bool = typer.Option(
        False, "--doh-local-cert", help="use the set-up's self-signed certificate for localhost (development)"
    ),
    doh_plain_http: bool = typer.Option(
        False, "--doh-plain-http", help="serve DoH without TLS (behind a TLS proxy, or on loopback only)"
    ),
    doh_origins: list[str] = typer.Option(
        [], "--doh-origin", help="browser origin allowed to read DoH answers (repeat; default any: '*')"
    ),
) -> None:
    """Run CoreDNS on the zone directory (foreground; SIGTERM or Ctrl-C stops it and CoreDNS)."""
    if not zones.is_dir():
        _fail(f"zone directory {zones} does not exist (create it with `openflame dns init`)")
    origins = served_origins(zones)
    if not origins:
        _fail(f"{zones} holds no openflame zone files (db.*); run `openflame dns init` or the registry first")
    doh = None
    if doh_port is not None:
        if doh_local_cert:
            if doh_cert or doh_key:
                _fail("--doh-local-cert and --doh-cert/--doh-key exclude each other")
            from .tlscert import ensure_local_cert

            doh_cert, doh_key = ensure_local_cert(cache_root() / "doh")
        if (doh_cert is None or doh_key is None) and not doh_plain_http:
            _fail("DoH needs --doh-cert and --doh-key (or --doh-local-cert, or --doh-plain-http behind a TLS proxy)")
        for f in (doh_cert, doh_key):
            if f is not None and not f.is_file():
                _fail(f"{f} is not a file")
        try:
            doh = DohOptions(f"{doh_bind or bind}:{doh_port}", doh_cert, doh_key, tuple(doh_origins) or ("*",))
        except CoreDnsError as e:
            _fail(str(e))
    elif doh_cert or doh_key or doh_local_cert or doh_origins or doh_plain_http:
        _fail("the --doh-* options need --doh-port")
    try:
        if keys is not None:
            problems = _check_signed(zones, origins, keys)
            for msg in problems[:5]:
                typer.echo(f"openflame dns serve: warning: {msg}", err=True)
            if len(problems) > 5:
                typer.echo(f"openflame dns serve: warning: ... and {len(problems) - 5} more zones", err=True)
        opts = CorefileOptions(
            zone_dir=zones,
            origins=origins,
            port=port,
            bind=bind,
            reload=reload,
            ready_port=ready_port,
            transfer_to=transfer_to,
            log_queries=log_queries,
            doh=doh,
            backend=backend,
        )
        text = render_corefile(opts)
        if print_corefile:
            typer.echo(text, nl=False)
            return
        binary = build_coredns(log=lambda m: typer.echo(m, err=True))
    except (KeyFileError, CoreDnsError, OSError) as e:
        _fail(str(e))
    if doh is not None:
        typer.echo(f"DNS over HTTPS for browsers at {doh.url}", err=True)
    what = f"{len(origins)} zones of {apex_of(origins)} on {bind}:{port}"
    # `openflame --verbose` sets OPENFLAME_VERBOSE=1 for every part (COLMAP's lines follow it too)
    verbose = verbose or log_queries or os.environ.get("OPENFLAME_VERBOSE") == "1"
    sys.exit(run_coredns(binary, text, what, verbose=verbose))


def _relay_output(stream, verbose: bool) -> None:
    """CoreDNS's output, line by line: warnings and errors always reach stderr; its [INFO] lines
    (every zone reload, the start banner) and query logs only with ``verbose``."""
    for raw in iter(stream.readline, b""):
        line = raw.decode("utf-8", "replace").rstrip("\n")
        if verbose or not line.startswith(("[INFO]", "[DEBUG]")):
            typer.echo(line, err=True)
    stream.close()


def run_coredns(binary: Path, corefile_text: str, what: str, verbose: bool = False) -> int:
    """Run CoreDNS in the foreground until it exits or this process gets SIGTERM, SIGINT or SIGHUP;
    then stop CoreDNS (SIGTERM, SIGKILL after 10 s) and remove the Corefile. CoreDNS also gets
    SIGTERM from the kernel if this process is killed outright (``PR_SET_PDEATHSIG``). Its [INFO]
    lines are shown only when ``verbose``."""
    workdir = Path(tempfile.mkdtemp(prefix="openflame-dns-"))
    corefile = workdir / "Corefile"
    write_atomic(corefile, corefile_text.encode())
    stop = {"signal": 0}

    def on_signal(signum, _frame) -> None:
        stop["signal"] = signum

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
    try:
        proc = subprocess.Popen(
            [str(binary), "-conf", str(corefile), *([] if verbose else ["-quiet"])],
            cwd=workdir,
            env=coredns_env(),
            preexec_fn=die_with_parent,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        relay = threading.Thread(target=_relay_output, args=(proc.stdout, verbose), daemon=True)
        relay.start()
        typer.echo(f"serving {what} (Corefile {corefile}, CoreDNS pid {proc.pid})", err=True)
        while proc.poll() is None and not stop["signal"]:
            try:
                proc.wait(timeout=0.2)
            except subprocess.TimeoutExpired:
                pass
        rc = stop_process(proc, 10.0)
        relay.join(timeout=2)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        shutil.rmtree(workdir, ignore_errors=True)
    if stop["signal"]:
        return 0
    return rc if rc >= 0 else 1
