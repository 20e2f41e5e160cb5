"""Readers and checkers of the deployment files (compose.yaml, deploy/), shared by tests/deploy.

Every ``check_*`` function returns a list of problems (empty = fine) instead of asserting, so
the tests can also feed it a tampered copy and assert that the problem IS found.
"""

from __future__ import annotations

import json
import re
import shlex
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
COMPOSE = ROOT / "compose.yaml"
PART_SOURCES = [ROOT / p / "src" for p in ("client-sdk", "deploy/server", "registry", "dns", "vps-node")]

_VAR = re.compile(r"\bOPENFLAME_[A-Z0-9_]*[A-Z0-9]\b")
_LITERAL = re.compile(r"""["'](OPENFLAME_[A-Z0-9_]*[A-Z0-9])["']""")
_INTERP = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}")


# -- compose --------------------------------------------------------------------------------------
def load_compose(path: Path = COMPOSE) -> dict[str, Any]:
    return yaml.safe_load(path.read_text(encoding="utf-8"))


def interpolate(value: str, env: dict[str, str] | None = None) -> str:
    """Compose interpolation of ``${VAR}`` / ``${VAR:-default}`` / ``${VAR-default}``; ``$$`` is a literal $."""
    env = env or {}
    parts = value.split("$$")
    out = [_INTERP.sub(lambda m: env.get(m.group(1)) or (m.group(2) or ""), p) for p in parts]
    return "$".join(out)


def as_list(command: str | list[str] | None) -> list[str]:
    if command is None:
        return []
    return shlex.split(command) if isinstance(command, str) else [str(c) for c in command]


def env_files_of(service: dict[str, Any]) -> list[Path]:
    items = service.get("env_file") or []
    if isinstance(items, str):
        items = [items]
    # Paths may use compose variables (${SETTINGS_DIR:-./deploy}): their defaults apply here.
    return [(ROOT / interpolate(i["path"] if isinstance(i, dict) else i)).resolve() for i in items]


def service_environment(service: dict[str, Any]) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(e.split("=", 1) if "=" in e else (e, "") for e in env)
    return {str(k): "" if v is None else str(v) for k, v in env.items()}


def example_of(env_file: Path) -> Path:
    """compose.yaml names the operator's copy (deploy/x.env); the repository holds deploy/x.env.example."""
    return env_file.with_name(env_file.name + ".example")


def container_env(service: dict[str, Any], image_env: dict[str, str] | None = None) -> dict[str, str]:
    """What the container sees: the image's ENV, then the env files (their examples), then ``environment``."""
    env = dict(image_env or {})
    for f in env_files_of(service):
        env.update(parse_env_file(example_of(f)).active)
    env.update(service_environment(service))
    return env


def volume_mounts(service: dict[str, Any]) -> dict[str, tuple[str, bool]]:
    """container path -> (source, read-only) of the short-syntax volume entries."""
    out = {}
    for v in service.get("volumes") or []:
        src, target, *mode = str(v).split(":")
        out[target] = (src, bool(mode) and "ro" in mode[0].split(","))
    return out


# -- env files ------------------------------------------------------------------------------------
@dataclass
class EnvFile:
    active: dict[str, str]
    commented: dict[str, str]  # "# NAME=value" lines: documented defaults and examples


def _value(raw: str) -> str:
    raw = raw.strip()
    if len(raw) >= 2 and raw[0] == raw[-1] and raw[0] in "'\"":
        return raw[1:-1]
    return re.split(r"\s+#", raw, maxsplit=1)[0]


def parse_env_file(path: Path) -> EnvFile:
    """Compose's env-file rules for the shapes our examples use: NAME=value, 'literal', # comments."""
    active: dict[str, str] = {}
    commented: dict[str, str] = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        s = line.strip()
        m = re.match(r"^#\s*([A-Z][A-Z0-9_]*)=(.*)$", s)
        if m:
            commented[m.group(1)] = _value(m.group(2))
            continue
        if not s or s.startswith("#"):
            continue
        name, sep, raw = s.partition("=")
        if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name.strip()):
            raise ValueError(f"{path}: not NAME=value: {line!r}")
        active[name.strip()] = _value(raw)
    return EnvFile(active, commented)


# -- Dockerfiles ----------------------------------------------------------------------------------
@dataclass
class Dockerfile:
    path: Path
    instructions: list[tuple[str, str]]  # (INSTRUCTION, rest), continuation lines joined

    def args(self, instruction: str) -> list[str]:
        return [rest for ins, rest in self.instructions if ins == instruction]

    def env(self) -> dict[str, str]:
        out: dict[str, str] = {}
        for rest in self.args("ENV"):
            for tok in shlex.split(rest):
                k, _, v = tok.partition("=")
                out[k] = v
        return out

    def final_stage(self) -> Dockerfile:
        idx = max(i for i, (ins, _) in enumerate(self.instructions) if ins == "FROM")
        return Dockerfile(self.path, self.instructions[idx:])

    def exec_form(self, instruction: str) -> list[str] | None:
        vals = self.args(instruction)
        return json.loads(vals[-1]) if vals else None


def parse_dockerfile(path: Path) -> Dockerfile:
    instructions: list[tuple[str, str]] = []
    buf = ""
    for line in path.read_text(encoding="utf-8").splitlines():
        if not buf and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if buf and line.lstrip().startswith("#"):
            continue
        if line.rstrip().endswith("\\"):
            buf += line.rstrip()[:-1] + " "
            continue
        buf += line
        ins, _, rest = buf.strip().partition(" ")
        instructions.append((ins.upper(), rest.strip()))
        buf = ""
    return Dockerfile(path, instructions)


def copy_sources(df: Dockerfile) -> list[str]:
    """Sources of every COPY/ADD that reads the build context (not ``--from=`` another stage)."""
    out = []
    for rest in df.args("COPY") + df.args("ADD"):
        toks = shlex.split(rest)
        if any(t.startswith("--from=") for t in toks):
            continue
        toks = [t for t in toks if not t.startswith("--")]
        out.extend(toks[:-1])
    return out


def dockerignore_allows(ignore_file: Path, path: str) -> bool:
    """Whether a context path survives the .dockerignore (last matching pattern wins)."""
    from fnmatch import fnmatch

    path = path.strip("/")
    keep = True
    for line in ignore_file.read_text(encoding="utf-8").splitlines():
        pat = line.strip()
        if not pat or pat.startswith("#"):
            continue
        neg = pat.startswith("!")
        pat = pat.lstrip("!").strip("/")
        parts = path.split("/")
        # A pattern matches the path or one of its parent directories.
        prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
        if pat.startswith("**/"):
            hit = any(fnmatch(p, pat[3:]) for p in parts)
        else:
            hit = any(fnmatch(p, pat) for p in prefixes)
        if hit:
            keep = neg
    return keep


def dockerfiles() -> list[Path]:
    return sorted(DEPLOY.glob("*/Dockerfile"))


def build_context(dockerfile: Path) -> Path:
    """The build context of a Dockerfile: compose.yaml's for the service images (the repository
    root), the Dockerfile's own folder for the PostGIS stand-in (deploy/base-images.sh builds it)."""
    for svc in load_compose()["services"].values():
        b = svc.get("build")
        if b and (ROOT / b["dockerfile"]).resolve() == dockerfile.resolve():
            return (ROOT / b["context"]).resolve()
    return dockerfile.parent


def build_args(df: Dockerfile) -> dict[str, str]:
    """ARG NAME=default lines (before and after FROM)."""
    out = {}
    for rest in df.args("ARG"):
        name, _, default = rest.partition("=")
        out[name.strip()] = default.strip()
    return out


# -- settings and variables -----------------------------------------------------------------------
def registry_fields() -> set[str]:
    from openflame.registry.settings import RegistrySettings

    return set(RegistrySettings.model_fields)


def node_fields() -> set[str]:
    from openflame.node.config import NodeSettings

    return set(NodeSettings.model_fields)


def variables_read_by_code() -> set[str]:
    """OPENFLAME_* names that appear as whole string literals in the parts' source (os.environ look-ups)."""
    names: set[str] = set()
    for src in PART_SOURCES:
        for p in src.rglob("*.py"):
            names.update(_LITERAL.findall(p.read_text(encoding="utf-8")))
    return names


def openflame_variables(text: str) -> set[str]:
    return set(_VAR.findall(text))


def check_variable_names(names: Iterable[str]) -> list[str]:
    """Each OPENFLAME_REGISTRY_* / OPENFLAME_NODE_* name must be a settings field; any other
    OPENFLAME_* name must be one the parts' code reads."""
    reg, node, code = registry_fields(), node_fields(), variables_read_by_code()
    problems = []
    for name in sorted(set(names)):
        if name.startswith("OPENFLAME_REGISTRY_"):
            field = name[len("OPENFLAME_REGISTRY_") :].lower()
            if field not in reg and name != "OPENFLAME_REGISTRY_CONFIG":
                problems.append(f"{name}: RegistrySettings has no field {field!r}")
        elif name.startswith("OPENFLAME_NODE_"):
            field = name[len("OPENFLAME_NODE_") :].lower()
            if field not in node:
                problems.append(f"{name}: NodeSettings has no field {field!r}")
        elif name not in code:
            problems.append(f"{name}: no part's code reads this variable")
    return problems


def deployment_texts() -> Iterator[tuple[Path, str]]:
    """Every file of the deployment in which variables are set or read."""
    files = [COMPOSE, *sorted(DEPLOY.glob("*.example")), *dockerfiles(), *sorted(DEPLOY.glob("*/*.sh"))]
    files.append(DEPLOY / "healthcheck.py")
    for p in files:
        yield p, p.read_text(encoding="utf-8")


# -- openflame command lines ----------------------------------------------------------------------
def root_command():
    import typer

    from openflame.cli.main import app

    return typer.main.get_command(app)


def check_openflame_command(argv: list[str]) -> list[str]:
    """Parse ``openflame ARGS`` as click would, without running it: sub-commands must exist,
    options must be known, values must convert, required options must be there."""
    # Typer may bundle its own copy of click: go by behaviour, not by click's classes.
    if not argv or argv[0] != "openflame":
        return [f"{argv!r} is not an openflame command"]
    cmd = root_command()
    ctx = cmd.make_context("openflame", [], resilient_parsing=True)
    args = list(argv[1:])
    path = ["openflame"]
    while hasattr(cmd, "list_commands"):  # a group
        if not args or args[0].startswith("-"):
            return [f"{' '.join(path)}: no sub-command given in {argv!r}"]
        sub = cmd.get_command(ctx, args[0])
        if sub is None:
            return [f"{' '.join(path)}: no sub-command {args[0]!r} (in {argv!r})"]
        path.append(args.pop(0))
        cmd = sub
        ctx = cmd.make_context(path[-1], [], parent=ctx, resilient_parsing=True)
    try:
        cmd.make_context(" ".join(path), args, parent=ctx.parent)
    except Exception as e:
        if type(e).__name__ == "Exit" and getattr(e, "exit_code", 0) == 0:
            return []  # --help
        if hasattr(e, "format_message"):
            return [f"{' '.join(argv)}: {e.format_message()}"]
        raise
    return []


def shell_openflame_commands(text: str) -> list[list[str]]:
    """``openflame ...`` lines of a shell script; shell variables become placeholders."""
    out = []
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("#"):
            continue
        s = re.sub(r"^exec\s+", "", s)
        if s.startswith("openflame "):
            s = re.sub(r'"?\$\{?([A-Za-z_][A-Za-z0-9_]*)\}?"?', r"/placeholder/\1", s)
            out.append(shlex.split(s.split(" >")[0]))
    return out


def readme_openflame_commands(text: str) -> list[list[str]]:
    """``openflame ...`` commands in the shell blocks of a Markdown file (after docker compose exec/run)."""
    out = []
    in_block = False
    for line in text.splitlines():
        if line.startswith("```"):
            in_block = not in_block
            continue
        if not in_block:
            continue
        s = line.split(" #", 1)[0].strip()
        m = re.search(r"(?:^|\s)(openflame\s+[a-z].*)$", s)
        if m and not s.startswith("#"):
            try:
                toks = shlex.split(m.group(1))
            except ValueError:
                continue
            for i, t in enumerate(toks):  # the command ends at a redirection or pipe
                if t in (">", ">>", "<", "|", "&&", ";"):
                    toks = toks[:i]
                    break
            out.append([re.sub(r"^<.*>$", "PLACEHOLDER", t) for t in toks])
    return out
