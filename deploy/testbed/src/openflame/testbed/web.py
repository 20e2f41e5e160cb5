"""``openflame web``: serve the TypeScript SDK's WebXR example app (client-sdk/ts/examples/webxr)
and the AR verifier (client-sdk/ts/web/ar, ``/ar.html``) with the SDK's bundle from this machine
(no CDN), and their ``config.json``: a client configuration
given with ``--config``, or, with ``--federation``, the demo federation started here (registry,
CoreDNS with its DoH front, three nodes) and pinned for the app."""

from __future__ import annotations

import functools
import json
import shutil
import signal
import subprocess
import tempfile
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import ClassVar

import typer

REPO = Path(__file__).resolve().parents[5]
TS = REPO / "client-sdk" / "ts"


#: The AR verifier's Content-Security-Policy (the example app keeps an inline style, so only
#: ar.html gets it): scripts and styles from this origin only, fetches to any http(s) host.
AR_CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "media-src 'self' blob: mediastream:; connect-src 'self' https: http:; worker-src 'self' blob:; "
    "object-src 'none'; base-uri 'none'; frame-ancestors 'none'; form-action 'none'"
)


class _Handler(SimpleHTTPRequestHandler):
    extensions_map: ClassVar[dict[str, str]] = {
        **SimpleHTTPRequestHandler.extensions_map, ".js": "text/javascript", ".json": "application/json",
    }

    def end_headers(self) -> None:
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        if self.path.split("?", 1)[0].endswith("ar.html"):
            # The AR verifier: its own scripts and styles only (no 'unsafe-inline'); it talks to
            # DoH, registries and nodes on other hosts (docs/security.md).
            self.send_header("Content-Security-Policy", AR_CSP)
            self.send_header("Referrer-Policy", "no-referrer")
        super().end_headers()

    def log_message(self, *args) -> None:
        pass


def bundle(ts_dir: Path = TS) -> Path:
    """The SDK's browser bundle, built (npm run build) when it is missing."""
    out = ts_dir / "dist" / "openflame.min.js"
    if not out.is_file() or not (ts_dir / "dist" / "web" / "ar" / "ar.html").is_file():
        npm = shutil.which("npm")
        if npm is None or not (REPO / "node_modules").is_dir():
            raise RuntimeError(f"{out} is not built: run `npm ci && npm run build` at {REPO} (needs Node 20)")
        subprocess.run([npm, "run", "--silent", "build"], cwd=ts_dir, check=True)
    return out


def site(root: Path, config: dict, ts_dir: Path = TS) -> Path:
    """Lay out the app, the bundle, the AR verifier (ar.html, built with the bundle) and
    config.json in ``root``."""
    app = ts_dir / "examples" / "webxr"
    root.mkdir(parents=True, exist_ok=True)
    for f in app.iterdir():
        shutil.copy(f, root / f.name)
    shutil.copy(bundle(ts_dir), root / "openflame.min.js")
    for f in (ts_dir / "dist" / "web" / "ar").iterdir():
        shutil.copy(f, root / f.name)
    (root / "config.json").write_text(json.dumps(config, indent=1))
    return root


def federation_config(fed) -> dict:
    """The app's config.json for a running LocalFederation (with doh=True): the pinned registry,
    its DoH endpoint, and each node's loopback URL (the demo's node hosts resolve to 127.0.0.1
    only through the federation's own DNS, which a browser's fetch does not use)."""
    from urllib.parse import urlsplit

    from openflame.testbed.federation import APEX, dns_query

    endpoints = {}
    for sid, n in fed.nodes.items():
        url = n["spec"].endpoint_url
        host = urlsplit(url).hostname
        r = dns_query(fed.dns_port, f"{host}.", "A")
        addr = next(rr.address for rrset in r.answer for rr in rrset)
        endpoints[sid] = url.replace(f"//{host}", f"//{addr}", 1)
    return {
        "client": {
            "registries": [
                {
                    "apex": APEX,
                    "keys": fed.keyset,
                    "url": fed.registry_url,
                    "discovery_url": f"{fed.registry_url}/v1/discover",
                }
            ],
            "resolver": {"doh": [fed.doh_url]},
        },
        "endpoints": endpoints,
        "policy": {"https_only": False},  # the demo's nodes speak plain http (on loopback addresses)
    }


def web(
    port: int = typer.Option(8090, help="port to serve the app on"),
    host: str = typer.Option("127.0.0.1", help="address to listen on"),
    config: Path | None = typer.Option(None, help="client configuration (JSON, as the SDK's configFromDict reads)"),
    federation: bool = typer.Option(False, "--federation", help="start the demo federation here and pin it"),
    work_dir: Path = typer.Option(Path("out/web"), help="--federation: logs, zones and the site"),
) -> None:
    """Serve the WebXR example app and the SDK bundle (no CDN)."""
    if (config is None) == (not federation):
        typer.echo("openflame web: give --config FILE or --federation (not both)", err=True)
        raise typer.Exit(2)
    fed = None

    def _stop(*_: object) -> None:  # SIGTERM stops like Ctrl-C: the federation's processes go too
        raise KeyboardInterrupt

    try:
        if federation:
            from openflame.testbed import building as bld
            from openflame.testbed.federation import DEMO_NODE_ENV, LocalFederation, build_maps, maps_cache

            b = bld.Building(2026)
            maps = build_maps(b, maps_cache(2026), "sift", 2026)
            fed = LocalFederation(work_dir.resolve() / "federation", DEMO_NODE_ENV, doh=True).start()
            for room in b.rooms:
                fed.wait_published(fed.add_room(room, maps[room.name]), room)
            cfg = federation_config(fed)
        else:
            assert config is not None
            cfg = json.loads(config.read_text(encoding="utf-8"))
            if "client" not in cfg:
                cfg = {"client": cfg}
        root = site(Path(tempfile.mkdtemp(prefix="openflame-web-")), cfg)
        httpd = ThreadingHTTPServer((host, port), functools.partial(_Handler, directory=str(root)))
        typer.echo(f"openflame web: the WebXR example at http://{host}:{port}/ (Ctrl-C stops)")
        typer.echo(f"  the AR verifier at http://{host}:{port}/ar.html")
        if fed is not None:
            from openflame.dns.tlscert import spki_sha256_b64

            typer.echo(
                f"  DoH {fed.doh_url} has a self-signed certificate: start Chromium with "
                f"--ignore-certificate-errors-spki-list={spki_sha256_b64(fed.doh_cert)}"
            )
        # Installed here, after the imports: pycolmap's logging installs a SIGTERM handler of its own.
        signal.signal(signal.SIGTERM, _stop)
        try:
            httpd.serve_forever()
        except KeyboardInterrupt:
            pass
        finally:
            httpd.server_close()
            shutil.rmtree(root, ignore_errors=True)
    except KeyboardInterrupt:
        pass
    finally:
        if fed is not None:
            fed.stop()
