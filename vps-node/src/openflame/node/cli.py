"""``openflame node ...``: build maps, serve them, and query a running node."""

from __future__ import annotations

import json
import mimetypes
import sys
from pathlib import Path

import typer

node_app = typer.Typer(name="node", help="VPS node: build maps and serve localization.", no_args_is_help=True)


@node_app.command("build")
def build_cmd(
    out: Path = typer.Argument(..., help="map bundle directory to write"),
    images: Path | None = typer.Option(None, help="folder of unposed images (incremental SfM)"),
    kapture: Path | None = typer.Option(None, help="posed capture in kapture 1.1 form (triangulation, metric)"),
    colmap: Path | None = typer.Option(None, help="existing COLMAP model folder (re-triangulated); needs --images"),
    conf: str = typer.Option("sift", help="named configuration: sift, sift-gem, xfeat, xfeat-800"),
    frame_id: str | None = typer.Option(None, help="map frame id (default: the bundle's folder name)"),
    work_dir: Path | None = typer.Option(None, help="intermediate files (default OUT.work); re-runs resume"),
    metric: bool | None = typer.Option(None, help="declare the map metric (default: posed yes, COLMAP/SfM no)"),
    seed: int = typer.Option(0, help="random seed of the mapper and RANSAC"),
    mask: str | None = typer.Option(None, help="drop keypoints on movable objects: centernet or yolo"),
    mask_classes: str = typer.Option(
        "person,chair,backpack,handbag,suitcase,keyboard,laptop,bicycle,umbrella", help="COCO classes to mask"
    ),
    mask_model: str | None = typer.Option(None, help="detector ONNX file (default: the plugin's)"),
    mask_min_score: float = typer.Option(0.3, help="detections below this score are ignored"),
    as_json: bool = typer.Option(False, "--json", help="print the bundle's metadata.json instead of a summary"),
) -> None:
    """Build a map bundle from photos (incremental SfM), a posed capture or a COLMAP model.

    Photos without an EXIF focal length start from 1.2 x the long side, and bundle adjustment
    estimates every focal length; the summary says how many. COLMAP's own log goes to
    OUT.work/logs, not the terminal.
    """
    from .build import build, build_from_colmap, build_from_kapture

    kw = {"frame_id": frame_id, "work_dir": work_dir, "seed": seed}
    if mask:
        mconf = {"classes": [c.strip() for c in mask_classes.split(",") if c.strip()], "min_score": mask_min_score}
        if mask_model:
            mconf["model"] = mask_model
        kw["masking"] = {"name": mask, "conf": mconf}
    try:
        if kapture:
            path = build_from_kapture(out, kapture, conf, metric=True if metric is None else metric, **kw)
        elif colmap:
            if images is None:
                raise typer.BadParameter("--colmap needs --images (the model's image folder)")
            path = build_from_colmap(out, colmap, images, conf, metric=bool(metric), **kw)
        elif images:
            path = build(out, images, conf, **kw)
        else:
            raise typer.BadParameter("give --images, --kapture or --colmap")
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        typer.echo(f"openflame node build: {e}", err=True)
        raise typer.Exit(2) from None
    text = (path / "metadata.json").read_text(encoding="utf-8")
    if as_json:
        typer.echo(text)
        return
    meta = json.loads(text)
    what = f"{meta.get('conf_name')}, {meta.get('num_images')} images"
    typer.echo(f"map {meta.get('frame_id')} written to {path} ({what})")
    for note in meta.get("notes", []):
        typer.echo(f"  {note}")


@node_app.command("calibrate")
def calibrate_cmd(
    map_: Path = typer.Argument(..., help="map bundle directory (calibrated in place)"),
    images: Path = typer.Option(..., help="the map's image folder (positives are crops of them)"),
    negatives: list[Path] = typer.Option([], help="images or folders of other places (neighbouring maps)"),
    head: bool = typer.Option(False, help="also train the place gate's projection head on the negatives"),
    seed: int = typer.Option(0),
) -> None:
    """Fit pose confidence (inlier-calibrated, render-compare) and optionally the gate's head."""
    from .calibrate import calibrate_map

    try:
        summary = calibrate_map(map_, images, list(negatives), head=head, seed=seed)
    except (ValueError, FileNotFoundError) as e:
        typer.echo(f"openflame node calibrate: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(json.dumps(summary, indent=2, default=str))


@node_app.command("serve")
def serve_cmd(
    map_: Path | None = typer.Option(None, "--map", help="map bundle directory"),
    config: Path | None = typer.Option(None, help="settings file (.toml or .json); env OPENFLAME_NODE_* also apply"),
    host: str | None = typer.Option(None, help="address to listen on (default 127.0.0.1)"),
    port: int | None = typer.Option(None, help="port to listen on (default 8080)"),
) -> None:
    """Serve a map: POST /v1/localize, /health, /metrics, OpenAPI at /openapi.json (/docs with api_docs).

    With registration configured the node registers with its registry, renews its lease and
    deregisters on SIGTERM. Every setting: docs/node-guide.md#settings.
    """
    import uvicorn

    from openflame.cli.main import server_log_level

    from .config import load_settings
    from .server import create_app

    try:
        settings = load_settings(config, {"map": map_, "host": host, "port": port})
        app = create_app(settings)
    except (ValueError, OSError) as e:
        typer.echo(f"openflame node serve: {e}", err=True)
        raise typer.Exit(2) from None
    m = app.state.localizer.bundle.meta
    where = f"http://{settings.host}:{settings.port}"
    typer.echo(f"openflame node serve: map {m.frame_id} ({m.num_images} images) on {where}", err=True)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=server_log_level())


def parse_intrinsics(text: str, width: int, height: int) -> dict:
    """JSON ``{model, width, height, params}``, or ``MODEL:p1,p2,...`` (size from the image)."""
    text = text.strip()
    if text.startswith("{"):
        return json.loads(text)
    model, _, params = text.partition(":")
    return {"model": model, "width": width, "height": height, "params": [float(p) for p in params.split(",") if p]}


@node_app.command("localize")
def localize_cmd(
    image: Path = typer.Argument(..., exists=True, dir_okay=False),
    url: str = typer.Option(..., help="node base URL, e.g. http://127.0.0.1:8080"),
    intrinsics: str | None = typer.Option(None, help="JSON, or MODEL:params (default: a SIMPLE_RADIAL guess)"),
    camera_axes: str = typer.Option("opencv", help="axes of the answer's camera frame: opencv or opengl"),
    timeout: float = typer.Option(60.0, help="seconds to wait for the answer"),
    resolve: list[str] = typer.Option(
        [], help="HOST:PORT:ADDRESS, as curl's: reach HOST:PORT at a loopback ADDRESS (local testing; repeatable)"
    ),
    token: str | None = typer.Option(None, envvar="OPENFLAME_TOKEN", help="bearer token for a token-mode node"),
) -> None:
    """Send one photo to a node and print its answer (JSON). Exit 1 when the node refuses it.

    The photo's EXIF focal length is sent as its intrinsics; without EXIF and without
    --intrinsics the node estimates the focal length.
    """
    import httpx
    from PIL import Image

    from openflame.client.resolve import ResolveError, client, parse_resolve

    try:
        overrides = parse_resolve(resolve)
    except ResolveError as e:
        typer.echo(f"openflame node localize: {e}", err=True)
        raise typer.Exit(2) from None

    from .images import exif_focal_px

    with Image.open(image) as im:
        w, h = im.size
    req: dict = {"camera_axes": camera_axes}
    if intrinsics:
        req["intrinsics"] = parse_intrinsics(intrinsics, w, h)
    elif (f := exif_focal_px(image)) is not None:
        req["intrinsics"] = {"model": "SIMPLE_RADIAL", "width": w, "height": h, "params": [f, w / 2, h / 2, 0.0]}
        typer.echo(f"focal length {f:.0f} px from the photo's EXIF", err=True)
    else:
        typer.echo("no EXIF focal length and no --intrinsics: the node estimates the focal length", err=True)
    mime = mimetypes.guess_type(image.name)[0] or "application/octet-stream"
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    try:
        with client(overrides, timeout=timeout) as http:
            r = http.post(
                url.rstrip("/") + "/v1/localize",
                files={"image": (image.name, image.read_bytes(), mime), "request": (None, json.dumps(req))},
                headers=headers,
            )
    except httpx.HTTPError as e:
        typer.echo(f"openflame node localize: {e}", err=True)
        raise typer.Exit(2) from None
    try:
        typer.echo(json.dumps(r.json(), indent=2))
    except ValueError:  # not JSON: not a node (a proxy's error page, another server)
        typer.echo(f"openflame node localize: HTTP {r.status_code}, not a JSON answer: {r.text[:200]}", err=True)
        raise typer.Exit(1) from None
    if r.status_code >= 400:
        sys.exit(1)
