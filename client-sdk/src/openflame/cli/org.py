"""``openflame org ...``: an organization's side of a registry, as commands.

Log in once with a token the operator gave you; the registry's URL and the token are kept in
``~/.config/openflame/org.json`` (mode 0600; ``$OPENFLAME_ORG_CONFIG`` moves it;
``$OPENFLAME_ORG_REGISTRY`` and ``$OPENFLAME_ORG_TOKEN`` override it). Then prove a domain,
enroll your node's key and register services. Every command prints what happened in words,
or the registry's answer as JSON with ``--json``; a refusal prints the registry's error code and
message and exits 1. Walk-through: docs/registry.md, "From zero to a discovered node".
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import dns.flags
import dns.message
import dns.rcode
import dns.rdatatype
import dns.rrset
import httpx
import typer
from pydantic import ValidationError

from openflame.common.files import write_atomic
from openflame.protocol.api import DomainOut, ErrorOut, NodeKeyOut, ServiceOut
from openflame.protocol.keys import KeyFormatError, PublicKey, SigningKey
from openflame.protocol.levels import LEVEL_FORM, LevelSpecError, building_from, levels_from, merge_into_coverage
from openflame.protocol.registration import ServiceSpec

org_app = typer.Typer(
    name="org",
    help="An organization's side of a registry: log in, prove domains, enroll node keys, register services.",
    no_args_is_help=True,
)
domain_app = typer.Typer(help="Domain proofs (dns-01 or http-01).", no_args_is_help=True)
key_app = typer.Typer(help="Node keys: the keys your nodes sign their registrations with.", no_args_is_help=True)
service_app = typer.Typer(help="Services: register (create or update), list, show, deregister.", no_args_is_help=True)
org_app.add_typer(domain_app, name="domain")
org_app.add_typer(key_app, name="node-key")
org_app.add_typer(service_app, name="service")

JsonOpt = typer.Option(False, "--json", help="print the registry's answer as JSON")


def config_path() -> Path:
    if os.environ.get("OPENFLAME_ORG_CONFIG"):
        return Path(os.environ["OPENFLAME_ORG_CONFIG"])
    base = Path(os.environ.get("XDG_CONFIG_HOME", Path.home() / ".config"))
    return base / "openflame" / "org.json"


def _fail(msg: str, code: int = 1) -> None:
    typer.echo(f"openflame org: {msg}", err=True)
    raise typer.Exit(code)


def _login_state() -> tuple[str, str]:
    url, token = os.environ.get("OPENFLAME_ORG_REGISTRY"), os.environ.get("OPENFLAME_ORG_TOKEN")
    path = config_path()
    if (url is None or token is None) and path.exists():
        try:
            saved = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            _fail(f"cannot read {path}: {e}")
        url, token = url or saved.get("registry"), token or saved.get("token")
    if not url or not token:
        _fail("not logged in: run `openflame org login REGISTRY_URL --token TOKEN` first", 2)
    return str(url).rstrip("/"), str(token)


def _call(method: str, path: str, **kw: Any) -> Any:
    url, token = _login_state()
    try:
        r = httpx.request(method, url + path, headers={"Authorization": f"Bearer {token}"}, timeout=30.0, **kw)
    except httpx.HTTPError as e:
        _fail(f"the registry at {url} did not answer: {type(e).__name__}: {e}")
    if r.status_code == 204:
        return None
    if r.status_code >= 400:
        try:
            err = ErrorOut.model_validate_json(r.content)
            hint = "; log in again with a valid token" if r.status_code == 401 else ""
            _fail(f"{err.error}: {err.message}{hint} (HTTP {r.status_code})")
        except ValidationError:
            _fail(f"HTTP {r.status_code}: {r.text[:300]}")
    try:
        return r.json()
    except ValueError:
        _fail(f"the registry answered something that is not JSON (HTTP {r.status_code})")


def _show(data: Any, as_json: bool, lines: list[str]) -> None:
    if as_json:
        typer.echo(json.dumps(data, indent=2))
    else:
        for line in lines:
            typer.echo(line)


# ----------------------------------------------------------------------------- login


@org_app.command("login")
def login(
    registry: str = typer.Argument(..., help="the registry's base URL, e.g. https://registry.example.org"),
    token: str | None = typer.Option(
        None, envvar="OPENFLAME_ORG_TOKEN", help="an organization token from the operator (asked for when not given)"
    ),
    token_file: Path | None = typer.Option(None, help="read the token from this file instead"),
) -> None:
    """Check the token against the registry and keep both for the other commands."""
    url = registry.rstrip("/")
    if token_file is not None:
        try:
            token = token_file.read_text(encoding="utf-8").strip()
        except OSError as e:
            _fail(f"cannot read {token_file}: {e}", 2)
    if not token:
        token = typer.prompt("token", hide_input=True)
    try:
        r = httpx.get(url + "/v1/org/domains", headers={"Authorization": f"Bearer {token}"}, timeout=30.0)
    except httpx.HTTPError as e:
        _fail(f"the registry at {url} did not answer: {type(e).__name__}: {e}")
    if r.status_code != 200:
        try:
            err = ErrorOut.model_validate_json(r.content)
            _fail(f"the registry refused the token: {err.error}: {err.message}")
        except ValidationError:
            _fail(f"the registry refused the token (HTTP {r.status_code})")
    path = config_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps({"registry": url, "token": token}).encode(), mode=0o600)
    typer.echo(f"logged in to {url}; saved in {path} (mode 0600)")


# ----------------------------------------------------------------------------- domains


def _domain_lines(d: DomainOut) -> list[str]:
    out = [f"{d.name}: {d.status} ({d.method}, proves the {d.covers})"]
    if d.status == "lapsing" and d.lapses_at:
        out.append(f"  a recheck failed: the proof lapses at {d.lapses_at:.0f} unless the challenge is answered again")
    if d.status != "verified":
        if d.method == "dns-01":
            out.append(f'  publish:  {d.challenge["name"]}.  TXT  "{d.challenge["value"]}"')
        else:
            out.append(f"  serve:    {d.challenge['url']}")
            out.append(f"  body:     {d.challenge['body']}  (exactly that, HTTP 200, no redirect)")
        out.append(f"  then:     openflame org domain verify {d.name}")
    return out


@domain_app.command("add")
def domain_add(
    domain: str,
    method: str = typer.Option("dns-01", help="dns-01 (proves the domain and its subdomains) or http-01 (the host)"),
    as_json: bool = JsonOpt,
) -> None:
    """Start a proof of control of DOMAIN; prints what to publish."""
    d = DomainOut.model_validate(_call("POST", "/v1/org/domains", json={"name": domain, "method": method}))
    _show(d.model_dump(), as_json, _domain_lines(d))


@domain_app.command("verify")
def domain_verify(domain: str, as_json: bool = JsonOpt) -> None:
    """Ask the registry to check the challenge now."""
    d = DomainOut.model_validate(_call("POST", f"/v1/org/domains/{domain}/verify"))
    _show(d.model_dump(), as_json, _domain_lines(d))


@domain_app.command("status")
def domain_status(domain: str | None = typer.Argument(None), as_json: bool = JsonOpt) -> None:
    """Your domains and their proofs (one, or all)."""
    rows = [DomainOut.model_validate(x) for x in _call("GET", "/v1/org/domains")]
    if domain:
        rows = [d for d in rows if d.name == domain.rstrip(".").lower()]
        if not rows:
            _fail(f"no domain {domain!r}: add it with `openflame org domain add {domain}`")
    _show([d.model_dump() for d in rows], as_json, [line for d in rows for line in _domain_lines(d)] or ["no domains"])


@domain_app.command("serve-challenge")
def domain_serve_challenge(
    domain: str,
    dns_port: int | None = typer.Option(None, help="answer the dns-01 TXT on this UDP port"),
    http_port: int | None = typer.Option(None, help="serve the http-01 file on this TCP port"),
    bind: str = typer.Option("127.0.0.1", help="address to listen on"),
) -> None:
    """Serve your pending challenge yourself, for trying a registry on one machine (point the
    registry's challenge_resolvers or challenge_http_overrides here). Runs until interrupted."""
    if dns_port is None and http_port is None:
        _fail("give --dns-port, --http-port or both", 2)
    rows = [DomainOut.model_validate(x) for x in _call("GET", "/v1/org/domains")]
    d = next((x for x in rows if x.name == domain.rstrip(".").lower()), None)
    if d is None:
        _fail(f"no domain {domain!r}: add it first")
    stop = threading.Event()
    servers = []
    if dns_port is not None:
        if d.method != "dns-01":
            _fail(f"{d.name} is proved by {d.method}, not dns-01")
        servers.append(_serve_txt(bind, dns_port, d.challenge["name"], d.challenge["value"], stop))
        typer.echo(f"dns-01: {d.challenge['name']} TXT on udp://{bind}:{dns_port}")
    if http_port is not None:
        if d.method != "http-01":
            _fail(f"{d.name} is proved by {d.method}, not http-01")
        servers.append(_serve_http(bind, http_port, d.challenge["body"]))
        typer.echo(f"http-01: http://{bind}:{http_port}/.well-known/openflame-challenge/{d.challenge['body']}")
    sys.stdout.flush()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        stop.wait()
    except KeyboardInterrupt:
        pass
    for s in servers:
        s.shutdown() if isinstance(s, ThreadingHTTPServer) else s.close()


def _serve_txt(bind: str, port: int, name: str, value: str, stop: threading.Event) -> socket.socket:
    sock = socket.socket(socket.AF_INET6 if ":" in bind else socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((bind, port))
    sock.settimeout(0.2)
    want = name.rstrip(".").lower() + "."

    def run() -> None:
        while not stop.is_set():
            try:
                data, peer = sock.recvfrom(4096)
                q = dns.message.from_wire(data)
            except TimeoutError:
                continue
            except Exception:  # not DNS, or the socket closed
                if stop.is_set():
                    return
                continue
            r = dns.message.make_response(q)
            r.flags |= dns.flags.AA
            qn = q.question[0]
            if qn.name.to_text().lower() == want and qn.rdtype == dns.rdatatype.TXT:
                r.answer.append(dns.rrset.from_text(want, 60, "IN", "TXT", f'"{value}"'))
            elif qn.name.to_text().lower() != want:
                r.set_rcode(dns.rcode.NXDOMAIN)
            sock.sendto(r.to_wire(), peer)

    threading.Thread(target=run, daemon=True).start()
    return sock


def _serve_http(bind: str, port: int, token: str) -> ThreadingHTTPServer:
    class H(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            ok = self.path == f"/.well-known/openflame-challenge/{token}"
            body = token.encode() if ok else b"not found"
            self.send_response(200 if ok else 404)
            self.send_header("Content-Type", "text/plain")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *a: object) -> None:
            pass

    srv = ThreadingHTTPServer((bind, port), H)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv


# ----------------------------------------------------------------------------- node keys


def _public_hex(source: str) -> str:
    """A node's public key from what a person has at hand: a PEM private key file, the key set
    JSON `openflame manifest keygen` prints (or a file holding it), or 64 hex characters."""
    p = Path(source)
    text = p.read_text(encoding="utf-8") if p.exists() else source
    try:
        if "BEGIN PRIVATE KEY" in text:
            return SigningKey.load(p).public_key.public_hex
        if text.lstrip().startswith("{"):
            doc = json.loads(text)
            keys = doc.get("keys", [doc]) if isinstance(doc, dict) else []
            return PublicKey(keys[0]["keyval"]["public"]).public_hex
        return PublicKey(text.strip()).public_hex
    except (KeyFormatError, KeyError, IndexError, TypeError, ValueError, OSError) as e:
        _fail(f"{source}: not a node key (a PEM file, keygen's JSON, or 64 hex characters): {e}", 2)
    raise AssertionError  # unreachable


@key_app.command("enroll")
def key_enroll(
    key: str = typer.Argument(..., help="the node's PEM key file, keygen's JSON, or the 64-hex public key"),
    label: str = typer.Option("", help="a name for it"),
    as_json: bool = JsonOpt,
) -> None:
    """Enroll a node key: registrations it signs are accepted for your organization."""
    k = NodeKeyOut.model_validate(
        _call("POST", "/v1/org/node-keys", json={"public_hex": _public_hex(key), "label": label})
    )
    _show(k.model_dump(), as_json, [f"enrolled node key {k.keyid} ({k.label or 'no label'})"])


@key_app.command("list")
def key_list(as_json: bool = JsonOpt) -> None:
    """Your node keys."""
    rows = [NodeKeyOut.model_validate(x) for x in _call("GET", "/v1/org/node-keys")]
    lines = [f"{k.keyid}  {'revoked' if k.revoked else 'active '}  {k.label}" for k in rows] or ["no node keys"]
    _show([k.model_dump() for k in rows], as_json, lines)


@key_app.command("revoke")
def key_revoke(keyid: str) -> None:
    """Revoke a node key; the services bound to it leave DNS until a new key is bound."""
    _call("DELETE", f"/v1/org/node-keys/{keyid}")
    typer.echo(f"revoked node key {keyid}")


# ----------------------------------------------------------------------------- services


def _service_lines(s: ServiceOut) -> list[str]:
    state = "live" if s.live else "not live (lease lapsed, or unsigned)"
    lines = [
        f"{s.service_id}: {state}, manifest v{s.version}, {s.cells} cells at precision {s.precision}",
        f"  endpoint {s.host}:{s.port}, manifest {s.manifest_url}",
    ]
    cov = s.spec.get("coverage") if isinstance(s.spec, dict) else None
    b = cov.get("building") if isinstance(cov, dict) else None
    if isinstance(b, dict):
        lines.append(f"  building {b.get('id')}" + (f" ({b['name']})" if b.get("name") else "")
                     + (f", OSM {b['osm']}" if b.get("osm") else ""))  # fmt: skip
        for lv in cov.get("levels") or []:
            a = lv.get("altitude") or {}
            lines.append(f"  level {lv.get('name')} (ordinal {lv.get('ordinal')}): "
                         f"{a.get('min_m')} to {a.get('max_m')} m, {a.get('datum')}")  # fmt: skip
    return lines


@service_app.command("register")
def service_register(
    spec: Path = typer.Argument(..., help="the service spec as JSON (docs/protocol.md §14)"),
    node_key: str | None = typer.Option(None, help="the enrolled node key to bind (its key id)"),
    building: str | None = typer.Option(
        None, "--building", help="the building the coverage lies in: a stable id you choose (A-Z a-z 0-9 . _ : -, "
        "at most 64); replaces the spec's coverage.building",
    ),
    building_name: str | None = typer.Option(None, "--building-name", help="the building's name people read"),
    osm: str | None = typer.Option(None, "--osm", help="the building's OpenStreetMap element, e.g. way/123"),
    level: list[str] | None = typer.Option(
        None, "--level", help=f"a level the service covers, {LEVEL_FORM} (repeat it for each; e.g. "
        "'Ground:0:280:283.5', DATUM wgs84-ellipsoid unless given); replaces the spec's coverage.levels",
    ),
    as_json: bool = JsonOpt,
) -> None:
    """Create or update a service from a spec file (the node usually registers itself).

    The building and levels come from the spec's coverage, or from --building and --level
    (docs/registry.md "Buildings and levels"); the registry refuses levels that overlap in altitude
    with another of your services in the same building, and names it.
    """
    try:
        raw = json.loads(spec.read_bytes())
    except OSError as e:
        _fail(f"cannot read {spec}: {e}", 2)
    except ValueError as e:
        _fail(f"{spec}: not JSON: {e}", 2)
    if (building_name or osm) and not building:
        _fail("--building-name and --osm need --building ID", 2)
    if building or level:
        if not isinstance(raw, dict) or not isinstance(raw.get("coverage"), dict):
            _fail(f"{spec}: has no coverage object to put the building and levels in", 2)
        try:
            b = building_from(building, building_name, osm) if building else None
            raw["coverage"] = merge_into_coverage(raw["coverage"], b, levels_from(level) if level else None)
        except LevelSpecError as e:
            _fail(str(e), 2)
    try:
        body = ServiceSpec.model_validate(raw)
    except ValidationError as e:
        err = e.errors()[0]
        _fail(f"{spec}: {'.'.join(map(str, err['loc']))}: {err['msg']}", 2)
    params = {"node_keyid": node_key} if node_key else {}
    s = ServiceOut.model_validate(
        _call("PUT", f"/v1/org/services/{body.service_id}", json=body.model_dump(mode="json"), params=params)
    )
    _show(s.model_dump(), as_json, _service_lines(s))


@service_app.command("list")
def service_list(as_json: bool = JsonOpt) -> None:
    """Your services."""
    rows = [ServiceOut.model_validate(x) for x in _call("GET", "/v1/org/services")]
    lines = [line for s in rows for line in _service_lines(s)] or ["no services"]
    _show([s.model_dump() for s in rows], as_json, lines)


@service_app.command("show")
def service_show(service_id: str, as_json: bool = JsonOpt) -> None:
    """One service's status."""
    s = ServiceOut.model_validate(_call("GET", f"/v1/org/services/{service_id}"))
    _show(s.model_dump(), as_json, _service_lines(s))


@service_app.command("deregister")
def service_deregister(service_id: str) -> None:
    """Stop publishing a service (it leaves DNS at the next publication)."""
    _call("DELETE", f"/v1/org/services/{service_id}")
    typer.echo(f"deregistered {service_id}")
