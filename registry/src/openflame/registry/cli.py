"""``openflame registry ...``: init, serve, organizations, tokens and keys (operator commands).

These act on the registry's database and key directory directly, so run them where the
registry runs (they take the same --config file and OPENFLAME_REGISTRY_* variables).
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from .settings import RegistrySettings

app = typer.Typer(help="The registry (control plane): init, serve, organizations, tokens, keys.", no_args_is_help=True)
org_app = typer.Typer(help="Organizations.", no_args_is_help=True)
token_app = typer.Typer(help="API tokens.", no_args_is_help=True)
keys_app = typer.Typer(help="The registry's signing keys.", no_args_is_help=True)
app.add_typer(org_app, name="org")
app.add_typer(token_app, name="token")
app.add_typer(keys_app, name="keys")

ConfigOpt = typer.Option(None, "--config", "-c", help=r"settings file: TOML with a \[registry] table, or JSON")
DataOpt = typer.Option(None, "--data-dir", help="data directory (keys, SQLite file, snapshots)")
DbOpt = typer.Option(None, "--database-url", help="SQLAlchemy URL (default: SQLite in the data directory)")


def _settings(config: Path | None, data_dir: Path | None, database_url: str | None, **kw) -> RegistrySettings:
    try:
        return RegistrySettings.load(config, data_dir=data_dir, database_url=database_url, **kw)
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e


def _store(s: RegistrySettings):
    from .db import migrate
    from .store import RegistryStore

    store = RegistryStore(s)
    migrate(store.engine)
    return store


def _fail(e: Exception) -> None:
    typer.echo(f"error: {getattr(e, 'message', e)}", err=True)
    raise typer.Exit(1)


@app.command()
def init(
    config: Path | None = ConfigOpt,
    data_dir: Path | None = DataOpt,
    database_url: str | None = DbOpt,
    apex: str | None = typer.Option(None, help="DNS apex"),
    admin_token: bool = typer.Option(True, help="create an operator token and print it once"),
) -> None:
    """Create the database schema (migrations), the first signing key, and an operator token."""
    s = _settings(config, data_dir, database_url, apex=apex)
    from .publication import load_publisher

    try:
        load_publisher(s)  # the publisher and its options are checked now, not first at serve
        store = _store(s)
    except (ValueError, OSError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    keyid = store.keys.init()
    out = {"data_dir": str(s.data_dir), "database": s.db_url.split("@")[-1], "apex": s.apex, "signing_key": keyid}
    if admin_token:
        out["admin_token"], _ = store.create_token(None, {"admin"}, "created by init")
    typer.echo(json.dumps(out, indent=2))


@app.command()
def serve(
    config: Path | None = ConfigOpt,
    data_dir: Path | None = DataOpt,
    database_url: str | None = DbOpt,
    host: str | None = typer.Option(None),
    port: int | None = typer.Option(None),
    log_level: str | None = typer.Option(None, help="uvicorn's log level (default: warning; info with --verbose)"),
) -> None:
    """Serve the HTTP API (OpenAPI docs at /docs) and run publication."""
    import uvicorn

    from openflame.cli.main import server_log_level

    from .api import create_app

    s = _settings(config, data_dir, database_url, host=host, port=port)
    try:
        app_ = create_app(s, _store(s))
    except (ValueError, OSError) as e:  # a publisher's options, an unreachable database: one line, no traceback
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"openflame registry: serving {s.apex} on http://{s.host}:{s.port} (API docs at /docs)", err=True)
    uvicorn.run(app_, host=s.host, port=s.port, log_level=log_level or server_log_level())


@org_app.command("create")
def org_create(
    slug: str,
    name: str,
    config: Path | None = ConfigOpt,
    data_dir: Path | None = DataOpt,
    database_url: str | None = DbOpt,
    token_out: Path | None = typer.Option(
        None, help="write the token to this file (mode 0600) instead of printing it; hand it to the organization"
    ),
) -> None:
    """Create an organization and print a read/write token for it (shown once)."""
    from openflame.common.files import write_atomic

    from .store import RegistryError

    store = _store(_settings(config, data_dir, database_url))
    try:
        org = store.create_org(slug, name)
        token, token_id = store.create_token(org.id, {"read", "write"}, "created with the organization")
    except RegistryError as e:
        _fail(e)
    out = {"slug": org.slug, "name": org.name, "token": token, "token_id": token_id}
    if token_out is not None:
        write_atomic(token_out, (token + "\n").encode(), mode=0o600)
        out["token"] = f"written to {token_out}"
    typer.echo(json.dumps(out, indent=2))


@org_app.command("list")
def org_list(
    config: Path | None = ConfigOpt, data_dir: Path | None = DataOpt, database_url: str | None = DbOpt
) -> None:
    store = _store(_settings(config, data_dir, database_url))
    typer.echo(json.dumps([{"slug": o.slug, "name": o.name} for o in store.list_orgs()], indent=2))


@token_app.command("create")
def token_create(
    org: str = typer.Argument(..., help="organization slug, or '-' for an operator token"),
    scopes: str = typer.Option("read,write", help="comma-separated: read, write (admin for '-')"),
    label: str = typer.Option(""),
    config: Path | None = ConfigOpt,
    data_dir: Path | None = DataOpt,
    database_url: str | None = DbOpt,
) -> None:
    from .store import RegistryError

    store = _store(_settings(config, data_dir, database_url))
    try:
        org_id = None if org == "-" else store.org_by_slug(org).id
        token, token_id = store.create_token(org_id, {x.strip() for x in scopes.split(",") if x.strip()}, label)
    except RegistryError as e:
        _fail(e)
    typer.echo(json.dumps({"token": token, "token_id": token_id}, indent=2))


@token_app.command("revoke")
def token_revoke(
    token_id: str, config: Path | None = ConfigOpt, data_dir: Path | None = DataOpt, database_url: str | None = DbOpt
) -> None:
    from .store import RegistryError

    store = _store(_settings(config, data_dir, database_url))
    try:
        store.revoke_token(token_id, None)
    except RegistryError as e:
        _fail(e)
    typer.echo(f"revoked {token_id}")


@token_app.command("list")
def token_list(
    org: str = typer.Argument(..., help="organization slug"),
    config: Path | None = ConfigOpt,
    data_dir: Path | None = DataOpt,
    database_url: str | None = DbOpt,
) -> None:
    store = _store(_settings(config, data_dir, database_url))
    rows = store.list_tokens(store.org_by_slug(org).id)
    typer.echo(
        json.dumps(
            [
                {
                    "token_id": t.token_id,
                    "scopes": t.scopes.split(),
                    "label": t.label,
                    "revoked": t.revoked_at is not None,
                }
                for t in rows
            ],
            indent=2,
        )
    )


@keys_app.command("show")
def keys_show(config: Path | None = ConfigOpt, data_dir: Path | None = DataOpt) -> None:
    """Print the public key set clients pin."""
    from .keystore import KeyStore

    s = _settings(config, data_dir, None)
    typer.echo(json.dumps(KeyStore(s.key_dir).keyset().to_dict(), indent=2))


@keys_app.command("rotate")
def keys_rotate(
    config: Path | None = ConfigOpt,
    data_dir: Path | None = DataOpt,
    database_url: str | None = DbOpt,
    overlap: int | None = typer.Option(None, help="seconds the old key stays trusted"),
) -> None:
    """Make a new signing key current and re-sign every manifest with it."""
    s = _settings(config, data_dir, database_url)
    store = _store(s)
    old, new = store.keys.rotate(s.key_overlap_seconds if overlap is None else overlap)
    n = store.refresh_manifests(all_services=True)
    typer.echo(json.dumps({"old": old, "new": new, "resigned_manifests": n}, indent=2))
    typer.echo("note: a running registry picks the new key up on restart", err=True)
