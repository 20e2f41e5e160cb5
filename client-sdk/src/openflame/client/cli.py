"""``openflame discover``: find and verify the services around a GPS fix."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import sys
from pathlib import Path

import typer

from .config import ConfigError, config_from_dict, load_config
from .policy import Policy


def _fail(msg: str, code: int = 2) -> None:
    typer.echo(f"openflame: {msg}", err=True)
    raise typer.Exit(code)


def discover(
    lat: float = typer.Option(..., help="GPS latitude, degrees"),
    lon: float = typer.Option(..., help="GPS longitude, degrees"),
    radius: float = typer.Option(30.0, help="accuracy radius, metres"),
    config: Path = typer.Option(None, help="client config JSON (registries, keys, resolver); see docs/app-guide.md"),
    apex: str = typer.Option(None, help="registry apex (instead of --config, with --keys)"),
    keys: Path = typer.Option(None, help="pinned key set JSON of the registry (with --apex)"),
    nameserver: list[str] = typer.Option([], help="DNS server IP (repeatable); default: the system's"),
    port: int = typer.Option(53, help="DNS server port"),
    registry_url: str = typer.Option(
        None, help="the registry's public base URL (with --apex): manifests are fetched only from under it"
    ),
    discovery_url: str = typer.Option(None, help="registry HTTP discovery URL (fallback)"),
    allow_tld: list[str] = typer.Option([], help="only organizations under these TLDs (repeatable)"),
    allow_http: bool = typer.Option(False, help="keep services with plain-http endpoints (a local test federation)"),
    deny_domain: list[str] = typer.Option([], help="never these domains (repeatable)"),
    state_dir: Path = typer.Option(None, help="where accepted manifest versions are kept"),
    resolve: list[str] = typer.Option(
        [], help="HOST:PORT:ADDRESS, as curl's: reach HOST:PORT at a loopback ADDRESS (local testing; repeatable)"
    ),
) -> None:
    """Discover and verify the services around a fix; prints JSON (services, and dropped ones with reasons)."""
    from openflame.common.resolve import parse_resolve

    from .discovery import Discoverer

    try:
        if config is not None:
            cfg = load_config(config)
        elif apex and keys:
            raw = {
                "registries": [
                    {"apex": apex, "keys": json.loads(keys.read_text(encoding="utf-8")), "url": registry_url,
                     "discovery_url": discovery_url}
                ],
                "resolver": {"nameservers": nameserver, "port": port},
            }
            if state_dir is not None:
                raw["state_dir"] = str(state_dir)
            cfg = config_from_dict(raw)
        else:
            _fail("give --config, or --apex with --keys")
            return
        policy = Policy(allowed_tlds=set(allow_tld) or None, denied_domains=set(deny_domain), https_only=not allow_http)
        if resolve:
            cfg = dataclasses.replace(cfg, resolve={**cfg.resolve, **parse_resolve(resolve)})
    except (ConfigError, OSError, ValueError) as e:
        _fail(str(e))
        return

    async def go() -> dict:
        async with Discoverer(cfg) as d:
            return (await d.discover(lat, lon, radius, policy)).to_json()

    try:
        out = asyncio.run(go())
    except ValueError as e:
        _fail(str(e))
        return
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
