"""``openflame geo ...`` and ``openflame manifest ...``: the protocol from the command line."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from openflame.protocol import coverage, covering, dnssd, geocell
from openflame.protocol.canonical import CanonicalJSONError, strict_loads
from openflame.protocol.keys import KeyFormatError, KeySet, SigningKey
from openflame.protocol.manifest import ServiceManifest, manifest_json_schema
from openflame.protocol.signing import ManifestRejected, ManifestVerifier, sign_manifest

geo_app = typer.Typer(help="Geohash cells, coverings and DNS names.", no_args_is_help=True)
manifest_app = typer.Typer(help="Sign, verify and describe service manifests.", no_args_is_help=True)


def _fail(message: str, code: int = 2) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def _names(cells: tuple[str, ...] | list[str], apex: str, browse: bool) -> list[str]:
    if browse:
        return [dnssd.browse_name(c, apex) for c in cells]
    return [geocell.cell_to_name(c, apex) for c in cells]


@geo_app.command("cells")
def geo_cells(
    lat: float = typer.Option(..., help="latitude of the fix, degrees"),
    lon: float = typer.Option(..., help="longitude of the fix, degrees"),
    radius: float = typer.Option(..., help="accuracy radius of the fix, metres"),
    apex: str = typer.Option("vps.example.org", help="the registry's DNS apex"),
    precision: int = typer.Option(covering.DEFAULT_PRECISION, help="the registry's publication precision"),
    max_cells: int = typer.Option(covering.DEFAULT_MAX_QUERY_CELLS, help="most cells at the precision"),
    browse: bool = typer.Option(False, help="print the _openflame._tcp browse names"),
) -> None:
    """Print the DNS names a client queries for a fix (cells at the precision + ancestors)."""
    try:
        plan = covering.query_cells(lat, lon, radius, precision, max_cells)
        typer.echo(json.dumps(_names(plan.all_cells, apex, browse), indent=2))
    except (ValueError, covering.QueryTooLarge) as e:
        _fail(str(e))


@geo_app.command("cover")
def geo_cover(
    file: Path = typer.Argument(..., help="GeoJSON Polygon, MultiPolygon, Feature or FeatureCollection"),
    apex: str = typer.Option("vps.example.org", help="the registry's DNS apex"),
    precision: int = typer.Option(covering.DEFAULT_PRECISION, help="the registry's publication precision"),
    max_cells: int = typer.Option(covering.DEFAULT_MAX_PUBLISH_CELLS, help="cell cap before coarsening"),
    browse: bool = typer.Option(False, help="print the _openflame._tcp browse names"),
) -> None:
    """Print the DNS names of the cells a coverage is published at."""
    try:
        geom = coverage.parse_coverage(strict_loads(file.read_bytes()))
        cov = covering.cover_polygon(geom, precision, max_cells)
    except OSError as e:
        _fail(f"cannot read {file}: {e.strerror}")
    except (CanonicalJSONError, coverage.CoverageError, covering.CoveringError, ValueError) as e:
        _fail(str(e))
    if cov.precision != precision:
        typer.echo(f"note: coarsened to precision {cov.precision} to stay within {max_cells} cells", err=True)
    typer.echo(json.dumps(_names(cov.cells, apex, browse), indent=2))


@manifest_app.command("verify")
def manifest_verify(
    file: Path = typer.Argument(..., help="the manifest document (signed envelope)"),
    keys: Path = typer.Option(..., help="the registry's key set (JSON)"),
    sha256: str | None = typer.Option(None, help="the digest DNS published (TXT sha256)"),
    registry: str | None = typer.Option(None, help="the registry apex the manifest must name"),
) -> None:
    """Verify a manifest; exit 0 and print its summary when valid, else exit 1 with the reason."""
    try:
        keyset = KeySet.from_dict(strict_loads(keys.read_bytes()))
        document = file.read_bytes()
    except OSError as e:
        _fail(f"cannot read {e.filename}: {e.strerror}")
    except (CanonicalJSONError, KeyFormatError, ValueError) as e:
        _fail(f"bad key set: {e}")
    try:
        ok = ManifestVerifier(keyset, registry=registry).verify(document, expected_sha256=sha256)
    except ManifestRejected as e:
        typer.echo(f"rejected: {e}", err=True)
        raise typer.Exit(1) from e
    m = ok.manifest
    typer.echo(
        json.dumps(
            {
                "valid": True,
                "service_id": m.service_id,
                "version": m.version,
                "expires": m.expires,
                "endpoint": m.endpoint.url,
                "sha256": ok.digest,
                "signed_by": ok.keyids,
            },
            indent=2,
        )
    )


@manifest_app.command("sign")
def manifest_sign(
    file: Path = typer.Argument(..., help="the manifest body (the 'signed' object) as JSON"),
    key: list[Path] = typer.Option(..., help="PEM private key file; repeat for several"),
    out: Path | None = typer.Option(None, help="write here instead of standard output"),
) -> None:
    """Validate a manifest body and write the signed canonical envelope."""
    try:
        body = ServiceManifest.from_dict(strict_loads(file.read_bytes()))
        signers = [SigningKey.load(k) for k in key]
    except OSError as e:
        _fail(f"cannot read {e.filename}: {e.strerror}")
    except Exception as e:  # pydantic and key errors: show what was wrong
        _fail(str(e))
    doc = sign_manifest(body, signers)
    if out:
        out.write_bytes(doc)
    else:
        sys.stdout.buffer.write(doc + b"\n")


@manifest_app.command("keygen")
def manifest_keygen(out: Path = typer.Argument(..., help="where to write the new PEM private key")) -> None:
    """Create an Ed25519 key (mode 0600) and print its public key set JSON."""
    if out.exists():
        _fail(f"{out} exists; refusing to overwrite a key")
    k = SigningKey.generate()
    k.save(out)
    ks = KeySet()
    ks.add(k.public_key)
    typer.echo(json.dumps(ks.to_dict(), indent=2))


@manifest_app.command("schema")
def manifest_schema() -> None:
    """Print the JSON Schema of the manifest envelope."""
    typer.echo(json.dumps(manifest_json_schema(), indent=2, sort_keys=True))
