"""``openflame dns``: build CoreDNS, create DNSSEC keys, initialise and serve a zone directory."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import typer

from openflame.protocol.files import write_atomic
from openflame.protocol.publication import PublishedSet

from .coredns import (
    CoreDnsError,
    CorefileOptions,
    DohOptions,
    build_coredns,
    cache_root,
    render_corefile,
    served_origins,
)
from .keys import KeyFileError, find_keys, generate_key
from .settings import SettingsError, load_settings
from .zones import RenderError, ZonePublisher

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
    keys: Path | None = typer.Option(None, "--keys", help="DNSSEC key directory (publishes DS records)"),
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


@dns_app.command()
def serve(
    zones: Path = typer.Option(..., "--zones", help="the registry's zone directory"),
    port: int = typer.Option(53, "--port", min=1, max=65535),
    bind: str = typer.Option("127.0.0.1", "--bind", help="address to listen on"),
    keys: Path | None = typer.Option(None, "--keys", help="DNSSEC key directory: sign answers online"),
    transfer_to: list[str] = typer.Option([], "--transfer-to", help="address allowed to AXFR (repeat; '*' = any)"),
    reload: str = typer.Option("2s", help="how often each zone file's SOA serial is checked"),
    ready_port: int | None = typer.Option(None, help="serve CoreDNS's /ready on this port"),
    log_queries: bool = typer.Option(False, "--log", help="log every query"),
    print_corefile: bool = typer.Option(False, "--print-corefile", help="print the Corefile and exit"),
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
    """Run CoreDNS on the zone directory (foreground; Ctrl-C stops it)."""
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
        opts = CorefileOptions(
            zone_dir=zones,
            origins=origins,
            port=port,
            bind=bind,
            reload=reload,
            ready_port=ready_port,
            transfer_to=transfer_to,
            keys=find_keys(keys) if keys else (),
            log_queries=log_queries,
            doh=doh,
        )
        text = render_corefile(opts)
        if print_corefile:
            typer.echo(text, nl=False)
            return
        binary = build_coredns(log=lambda m: typer.echo(m, err=True))
    except (KeyFileError, CoreDnsError) as e:
        _fail(str(e))
    workdir = Path(tempfile.mkdtemp(prefix="openflame-dns-"))
    corefile = workdir / "Corefile"
    write_atomic(corefile, text.encode())
    typer.echo(
        f"serving {len(origins)} zones of {min(origins, key=len)} on {bind}:{port} (Corefile {corefile})", err=True
    )
    if doh is not None:
        typer.echo(f"DNS over HTTPS for browsers at {doh.url}", err=True)
    proc = subprocess.Popen([str(binary), "-conf", str(corefile)], cwd=workdir)
    try:
        rc = proc.wait()
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait()
    finally:
        os.unlink(corefile)
        os.rmdir(workdir)
    sys.exit(rc if rc >= 0 else 0)
