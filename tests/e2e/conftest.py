"""End-to-end fixtures: real servers (uvicorn on loopback ports) for the API fuzz tests."""

from __future__ import annotations

import threading
import time

import httpx
import pytest
import uvicorn

from openflame.common.processes import free_port


class ThreadedServer:
    """An ASGI app served by uvicorn on a free loopback port, in a daemon thread (lifespan on)."""

    def __init__(self, app, health: str = "/health") -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 30
        while True:
            try:
                if httpx.get(self.url + health, timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError(f"server on {self.url} did not come up")
            time.sleep(0.05)

    def close(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=15)


@pytest.fixture(autouse=True)
def _schemathesis_lazy_nodeid(request):
    """schemathesis 4's lazy (fixture-loaded) schemas read and write ``node._nodeid``, which pytest 9
    no longer has: give it a plain attribute to use (it only labels the per-operation subtests)."""
    if not hasattr(request.node, "_nodeid"):
        request.node._nodeid = request.node.nodeid
