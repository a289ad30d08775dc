"""Range checks for component parameter dataclasses (shared by the component constructors)."""
from __future__ import annotations

from typing import Any

from rths_common import tomlconfig


def validated(params: Any, expected_type: type, section: str) -> Any:
    """Return ``params`` after checking every field against its declared range and ``validate()``.

    A component built in code (not from a TOML file) gets the same checks as a loaded one, by a
    round trip through :func:`rths_common.tomlconfig.from_mapping`. Errors name ``section.key``.
    """
    if not isinstance(params, expected_type):
        raise TypeError(f"expected {expected_type.__name__}, got {type(params).__name__}")
    tomlconfig.from_mapping(expected_type, tomlconfig.to_mapping(params), source="component parameters",
                            prefix=section)
    return params
