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
    capture: Path | None = typer.Option(
        None, help="posed capture of a phone app: Polycam, Stray Scanner, Record3D, nerfstudio, kapture (folder or zip)"
    ),
    capture_format: str | None = typer.Option(
        None, help="force the capture's format: polycam, stray, record3d, nerfstudio, kapture"
    ),
    video: Path | None = typer.Option(None, help="a plain video: frames chosen by sharpness and overlap, then SfM"),
    max_frames: int = typer.Option(400, help="--capture/--video: at most this many frames go into the map"),
    up: str | None = typer.Option(None, help="--capture: the world's up axis X,Y,Z (default: the app's gravity axis)"),
    refine: bool = typer.Option(
        False, help="--capture: bundle adjustment with the capture's positions as priors (kept if it helps)"
    ),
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
    """Build a map bundle from photos (incremental SfM), a posed capture, a video or a COLMAP model.

    --capture reads the exports of Polycam, Stray Scanner, Record3D (.r3d or folder), nerfstudio
    (transforms.json) and kapture, detected from their files: poses kept, metric, and `up` from
    the app's gravity axis (docs/node-guide.md, "Captures from phone apps").

    Photos without an EXIF focal length start from 1.2 x the long side, and bundle adjustment
    estimates every focal length; the summary says how many. COLMAP's own log goes to
    OUT.work/logs, not the terminal.
    """
    from .build import build, build_from_capture, build_from_colmap, build_from_kapture, build_from_video

    kw = {"frame_id": frame_id, "work_dir": work_dir, "seed": seed}
    if mask:
        mconf = {"classes": [c.strip() for c in mask_classes.split(",") if c.strip()], "min_score": mask_min_score}
        if mask_model:
            mconf["model"] = mask_model
        kw["masking"] = {"name": mask, "conf": mconf}
    try:
        if sum(x is not None for x in (images, kapture, capture, video)) > 1 and not (colmap and images):
            raise typer.BadParameter("give one of --images, --kapture, --capture, --video")
        if capture:
            up_axis = None
            if up:
                try:
                    up_axis = tuple(float(v) for v in up.split(","))
                except ValueError:
                    raise typer.BadParameter(f"--up {up!r}: three numbers X,Y,Z") from None
                if len(up_axis) != 3:
                    raise typer.BadParameter(f"--up {up!r}: three numbers X,Y,Z")
            path = build_from_capture(
                out,
                capture,
                conf,
                capture_format=capture_format,
                up=up_axis,
                max_frames=max_frames,
                refine=refine,
                metric=True if metric is None else metric,
                **kw,
            )
        elif video:
            path = build_from_video(out, video, conf, max_frames=max_frames, **kw)
        elif kapture:
            path = build_from_kapture(out, kapture, conf, metric=True if metric is None else metric, **kw)
        elif colmap:
            if images is None:
                raise typer.BadParameter("--colmap needs --images (the model's image folder)")
            path = build_from_colmap(out, colmap, images, conf, metric=bool(metric), **kw)
        elif images:
            path = build(out, images, conf, **kw)
        else:
            raise typer.BadParameter("give --images, --kapture, --capture, --video or --colmap")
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


@node_app.command("update")
def update_cmd(
    map_: Path = typer.Argument(..., help="map directory (its versions are kept inside it)"),
    images: Path = typer.Option(..., help="folder of the new photos (names unlike the map's images)"),
    camera: str | None = typer.Option(
        None,
        help="the photos' intrinsics, MODEL:params in COLMAP's order (PINHOLE:fx,fy,cx,cy); held constant. "
        "Default: the EXIF focal length or a guess, estimated",
    ),
    work_dir: Path | None = typer.Option(None, help="intermediate files (default: a temporary folder, removed)"),
    seed: int = typer.Option(0, help="random seed of the mapper and RANSAC"),
    activate: bool = typer.Option(True, help="put the new version in service (--no-activate: only write it)"),
    as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
) -> None:
    """Register new photos into a map as its next version: the map frame, geo anchor and waypoints stay.

    The map's cameras are held fixed; new points are triangulated. A node serving MAP swaps the
    new version in without dropping a request and re-registers (docs/node-guide.md "Maps that live").
    """
    from .update import parse_camera, update_map

    try:
        cam = parse_camera(camera) if camera else None
        res = update_map(map_, images, camera=cam, work_dir=work_dir, seed=seed, activate=activate)
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        typer.echo(f"openflame node update: {e}", err=True)
        raise typer.Exit(2) from None
    if as_json:
        typer.echo(json.dumps(res.summary(), indent=2))
        return
    state = "in service" if activate else "written, not in service"
    typer.echo(
        f"map {map_} version {res.version} {state} ({res.path}): {res.registered} of {res.new_images} photos "
        f"registered, {res.points_after} points (was {res.points_before}), {res.seconds:.1f} s"
    )
    if res.unregistered:
        typer.echo(f"  not registered: {', '.join(res.unregistered[:10])}")
    typer.echo(f"  existing cameras moved at most {res.max_camera_shift:.2e} map units")


@node_app.command("align")
def align_cmd(
    new: Path = typer.Argument(..., help="the map to align (a re-scan, any frame, with or without scale)"),
    to: Path = typer.Option(..., "--to", help="the map whose frame NEW is expressed in"),
    out: Path | None = typer.Option(None, help="write the aligned map here instead of rewriting NEW in place"),
    replace: bool = typer.Option(False, help="serve the aligned map as OLD's next version (waypoints, anchor kept)"),
    max_error: float | None = typer.Option(
        None, help="RANSAC inlier distance in OLD's units (default 5 cm on a metric map, 1 percent of its size without)"
    ),
    min_inliers: int = typer.Option(100, help="refuse with fewer agreeing point correspondences"),
    seed: int = typer.Option(0, help="random seed of RANSAC"),
    as_json: bool = typer.Option(False, "--json", help="print the result as JSON"),
) -> None:
    """Express a map built independently in an old map's frame (Sim(3) when either has no metric
    scale); its waypoints move with it. Refused, with the reason, when the maps overlap too little.
    """
    from .align import AlignRefused, align_map

    try:
        res = align_map(new, to, out=out, replace=replace, max_error=max_error, min_inliers=min_inliers, seed=seed)
    except AlignRefused as e:
        typer.echo(f"openflame node align: refused: {e}", err=True)
        raise typer.Exit(3) from None
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        typer.echo(f"openflame node align: {e}", err=True)
        raise typer.Exit(2) from None
    if as_json:
        typer.echo(json.dumps(res.summary(), indent=2))
        return
    where = f"version {res.version} of {to} (in service)" if replace else str(res.path)
    typer.echo(f"aligned {new} to {to}: written as {where}")
    typer.echo(f"  {res.notes[-1]}")
    typer.echo(
        f"  median residual {res.median_residual:.4f}, cameras {res.camera_residual_median:.4f} / "
        f"{res.camera_rotation_median_deg:.3f} deg; {res.waypoints_moved} waypoints moved"
    )


@node_app.command("georegister")
def georegister_cmd(
    map_: Path = typer.Argument(..., help="map directory"),
    control_points: Path = typer.Option(
        ..., exists=True, dir_okay=False, help="CSV x,y,z,lat,lon,h (map coordinates, WGS 84) or JSON {points: [...]}"
    ),
    max_rms: float = typer.Option(1.0, help="refuse when the fit's RMS residual exceeds this (metres)"),
    as_json: bool = typer.Option(False, "--json", help="print the result as JSON"),
) -> None:
    """Place a map on the Earth from control points (3 or more, not on one line; 2 for a
    gravity-aligned map, fitted about the vertical): the anchor and its stated accuracy go into the
    map's next version; a node serving it re-registers."""
    from .georegister import ControlPointError, georegister_map, read_control_points

    try:
        xyz, lla = read_control_points(control_points)
        res = georegister_map(map_, xyz, lla, max_rms_m=max_rms)
    except (ControlPointError, ValueError, FileNotFoundError) as e:
        typer.echo(f"openflame node georegister: {e}", err=True)
        raise typer.Exit(2) from None
    if as_json:
        typer.echo(json.dumps(res, indent=2))
        return
    p = res["anchor"]["position"]
    typer.echo(
        f"map {map_} version {res['version']} geo-registered: origin {p['lat']:.7f}, {p['lon']:.7f}, {p['h']:.2f} m; "
        f"RMS residual {res['rms_residual_m']:.3f} m over {len(res['residuals_m'])} points"
    )


@node_app.command("versions")
def versions_cmd(
    map_: Path = typer.Argument(..., help="map directory"),
    use: int | None = typer.Option(None, help="put this version in service (a rollback)"),
) -> None:
    """List a map's versions and the one in service; --use N serves version N."""
    from . import versions

    try:
        if use is not None:
            versions.set_current(map_, use)
        cur = versions.resolve(map_)
    except ValueError as e:
        typer.echo(f"openflame node versions: {e}", err=True)
        raise typer.Exit(2) from None
    for v in versions.known_versions(map_):
        typer.echo(f"{'*' if v == cur.version else ' '} {v}")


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

    from openflame.common.resolve import ResolveError, client, parse_resolve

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
