"""Serving the built web pages (the node page, the registry explorer): where the build is, the
pages' Content-Security-Policy, and a file response that serves nothing but plain file names
from one folder. Only the servers use this module; it imports Starlette lazily.

Each part's pages are its package data: ``npm run build`` at the repository root (``make pages``)
writes the node's into ``openflame.node``'s ``pages/`` (from vps-node/web) and the explorer into
``openflame.registry``'s ``pages/`` (from registry/web); the images build them the same way
(deploy/node/Dockerfile, deploy/registry/Dockerfile). They load nothing from any other host: the
CSP says so to the browser too.
"""

from __future__ import annotations

import os
import re
from importlib.resources import files
from pathlib import Path
from typing import Any

from openflame.protocol.api import ErrorOut, status_error

ASSET_RE = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,127}$")
TYPES = {
    ".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8", ".html": "text/html; charset=utf-8",
    ".json": "application/json", ".png": "image/png", ".svg": "image/svg+xml", ".txt": "text/plain; charset=utf-8",
}  # fmt: skip


#: What the 503 of an unbuilt page tells the operator to run.
BUILD_COMMAND = "`npm ci && npm run build` at the repository root (make pages)"


def assets_dir(package: str, setting: Path | None = None) -> Path:
    """The built pages of the part ``package`` (``openflame.node``, ``openflame.registry``): under
    the part's setting, else under ``$OPENFLAME_WEB_DIR`` (either a folder with one subfolder per
    part, named by the package's last name: ``node/``, ``registry/``), else the package's own
    ``pages/`` data folder. The package must be installed as files (a wheel or an editable
    install; not a zip import): the folder is served from the file system."""
    part = package.rsplit(".", 1)[-1]
    if setting is not None:
        return Path(setting) / part
    if os.environ.get("OPENFLAME_WEB_DIR"):
        return Path(os.environ["OPENFLAME_WEB_DIR"]) / part
    return Path(str(files(package) / "pages"))


def content_security_policy(tile_url: str | None = None) -> str:
    """Everything from this origin only; map tiles also from the configured tile host. No
    ``'unsafe-inline'`` anywhere: a ``<style>`` element or a ``style=`` attribute that reached the
    page from another party's words is not applied (the pages and Leaflet set styles through the
    CSSOM, ``element.style``, which the policy does not govern)."""
    img = "'self' data: blob:"
    m = re.match(r"^(https?://[^/{}]+)", tile_url or "")
    if m:
        img += f" {m.group(1)}"
    return (
        f"default-src 'self'; script-src 'self'; style-src 'self'; img-src {img}; "
        "connect-src 'self'; media-src 'self' blob:; worker-src 'self' blob:; object-src 'none'; "
        "base-uri 'none'; frame-ancestors 'none'; form-action 'none'"
    )


def serve_page(root: Path, name: str, csp: str) -> Any:
    """``name`` from ``root`` (one built page's folder): plain file names only, files there only;
    ErrorOut 404 otherwise, 503 when the pages are not built."""
    from fastapi.responses import FileResponse

    from .asgi import error_response

    if not ASSET_RE.fullmatch(name):
        return error_response(404, status_error(404, f"no asset {name[:80]!r}"))
    path = root / name
    if not path.is_file():
        if not (root / "index.html").is_file():
            return error_response(
                503, ErrorOut(error="unavailable", message=f"the pages are not built ({root} is missing): run "
                              f"{BUILD_COMMAND}, or set the part's web assets folder"),
            )  # fmt: skip
        return error_response(404, status_error(404, f"no asset {name!r}"))
    headers = {"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"}
    if path.suffix == ".html":
        headers["Content-Security-Policy"] = csp
        headers["Referrer-Policy"] = "no-referrer"
    return FileResponse(path, media_type=TYPES.get(path.suffix, "application/octet-stream"), headers=headers)
