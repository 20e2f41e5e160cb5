"""A headless Chromium the tests and the web benchmark drive command by command: Debian's
/usr/bin/chromium through playwright-core (client-sdk/ts/scripts/pages.mjs), one JSON line per
command. Requests to any host but loopback are aborted and recorded (:meth:`Browser.logs`)."""

from __future__ import annotations

import json
import queue
import shutil
import subprocess
import threading
from pathlib import Path
from typing import Any

TS = Path(__file__).resolve().parents[5] / "client-sdk" / "ts"  # deploy/testbed/src/openflame/testbed/browser.py
CHROMIUM = Path("/usr/bin/chromium")


class BrowserError(RuntimeError):
    pass


class Browser:
    """``with Browser() as b: b.open(); b.goto(url); b.wait("window.x"); b.eval("() => 1")``."""

    def __init__(self, timeout_s: float = 120.0) -> None:
        node = shutil.which("node")
        if node is None:
            raise BrowserError("node is not installed (the page tests need Node 20 and the root node_modules: npm ci)")
        self.timeout_s = timeout_s
        self.proc = subprocess.Popen(
            [node, "scripts/pages.mjs"], cwd=TS, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True, bufsize=1,
        )  # fmt: skip
        self._answers: queue.Queue[str | None] = queue.Queue()
        self._err: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self._read_err, daemon=True).start()
        self._id = 0

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._answers.put(line)
        self._answers.put(None)

    def _read_err(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self._err.append(line)

    def call(self, op: str, timeout: float | None = None, **kw: Any) -> Any:
        self._id += 1
        t = timeout if timeout is not None else self.timeout_s
        cmd = {"id": self._id, "op": op, "timeout": t, **kw}
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        try:
            line = self._answers.get(timeout=t + 30)
        except queue.Empty:
            raise BrowserError(f"{op}: no answer from the browser driver in {t + 30:.0f} s") from None
        if line is None:
            raise BrowserError(f"{op}: the browser driver exited: {''.join(self._err)[-2000:]}")
        ans = json.loads(line)
        if not ans["ok"]:
            raise BrowserError(f"{op} {json.dumps(kw)[:300]}: {ans['error'][:3000]}")
        return ans["value"]

    # ------------------------------------------------------------------ conveniences

    def open(self, args: list[str] | None = None, viewport: tuple[int, int] = (1280, 900), **kw: Any) -> dict:
        return self.call("open", args=args or [], viewport=list(viewport), **kw)

    def goto(self, url: str, **kw: Any) -> dict:
        return self.call("goto", url=url, **kw)

    def wait(self, js: str, timeout: float | None = None, arg: Any = None) -> Any:
        return self.call("wait", js=js, timeout=timeout, arg=arg)

    def eval(self, js: str, arg: Any = None) -> Any:
        return self.call("eval", js=js, arg=arg)

    def click(self, selector: str) -> None:
        self.call("click", selector=selector)

    def fill(self, selector: str, value: str) -> None:
        self.call("fill", selector=selector, value=value)

    def screenshot(self, path: Path, selector: str | None = None, full_page: bool = False) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.call("screenshot", path=str(path), selector=selector, fullPage=full_page)
        return path

    def logs(self) -> dict:
        return self.call("logs")

    def problems(self) -> dict[str, list]:
        """What the tests require to be empty: console errors, page errors, failed requests, and
        every request that went (or tried to go) to a host other than this one."""
        got = self.logs()
        bad = [m for m in got["console"] if m["type"] in ("error", "pageerror", "requestfailed")]
        return {"errors": bad, "outside": got["outside"]}

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.call("close", timeout=30)
            except BrowserError:
                pass
            if self.proc.stdin is not None:
                self.proc.stdin.close()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
