"""Daemon settings from the command line, the environment and a TOML file: the machinery the RSU and OBU share.

Precedence: command-line overrides (``None`` = flag not given) > environment (``<PREFIX>FIELD``, nested with
``__``) > TOML file > defaults. Paths in a TOML file are relative to the file's folder. Every problem becomes one
``<where>: <field>: <reason>`` in a :class:`SettingsError`.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Callable, Mapping, Sequence
from contextvars import ContextVar
from pathlib import Path
from typing import Any, TypeVar

from pydantic import ValidationError
from pydantic_settings import BaseSettings, InitSettingsSource, PydanticBaseSettingsSource
from pydantic_settings import SettingsError as EnvParseError

_S = TypeVar("_S", bound=BaseSettings)

_TOML_DATA: ContextVar[dict[str, Any] | None] = ContextVar("_TOML_DATA", default=None)


class SettingsError(ValueError):
    """Invalid settings: the message has one ``<where>: <field>: <reason>`` per problem, ``; ``-separated."""


class TomlLayeredSettings(BaseSettings):
    """Base of the daemons' settings: init (CLI) > environment > the TOML data being loaded."""

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        toml = _TOML_DATA.get()
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        if toml:
            sources.append(InitSettingsSource(settings_cls, init_kwargs=toml))
        return tuple(sources)


def read_toml(path: Path) -> dict[str, Any]:
    """The TOML file's data; :class:`SettingsError` naming the file when it cannot be read or parsed."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SettingsError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise SettingsError(f"{path}: not UTF-8 text at byte {exc.start}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"{path}: invalid TOML: {exc}") from None


def relative_to(data: dict[str, Any], base: Path, file_fields: Sequence[tuple[str, ...]]) -> dict[str, Any]:
    """Make the path fields named by ``file_fields`` (key paths) relative to ``base`` unless absolute."""
    for path in file_fields:
        holder: Any = data
        for key in path[:-1]:
            holder = holder.get(key) if isinstance(holder, dict) else None
        if isinstance(holder, dict) and isinstance(holder.get(path[-1]), str):
            value = Path(holder[path[-1]]).expanduser()
            holder[path[-1]] = str(value if value.is_absolute() else base / value)
    return data


def prune(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Drop ``None`` values (flags not given) and empty groups, recursively."""
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        if isinstance(value, Mapping):
            sub = prune(value)
            if sub:
                out[key] = sub
        elif value is not None:
            out[key] = value
    return out


def load_layered(
    cls: type[_S],
    config: Path | None,
    overrides: Mapping[str, Any] | None,
    *,
    env_prefix: str,
    file_fields: Sequence[tuple[str, ...]],
    adjust_toml: Callable[[dict[str, Any], Path], dict[str, Any]] | None = None,
) -> _S:
    """Build ``cls`` (a :class:`TomlLayeredSettings`) from the three layers; :class:`SettingsError` on problems."""
    toml: dict[str, Any] = {}
    if config is not None:
        toml = relative_to(read_toml(config), config.parent, file_fields)
        if adjust_toml is not None:
            toml = adjust_toml(toml, config.parent)
    token = _TOML_DATA.set(toml)
    env = sorted(k for k in os.environ if k.upper().startswith(env_prefix))
    try:
        return cls(**prune(overrides or {}))
    except EnvParseError as exc:  # pydantic-settings' own, naming no variable: a list or group not in JSON
        raise SettingsError(
            f"environment {', '.join(env) or env_prefix + '*'}: {exc}: a list or a group of settings in one variable "
            f"is JSON, e.g. {env_prefix}ZENOH__CONNECT='[\"tcp/127.0.0.1:7447\"]'") from None
    except ValidationError as exc:
        where = str(config) if config is not None else "settings"
        if env:
            where += f" (with environment {', '.join(env)})"
        problems = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err.get("loc", ())) or "(root)"
            msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
            problems.append(f"{where}: {loc}: {msg}")
        raise SettingsError("; ".join(problems)) from None
    finally:
        _TOML_DATA.reset(token)
