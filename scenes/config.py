"""Typed configuration: dataclasses loaded from YAML/JSON with key validation.

Unknown keys are rejected with a did-you-mean suggestion; wrong types name the key.
Attribute docstrings are not introspectable, so each field may carry
``metadata={"help": ...}`` which the CLI can show.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from scenes.errors import ConfigError, MissingFileError

T = TypeVar("T")


def load_mapping(path: str | Path) -> dict[str, Any]:
    """Read a YAML or JSON mapping from ``path``."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "config file")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        line = f" line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"invalid YAML{line}: {getattr(err, 'problem', err)}.", path=path) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"top level must be a mapping, got {type(data).__name__}.", path=path)
    return data


def _coerce(value: Any, tp: Any, key: str, path: Path | None) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key, path)
            except ConfigError as err:
                errors.append(err)
        raise errors[0] if errors else ConfigError("bad value", key=key, path=path)
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{value!r} is not one of {list(args)}.", key=key, path=path)
        return value
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"expected a mapping, got {value!r}.", key=key, path=path)
        return from_dict(tp, value, path=path, prefix=key + ".")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"expected a list, got {value!r}.", key=key, path=path)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"expected {len(args)} items, got {len(value)}.", key=key, path=path)
            return tuple(_coerce(v, a, f"{key}[{i}]", path) for i, (v, a) in enumerate(zip(value, args, strict=True)))
        inner = args[0] if args else Any
        items = [_coerce(v, inner, f"{key}[{i}]", path) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"expected a mapping, got {value!r}.", key=key, path=path)
        vt = args[1] if len(args) == 2 else Any
        return {str(k): _coerce(v, vt, f"{key}.{k}", path) for k, v in value.items()}
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"expected a number, got {value!r}.", key=key, path=path)
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"expected an integer, got {value!r}.", key=key, path=path)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"expected true or false, got {value!r}.", key=key, path=path)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"expected a string, got {value!r}.", key=key, path=path)
        return value
    if tp is Path:
        if not isinstance(value, (str, Path)):
            raise ConfigError(f"expected a path, got {value!r}.", key=key, path=path)
        return Path(value)
    return value


def from_dict(cls: type[T], data: dict[str, Any], *, path: str | Path | None = None,
              prefix: str = "") -> T:
    """Build dataclass ``cls`` from a mapping, validating keys and types recursively."""
    p = Path(path) if path is not None else None
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            fix = f"did you mean '{prefix}{close[0]}'?" if close else f"valid keys: {', '.join(fields)}"
            raise ConfigError("unknown key.", key=f"{prefix}{key}", path=p, fix=fix)
        kwargs[key] = _coerce(value, hints[key], f"{prefix}{key}", p)
    missing = [n for n, f in fields.items() if n not in kwargs
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError("required key missing.", key=f"{prefix}{missing[0]}", path=p)
    try:
        return cls(**kwargs)
    except ConfigError as err:  # a __post_init__ names keys relative to its own class
        raise err.within(prefix, p, fields) from None
    except (ValueError, TypeError) as err:
        raise ConfigError(str(err), path=p, key=prefix.rstrip(".") or None) from None


def load_config(cls: type[T], path: str | Path, overrides: dict[str, Any] | None = None) -> T:
    """Load dataclass ``cls`` from a YAML/JSON file, with optional top-level overrides."""
    data = load_mapping(path)
    if overrides:
        data.update(overrides)
    return from_dict(cls, data, path=path)


def to_dict(obj: Any) -> dict[str, Any]:
    from scenes.io import to_jsonable

    return to_jsonable(obj)
