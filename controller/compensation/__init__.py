"""Phase-lag compensators behind one interface and one name registry.

>>> from controller.compensation import create
>>> comp = create("osi", 1e-3, {"k_lag": 16, "n_u": 6})
>>> u_ctrl = comp.step(0.0, 0.0)

``REGISTRY`` maps a name to its class (python-can's ``BACKENDS`` idea); :func:`create` builds one
from a config mapping; :func:`describe` lists each compensator's parameters for ``--help``.
"""
from __future__ import annotations

from typing import Any, Mapping

from controller.compensation.ats import AdaptiveTimeSeries
from controller.compensation.base import Compensator
from controller.compensation.inverse import AdaptiveInverseCompensation, InverseCompensation
from controller.compensation.model_based import ModelBasedFeedforward, fit_three_pole_model, three_pole_frf
from controller.compensation.none import NoCompensation
from controller.compensation.osi import OnlineSystemIdentification
from controller.compensation.polynomial import PolynomialExtrapolation
from rths_common.errors import ConfigError
from rths_common.tomlconfig import describe as _describe_config

REGISTRY: dict[str, type[Compensator]] = {
    cls.name: cls
    for cls in (NoCompensation, OnlineSystemIdentification, PolynomialExtrapolation,
                InverseCompensation, AdaptiveInverseCompensation, AdaptiveTimeSeries,
                ModelBasedFeedforward)
}


def create(name: str, dt_s: float, params: Mapping[str, Any] | None = None) -> Compensator:
    """The compensator registered as ``name``, with sub-step ``dt_s`` and ``params``.

    Raises :class:`~rths_common.errors.ConfigError` for an unknown name (listing the registered
    ones), an unknown parameter (listing the allowed ones) or a value out of range.
    """
    try:
        cls = REGISTRY[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown compensator {name!r}; registered: "
                          f"{', '.join(sorted(REGISTRY))}", key="compensator") from None
    return cls(dt_s, **dict(params or {}))


def describe(name: str) -> list[dict[str, Any]]:
    """Parameters of compensator ``name``: dicts with key, default, unit, allowed range and doc."""
    if name not in REGISTRY:
        raise ConfigError(f"unknown compensator {name!r}; registered: "
                          f"{', '.join(sorted(REGISTRY))}", key="compensator")
    cls = REGISTRY[name]
    defaults = cls.Params()
    return [{"key": key, "default": getattr(defaults, key), "unit": unit, "allowed": allowed,
             "doc": doc} for key, unit, allowed, doc in _describe_config(cls.Params)]


def help_text() -> str:
    """Human-readable list of every compensator and its parameters (for ``--help``)."""
    lines = []
    for name in sorted(REGISTRY):
        cls = REGISTRY[name]
        summary = " ".join((cls.__doc__ or "").strip().split("\n\n")[0].split())
        lines.append(f"{name}: {summary}")
        for row in describe(name):
            unit = f" {row['unit']}" if row["unit"] else ""
            allowed = f" [{row['allowed']}]" if row["allowed"] else ""
            lines.append(f"    {row['key']} = {row['default']!r}{unit}{allowed}  {row['doc']}")
    return "\n".join(lines)


__all__ = ["Compensator", "REGISTRY", "create", "describe", "help_text", "fit_three_pole_model",
           "three_pole_frf",
           "NoCompensation", "OnlineSystemIdentification", "PolynomialExtrapolation",
           "InverseCompensation", "AdaptiveInverseCompensation", "AdaptiveTimeSeries",
           "ModelBasedFeedforward"]
