"""What several browser tests share: the check that a page logged no error and asked no other
host, and a Starlette app served on a loopback port."""

from __future__ import annotations

import threading
import time
from typing import Any

from openflame.common.processes import free_port
from openflame.testbed.browser import Browser


def assert_clean(b: Browser, stopped: bool = False) -> None:
    """No console error and no request off this host. ``stopped``: the page's Stop aborted its
    session, so a localization it had in flight is cancelled by the page itself (ERR_ABORTED)."""
    got = b.problems()
    errors = [
        m for m in got["errors"]
        if not (stopped and m["type"] == "requestfailed" and "/v1/localize" in m["text"] and "ERR_ABORTED" in m["text"])
    ]  # fmt: skip
    assert errors == [], errors
    assert got["outside"] == [], got["outside"]



class Served:
    """A Starlette app on a loopback port (uvicorn in a thread)."""

    def __init__(self, app: Any) -> None:
        import uvicorn

        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if time.monotonic() > deadline:
                raise RuntimeError("the hostile server did not start")
            time.sleep(0.05)

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10)
