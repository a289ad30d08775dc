"""TOML files into frozen dataclasses, with errors that name the key, the file and the allowed values.

Used by both programs (rig configuration, test definitions). A configuration class is a frozen
dataclass whose fields are declared with :func:`param` (a scalar with unit and range) or hold a nested
configuration dataclass (a TOML table). Loading is strict:

* an unknown key is an error that names the key, the file and the keys allowed there, with a
  "did you mean" for near misses (``mass = 80`` -> ``did you mean 'mass_kg'?``: keys carry their unit);
* a value of the wrong type or outside its range is an error that names the range;
* a class may define ``validate(self)`` for cross-field rules (raise :class:`ConfigError` with ``key``).

Example
-------
>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class Cyl:
...     mass_kg: float = param(80.0, unit="kg", gt=0)
>>> from_mapping(Cyl, {"mass_kg": 12}, source="rig.toml").mass_kg
12.0
"""
from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Mapping

from rths_common.errors import ConfigError

_META = "rths"


def param(default: Any = dataclasses.MISSING, *, unit: str | None = None, gt: float | None = None,
          ge: float | None = None, lt: float | None = None, le: float | None = None,
          choices: typing.Sequence[Any] | None = None, doc: str = "",
          default_factory: Any = dataclasses.MISSING) -> Any:
    """A configuration field with its unit, bounds and allowed values (checked at load time)."""
    meta = {_META: {"unit": unit, "gt": gt, "ge": ge, "lt": lt, "le": le,
                    "choices": tuple(choices) if choices is not None else None, "doc": doc}}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a missing or malformed file is a :class:`ConfigError` naming it."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as err:
        raise ConfigError("file not found", source=str(path)) from err
    except IsADirectoryError as err:
        raise ConfigError("is a directory, expected a TOML file", source=str(path)) from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"malformed TOML: {err}", source=str(path)) from err
    except UnicodeDecodeError as err:
        raise ConfigError(f"not UTF-8 text: {err}", source=str(path)) from err


def _is_config_class(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _describe_range(meta: Mapping[str, Any]) -> str:
    parts = []
    if meta.get("gt") is not None:
        parts.append(f"> {meta['gt']:g}")
    if meta.get("ge") is not None:
        parts.append(f">= {meta['ge']:g}")
    if meta.get("lt") is not None:
        parts.append(f"< {meta['lt']:g}")
    if meta.get("le") is not None:
        parts.append(f"<= {meta['le']:g}")
    return " and ".join(parts)


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Coerce a TOML value to the annotated type (int -> float allowed; nothing else is guessed)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        errors = []
        for arg in args:
            try:
                return _coerce(value, arg, key)
            except ConfigError as err:
                errors.append(err.message)
        raise ConfigError("; ".join(errors), key=key)
    if origin in (tuple, list):
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"expected a list, got {type(value).__name__} {value!r}", key=key)
        item_tp = args[0] if args else Any
        return tuple(_coerce(v, item_tp, f"{key}[{i}]") for i, v in enumerate(value))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"expected a number, got {type(value).__name__} {value!r}", key=key)
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"expected a finite number, got {value!r}", key=key)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"expected an integer, got {type(value).__name__} {value!r}", key=key)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"expected true or false, got {value!r}", key=key)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"expected a string, got {type(value).__name__} {value!r}", key=key)
        return value
    if tp is dict or origin is dict:  # a free-form table ([target], [hybrid], params): a table, at least
        if not isinstance(value, Mapping):
            raise ConfigError(f"expected a table, got {type(value).__name__} {value!r}", key=key)
        return dict(value)
    return value  # Any: passed through


def _check_meta(value: Any, meta: Mapping[str, Any], key: str) -> None:
    if value is None:
        return
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        allowed = ", ".join(repr(c) for c in choices)
        raise ConfigError(f"expected one of {allowed}, got {value!r}", key=key)
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            continue
        bad = ((meta.get("gt") is not None and not v > meta["gt"])
               or (meta.get("ge") is not None and not v >= meta["ge"])
               or (meta.get("lt") is not None and not v < meta["lt"])
               or (meta.get("le") is not None and not v <= meta["le"]))
        if bad:
            unit = f" {meta['unit']}" if meta.get("unit") else ""
            raise ConfigError(f"expected {key.rsplit('.', 1)[-1]} {_describe_range(meta)}{unit}, "
                              f"got {v!r}", key=key)


def from_mapping(cls: type, data: Mapping[str, Any] | None, *, source: str = "<config>",
                 prefix: str = "") -> Any:
    """Build the configuration dataclass ``cls`` from a mapping (a parsed TOML table).

    Missing keys take the field default; a field without default is required.
    """
    data = dict(data or {})
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    if unknown:
        key = unknown[0]
        full = f"{prefix}.{key}" if prefix else key
        close = difflib.get_close_matches(key, list(fields), n=1, cutoff=0.5)
        hint = f"; did you mean '{close[0]}'? (keys carry their unit)" if close else ""
        allowed = ", ".join(sorted(fields))
        raise ConfigError(f"unknown key{hint}; allowed here: {allowed}", source=source, key=full)
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        full = f"{prefix}.{name}" if prefix else name
        tp = hints[name]
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                if _is_config_class(tp):
                    kwargs[name] = from_mapping(tp, {}, source=source, prefix=full)
                    continue
                raise ConfigError("required key is missing", source=source, key=full)
            continue
        value = data[name]
        if _is_config_class(tp):
            if not isinstance(value, Mapping):
                raise ConfigError(f"expected a table [{full}], got {value!r}", source=source, key=full)
            kwargs[name] = from_mapping(tp, value, source=source, prefix=full)
            continue
        try:
            value = _coerce(value, tp, full)
            _check_meta(value, f.metadata.get(_META, {}), full)
        except ConfigError as err:
            raise err.located(source=source) from None
        kwargs[name] = value
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ConfigError as err:
            raise err.located(source=source, key_prefix=prefix or None) from None
    return obj


def check_defaults(cls: type) -> None:
    """Validate a class's own defaults with the same rules (used by tests on every config class)."""
    from_mapping(cls, {}, source=f"defaults of {cls.__name__}")


def load(cls: type, path: str | Path, *, overrides: Mapping[str, Any] | None = None) -> Any:
    """Load ``cls`` from a TOML file, with optional dotted-key overrides (CLI > env > file)."""
    data = load_toml(path)
    for dotted, value in (overrides or {}).items():
        set_dotted(data, dotted, value)
    return from_mapping(cls, data, source=str(path))


def set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    """Set ``a.b.c = value`` in a nested dict, creating tables on the way."""
    node = data
    parts = dotted.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"'{part}' is a value, not a table", key=dotted)
    node[parts[-1]] = value


def to_mapping(obj: Any) -> dict[str, Any]:
    """The plain-dict form of a configuration dataclass (for the resolved config in a run folder)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = to_mapping(value)
        elif isinstance(value, tuple):
            out[f.name] = list(value)
        elif value is not None:  # TOML has no null: an unset optional is simply left out
            out[f.name] = value
    return out


def dumps(obj_or_mapping: Any) -> str:
    """TOML text of a configuration dataclass or mapping."""
    import tomli_w

    data = to_mapping(obj_or_mapping) if dataclasses.is_dataclass(obj_or_mapping) else obj_or_mapping
    return tomli_w.dumps(data)


def describe(cls: type, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(key, unit, allowed range, doc) for every scalar key: the source of config docs and --help."""
    rows = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        full = f"{prefix}.{f.name}" if prefix else f.name
        if _is_config_class(hints[f.name]):
            rows.extend(describe(hints[f.name], full))
            continue
        meta = f.metadata.get(_META, {})
        allowed = _describe_range(meta)
        if meta.get("choices"):
            allowed = "one of " + ", ".join(map(str, meta["choices"]))
        rows.append((full, meta.get("unit") or "", allowed, meta.get("doc", "")))
    return rows
