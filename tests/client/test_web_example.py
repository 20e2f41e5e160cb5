"""`openflame web` serves the WebXR example and the SDK bundle; in headless Chromium (no WebXR AR
there) the app starts, offers the camera fallback, reads its configuration and logs no error."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests import ts_sdk
from tests.conftest import VECTORS


def test_openflame_web_serves_the_example_without_a_cdn(tmp_path: Path):
    if not Path("/usr/bin/chromium").is_file():
        pytest.fail("Debian's chromium is not installed (apt-get install chromium; .ci/run does)")
    ts_sdk.build()
    keyset = json.loads((VECTORS / "manifest_signatures.json").read_text())["keyset"]
    cfg = tmp_path / "client.json"
    cfg.write_text(json.dumps({"registries": [{"apex": "vps.example.org", "keys": keyset, "url": "https://r.example"}],
                               "resolver": {"doh": ["https://127.0.0.1:9/dns-query"]}}))  # fmt: skip
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    exe = shutil.which("openflame", path=str(Path(sys.executable).parent)) or "openflame"
    proc = subprocess.Popen([exe, "web", "--port", str(port), "--config", str(cfg)], stderr=subprocess.PIPE)
    try:
        base = f"http://127.0.0.1:{port}"
        for _ in range(100):
            try:
                if httpx.get(f"{base}/").status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        page = httpx.get(f"{base}/index.html").text
        assert "app.js" in page and "http" not in page.replace("http-equiv", "").split("<body>")[0].lower()
        app = httpx.get(f"{base}/app.js").text
        assert 'from "./openflame.min.js"' in app and "https://" not in app  # no CDN
        assert httpx.get(f"{base}/openflame.min.js").headers["content-type"].startswith("text/javascript")
        assert httpx.get(f"{base}/config.json").json()["client"]["registries"][0]["apex"] == "vps.example.org"
        run = subprocess.run(["node", "scripts/browser.mjs", "--url", f"{base}/", "--timeout", "60"],
                             cwd=ts_sdk.TS, capture_output=True, text=True, timeout=120)  # fmt: skip
        out = json.loads(run.stdout.strip().splitlines()[-1])
        assert run.returncode == 0, out
        assert out["result"] == {"ready": True, "webxr_ar": False, "registries": 1}
        assert [m for m in out["console"] if m["type"] in ("error", "pageerror", "requestfailed")] == []
    finally:
        proc.terminate()
        proc.wait(10)
