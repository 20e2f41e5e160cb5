"""Root of the ``openflame`` tool.

Every part adds its sub-commands through the ``openflame.commands`` entry-point group: an
entry point ``NAME = module:attr`` whose ``attr`` is a :class:`typer.Typer` becomes
``openflame NAME ...``. A part that is not installed simply has no sub-command.
"""

from __future__ import annotations

import logging
import os
import sys

import typer

from openflame.common import plugins

app = typer.Typer(
    name="openflame",
    help="OpenFLAME: a federated visual positioning system. Each part adds a command group.",
    no_args_is_help=True,
    add_completion=False,
)


_verbose = False


def verbose() -> bool:
    """Whether ``openflame --verbose`` was given (servers then show their third-party logs too)."""
    return _verbose


def server_log_level() -> str:
    """uvicorn's log level: its startup and access lines only at ``--verbose``."""
    return "info" if _verbose else "warning"


@app.callback()
def _root(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="log at debug level, third-party libraries too"),
) -> None:
    # Quiet by default: OpenFLAME's own INFO lines, other libraries' warnings and errors only.
    global _verbose
    _verbose = verbose
    if verbose:  # child processes (worker pools, servers) see it too
        os.environ["OPENFLAME_VERBOSE"] = "1"
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    logging.getLogger("openflame").setLevel(logging.DEBUG if verbose else logging.INFO)


def _load_plugins() -> None:
    for ep in plugins.group("openflame.commands"):
        try:
            sub = ep.load()
        except Exception as e:  # a broken part must not take the whole tool down
            print(f"openflame: cannot load command group {ep.name!r}: {e}", file=sys.stderr)
            continue
        if isinstance(sub, typer.Typer):
            app.add_typer(sub, name=ep.name)
        elif callable(sub):
            app.command(name=ep.name)(sub)


_load_plugins()


def main() -> None:
    app()
