"""One settings style for every server part (registry, DNS, node): pydantic-settings with a file.

Precedence, highest first: explicit arguments (command-line flags), environment variables
(``<PREFIX><FIELD>``; a nested section as JSON, ``<PREFIX><SECTION>``, or field by field,
``<PREFIX><SECTION>__<FIELD>``), the settings file (TOML, the part's table such as
``[registry]``, or JSON; a file without that table is read whole), then the defaults. The file
is ``--config`` or ``$<PREFIX>CONFIG``.

A wrong setting is one :class:`SettingsError` line that names the setting, its environment
variable, what is allowed and where it is documented. :func:`settings_table` renders the
Markdown table each part's guide carries (``make docs`` regenerates them; a test checks that
they are current).
"""

from __future__ import annotations

import json
import os
import re
import tomllib
from contextvars import ContextVar
from pathlib import Path
from typing import Any, ClassVar, Self

from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

_FILE_VALUES: ContextVar[dict[str, Any]] = ContextVar("openflame_settings_file", default={})  # noqa: B039


class SettingsError(ValueError):
    """Settings that cannot be used; the message says which one, what is allowed and where to read more."""


class _FileSource(PydanticBaseSettingsSource):
    """The values :meth:`PartSettings.load` read from the settings file."""

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        return _FILE_VALUES.get().get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(_FILE_VALUES.get())


class PartSettings(BaseSettings):
    """Base of a part's settings. Subclasses set ``env_prefix`` in ``model_config`` and the class
    variables below."""

    model_config = SettingsConfigDict(extra="forbid", env_nested_delimiter="__")
    #: the file's table for this part ("registry" reads ``[registry]``)
    file_table: ClassVar[str] = ""
    #: where the settings are documented, for error messages
    docs: ClassVar[str] = "docs/"

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return init_settings, env_settings, _FileSource(settings_cls)

    @classmethod
    def env_prefix(cls) -> str:
        return str(cls.model_config.get("env_prefix", ""))

    @classmethod
    def load(cls, path: str | Path | None = None, **overrides: Any) -> Self:
        """The settings from ``path`` (or ``$<PREFIX>CONFIG``), the environment and ``overrides``
        (None values are ignored, so unset flags do not hide the file or the environment)."""
        if path is None and os.environ.get(f"{cls.env_prefix()}CONFIG"):
            path = os.environ[f"{cls.env_prefix()}CONFIG"]
        values = read_settings_file(Path(path), cls.file_table) if path is not None else {}
        return cls.from_values(values, path, **overrides)

    @classmethod
    def from_values(cls, values: dict[str, Any], source: str | Path | None = None, **overrides: Any) -> Self:
        """The settings with ``values`` in the place of the file's (the environment and
        ``overrides`` still win); ``source`` names them in error messages."""
        token = _FILE_VALUES.set(values)
        try:
            return cls(**{k: v for k, v in overrides.items() if v is not None})
        except ValidationError as e:
            raise SettingsError(cls.explain(e, source)) from None
        finally:
            _FILE_VALUES.reset(token)

    @classmethod
    def explain(cls, e: ValidationError, path: str | Path | None = None) -> str:
        """One line per problem: the setting, its environment variable, what was wrong."""
        out = []
        for err in e.errors()[:5]:
            loc = [str(p) for p in err["loc"]]
            name = ".".join(loc) or "(settings)"
            env = cls.env_prefix() + "__".join(loc).upper() if loc else ""
            what = err["msg"]
            if err["type"] == "extra_forbidden":
                what = f"no such setting (known: {', '.join(sorted(cls.model_fields))})" if len(loc) == 1 else what
            where = f" in {path}" if path else ""
            out.append(f"setting {name} ({env}{where}): {what}")
        return "; ".join(out) + f"; see {cls.docs}"


def read_settings_file(path: Path, table: str = "") -> dict[str, Any]:
    """A settings file's values: TOML (``.toml``) or JSON; the part's ``table`` when it has one."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SettingsError(f"cannot read settings file {path}: {e}") from None
    try:
        data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise SettingsError(f"{path}: does not parse ({'TOML' if path.suffix == '.toml' else 'JSON'}): {e}") from None
    if not isinstance(data, dict):
        raise SettingsError(f"{path}: the top level must be a table (TOML) or an object (JSON)")
    if table and isinstance(data.get(table), dict):
        return data[table]
    return data


def settings_table(cls: type[PartSettings]) -> str:
    """The Markdown table of a part's settings: name, environment variable, type, default, meaning."""
    rows = ["| setting | environment | type | default | meaning |", "|---|---|---|---|---|"]

    def walk(model: type[BaseModel], prefix: list[str]) -> None:
        for name, f in model.model_fields.items():
            ann = f.annotation
            if isinstance(ann, type) and issubclass(ann, BaseModel) and not issubclass(ann, BaseSettings):
                walk(ann, [*prefix, name])
                continue
            path = [*prefix, name]
            env = cls.env_prefix() + "__".join(path).upper()
            default = "(required)" if f.is_required() else _default(f)
            typ = _type_name(ann)
            desc = _md(f.description or "")
            rows.append(f"| `{'.'.join(path)}` | `{env}` | {typ} | {default} | {desc} |")

    walk(cls, [])
    return "\n".join(rows) + "\n"


def _default(f: FieldInfo) -> str:
    v = f.get_default(call_default_factory=True)
    if v is None:
        return "none"
    if isinstance(v, BaseModel):
        v = v.model_dump(mode="json")
    text = json.dumps(v, default=str) if not isinstance(v, str | Path) else str(v)
    return f"`{text}`".replace("|", "\\|")  # inside a code span, < and > stay as they are


def _type_name(ann: Any) -> str:
    name = getattr(ann, "__name__", None) if isinstance(ann, type) else None
    text = name or re.sub(r"\b(?:[A-Za-z_]\w*\.)+(\w+)", r"\1", str(ann))  # typing.X, pkg.mod.Model -> the name
    return _md(text)


def _md(text: str) -> str:
    """Text safe in a Markdown table cell."""
    return text.replace("|", "\\|").replace("<", "&lt;").replace(">", "&gt;").replace("\n", " ")
