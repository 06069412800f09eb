"""Typed, validated configuration: the one way configs are built and read (defaults live in code).

Bad values raise :class:`ConfigError` with a one-line message that names the field.
"""

from __future__ import annotations

from pydantic import BaseModel, ValidationError


class ConfigError(ValueError):
    """A configuration value is invalid; the message is one line and names the field."""


def load_config(cls: type[BaseModel], values: dict | None = None) -> BaseModel:
    """Build a config, turning pydantic's multi-line report into a one-line :class:`ConfigError`."""
    try:
        return cls(**(values or {}))
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err.get("loc", ()))
        msg = err.get("msg", "invalid value").removeprefix("Value error, ")
        where = f"{cls.__name__}.{field}" if field else cls.__name__
        raise ConfigError(f"invalid {where}: {msg}") from None


def read_yaml_mapping(path, what: str) -> dict:
    r"""Read a YAML file that must hold a mapping; errors are one-line :class:`ConfigError`\ s.

    Args:
        what: what the mapping should hold, for the message (e.g. "SceneConfig fields").
    """
    from pathlib import Path

    import yaml

    path = Path(path)
    if not path.exists():
        raise ConfigError(f"config file {path} does not exist")
    if path.is_dir():
        raise ConfigError(f"config file {path} is a folder, not a YAML file")
    try:
        values = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {str(exc).splitlines()[0]}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {path} cannot be read: {getattr(exc, 'strerror', None) or exc}") from None
    if not isinstance(values, dict):
        raise ConfigError(f"config file {path} must hold a mapping of {what}")
    return values
