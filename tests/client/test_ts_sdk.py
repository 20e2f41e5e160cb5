"""The TypeScript SDK's own suite (`npm test` in client-sdk/ts: node --test over the compiled
tests, every client-side vector included), run by the README's test command so that CI runs it."""

from __future__ import annotations

import re
import subprocess

import pytest

from tests.ts_sdk import TS, npm


def test_npm_test_passes():
    r = subprocess.run([npm(), "test"], cwd=TS, capture_output=True, text=True, timeout=900)
    out = r.stdout + r.stderr
    if r.returncode != 0:
        pytest.fail(f"npm test failed ({r.returncode}):\n{out[-6000:]}")
    passed = re.search(r"^# pass (\d+)$", out, re.M)
    failed = re.search(r"^# fail (\d+)$", out, re.M)
    assert passed and failed, out[-2000:]
    assert int(failed.group(1)) == 0 and int(passed.group(1)) >= 20, out[-2000:]
