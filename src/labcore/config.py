"""Configuration in layers: model defaults < TOML file section < environment < CLI flags.

Every part of the lab reads one section of the same ``lab.toml`` (``[plc]``, ``[hmi]``, ...)
into a frozen pydantic model; environment variables such as ``TANKLAB_PLC_PORT`` or
``TANKLAB_PLC_PLANT__TAU_M_S`` override it, and CLI flags override both. A bad value raises
``ConfigInvalid`` naming the field, e.g. ``plc.scan_ms: Input should be greater than 0``.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError
from pydantic_settings import EnvSettingsSource

M = TypeVar("M", bound=BaseModel)


class ConfigInvalid(ValueError):
    """A configuration value that does not validate; ``field`` is its dotted path."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


def _merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


def read_section(path: str | Path | None, section: str) -> dict[str, Any]:
    """The ``[section]`` table of a TOML file ({} without a file)."""
    if path is None:
        return {}
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigInvalid("config", f"cannot read {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigInvalid("config", f"{path} is not valid TOML: {exc}") from exc
    table = data.get(section, {})
    if not isinstance(table, dict):
        raise ConfigInvalid(section, "must be a table")
    return table


def flags(model: type[BaseModel], args: object) -> dict[str, Any]:
    """The CLI flags that set fields of ``model``: every attribute of ``args`` (an argparse
    namespace) named like one of its fields, so that a flag whose dest is the field's name
    cannot be parsed and then dropped. Unset flags are None and leave the field alone."""
    return {k: getattr(args, k) for k in model.model_fields if hasattr(args, k)}


def load(
    model: type[M],
    *,
    section: str,
    path: str | Path | None = None,
    env_prefix: str | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> M:
    """Build ``model`` from its layers; ``overrides`` (CLI flags) may use nested dicts."""
    data = read_section(path, section)
    prefix = env_prefix if env_prefix is not None else f"TANKLAB_{section.upper()}_"
    env = EnvSettingsSource(model, env_prefix=prefix, env_nested_delimiter="__")()  # type: ignore[arg-type]
    data = _merge(data, env)
    data = _merge(data, {k: v for k, v in (overrides or {}).items() if v is not None})
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in (section, *err["loc"]))
        raise ConfigInvalid(field, err["msg"]) from exc
