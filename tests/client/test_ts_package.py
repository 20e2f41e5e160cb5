"""The TypeScript SDK as a web developer gets it: `npm pack`, a new app in a temporary folder, the
tarball installed (offline: the SDK's dependencies and TypeScript from the npm cache that `npm ci`
filled), then the README's and the app guide's examples, exactly as written there (every
```ts and ```cts block), type-checked under strict TypeScript with `moduleResolution` node16 and
bundler, compiled and run with Node. A CommonJS consumer compiles and runs with `import()`; a
static import from CommonJS gets TypeScript's TS1479 (naming `import()`) under `module: node16`,
and compiles and runs under `nodenext` (Node 20.19+ requires ES modules).

The examples run against a DoH endpoint that does not answer (127.0.0.1:9): each prints the
summary `searching`, one discovery error (`unreachable`) and `status: no_services`. The browser
snippets (```html, ```js) are not run here; the WebXR example app is (test_web_example.py)."""

from __future__ import annotations

import json
import re
import subprocess
import tarfile
from pathlib import Path

import pytest

from tests import ts_sdk
from tests.conftest import VECTORS

ROOT = Path(__file__).resolve().parents[2]


def _blocks(text: str) -> list[tuple[str, str]]:
    return [(m.group(1), m.group(2)) for m in re.finditer(r"^```(ts|cts)\n(.*?)^```$", text, re.M | re.S)]


def _examples() -> dict[str, tuple[str, str]]:
    readme = (ts_sdk.TS / "README.md").read_text(encoding="utf-8")
    guide = (ROOT / "docs" / "app-guide.md").read_text(encoding="utf-8")
    section = guide[guide.index("## TypeScript (web and WebXR apps)") :]
    section = section[: section.index("\n## ", 10)]
    out = {}
    for where, text in (("readme", readme), ("guide", section)):
        for i, (lang, code) in enumerate(_blocks(text)):
            out[f"{where}_{i}.{lang}"] = (lang, code)
    return out


def _run(cmd: list[str], cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def app(tmp_path_factory) -> Path:
    npm = ts_sdk.npm()
    work = tmp_path_factory.mktemp("ts-app")
    r = _run([npm, "pack", "--pack-destination", str(work)], ts_sdk.TS, timeout=600)  # prepack: build + docs
    if r.returncode != 0:
        pytest.fail(f"npm pack failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    assert len(list(work.glob("openflame-sdk-*.tgz"))) == 1
    app = work / "app"
    app.mkdir()
    (app / "package.json").write_text(json.dumps({"name": "fresh-app", "private": True, "type": "module"}))
    # offline: the SDK's dependencies, TypeScript and Node's types packed from the workspaces' node_modules
    # (what `npm ci` installed from the lockfile), with their own dependencies
    todo = [*json.loads((ts_sdk.TS / "package.json").read_text())["dependencies"], "typescript", "@types/node"]
    seen: set[str] = set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        d = ts_sdk.ROOT / "node_modules" / name
        todo += list(json.loads((d / "package.json").read_text()).get("dependencies", {}))
        r = _run([npm, "pack", "--pack-destination", str(work), "--ignore-scripts"], d)
        assert r.returncode == 0, r.stderr
    tarballs = sorted(str(p) for p in work.glob("*.tgz"))
    r = _run([npm, "install", "--offline", "--no-audit", "--no-fund", *tarballs], app, timeout=600)
    if r.returncode != 0:
        pytest.fail(f"npm install (offline) of the tarball failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    keyset = json.loads((VECTORS / "manifest_signatures.json").read_text())["keyset"]
    (app / "client.json").write_text(json.dumps({
        "registries": [{"apex": "vps.example.org", "keys": keyset, "url": "https://registry.example.org"}],
        "resolver": {"doh": ["http://127.0.0.1:9/dns-query"], "timeout_s": 2.0},
    }))  # fmt: skip
    (app / "frame.jpg").write_bytes(b"\xff\xd8\xff\xe0" + bytes(64) + b"\xff\xd9")
    for name, (_lang, code) in _examples().items():
        (app / name).write_text(code, encoding="utf-8")
    return app


def test_the_tarball_holds_the_types_license_readme_and_bundle_and_no_tests(app):
    (tarball,) = app.parent.glob("openflame-sdk-*.tgz")
    with tarfile.open(tarball) as t:
        names = set(t.getnames())
    wanted = ["LICENSE", "README.md", "package.json", "dist/src/index.js", "dist/src/index.d.ts", "dist/src/node.d.ts"]
    wanted += ["dist/src/client/filestore.d.ts", "dist/openflame.min.js", "dist/api/index.html"]
    for want in wanted:
        assert f"package/{want}" in names, want
    assert not [n for n in names if n.startswith("package/dist/test") or n.startswith("package/dist/bench")]
    pkg = json.loads((app / "node_modules/@openflame/sdk/package.json").read_text())
    assert pkg["sideEffects"] is False
    # every export entry has its types, before its default (TypeScript reads conditions in order)
    for entry, cond in pkg["exports"].items():
        if entry == "./package.json":
            continue
        for c in [cond, *[v for v in cond.values() if isinstance(v, dict)]]:
            if "default" in c:
                keys = list(c)
                assert "types" in c and keys.index("types") < keys.index("default"), (entry, c)
                assert (app / "node_modules/@openflame/sdk" / c["types"]).is_file(), (entry, c)
    # the README's links lead to files in the package or to absolute URLs
    readme = (app / "node_modules/@openflame/sdk/README.md").read_text()
    for link in re.findall(r"\]\(([^)]+)\)", readme):
        if not re.match(r"https?://", link):
            assert (app / "node_modules/@openflame/sdk" / link.split("#")[0]).is_file(), link


def test_examples_are_found():
    names = sorted(_examples())
    assert [n for n in names if n.startswith("readme")] and [n for n in names if n.startswith("guide")], names
    assert any(n.endswith(".cts") for n in names), "the README's CommonJS example"


@pytest.mark.parametrize("resolution", ["node16", "bundler"])
def test_the_readme_and_guide_examples_type_check_and_run(app, resolution):
    files = sorted(n for n in _examples())
    module = "node16" if resolution == "node16" else "preserve"
    out = f"out-{resolution}"
    tsconfig = {
        "compilerOptions": {"target": "ES2022", "module": module, "moduleResolution": resolution, "strict": True,
                            "types": ["node"], "outDir": out, "skipLibCheck": False, "noEmitOnError": True},
        "files": files,
    }  # fmt: skip
    (app / f"tsconfig.{resolution}.json").write_text(json.dumps(tsconfig))
    tsc = app / "node_modules/.bin/tsc"
    r = _run([str(tsc), "-p", f"tsconfig.{resolution}.json"], app)
    assert r.returncode == 0, f"tsc ({resolution}):\n{r.stdout}\n{r.stderr}"
    for name in files:
        js = app / out / re.sub(r"\.ts$", ".js", re.sub(r"\.cts$", ".cjs", name))
        r = _run(["node", str(js)], app, timeout=120)
        assert r.returncode == 0, f"{name} ({resolution}) exited {r.returncode}:\n{r.stdout}\n{r.stderr}"
        if "localize(" not in (app / name).read_text():
            continue  # the import lines alone
        lines = r.stdout.splitlines()
        assert any(re.match(r"status:? no_services", x) for x in lines), (name, r.stdout)
        errors = [x for x in lines if x.startswith("error")]
        assert len(errors) == 1 and "unreachable" in errors[0], (name, r.stdout)
        if "summary" in (app / name).read_text():
            assert any(x.startswith("summary: searching") for x in lines), (name, r.stdout)


@pytest.mark.parametrize("module", ["node16", "nodenext"])
def test_commonjs_static_import(app, module):
    """A static import from CommonJS: `module: node16` refuses it with TS1479, which names
    `import()`; `nodenext` (require of an ES module, Node >= 20.19) compiles it and Node runs it."""
    (app / "static.cts").write_text(
        'import { createSession } from "@openflame/sdk";\nconsole.log(typeof createSession);\n'
    )
    (app / f"tsconfig.static-{module}.json").write_text(json.dumps({
        "compilerOptions": {"module": module, "moduleResolution": module, "strict": True, "types": ["node"],
                            "outDir": f"out-static-{module}"},
        "files": ["static.cts"],
    }))  # fmt: skip
    r = _run([str(app / "node_modules/.bin/tsc"), "-p", f"tsconfig.static-{module}.json"], app)
    if module == "node16":
        assert r.returncode != 0 and "TS1479" in r.stdout and 'import("@openflame/sdk")' in r.stdout, r.stdout
        return
    assert r.returncode == 0, r.stdout
    r = _run(["node", str(app / f"out-static-{module}" / "static.cjs")], app)
    assert r.returncode == 0 and r.stdout.strip() == "function", r.stdout + r.stderr


def test_node_entry_adds_the_file_store_and_the_bundle_entry_loads(app):
    code = (
        'import * as a from "@openflame/sdk"; import * as b from "@openflame/sdk/bundle"; '
        'import p from "@openflame/sdk/package.json" with { type: "json" }; '
        "console.log(JSON.stringify([typeof a.FileVersionStore, typeof b.FileVersionStore, "
        "typeof b.createSession, p.name]))"
    )
    r = _run(["node", "--input-type=module", "-e", code], app)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == ["function", "undefined", "function", "@openflame/sdk"]
