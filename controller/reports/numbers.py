"""Numbers for people: the percentile summary of a sample and the one text form of a value.

One of each for the whole controller, so that every table, summary line and report says the same
thing the same way: a missing or non-finite value is an en dash (never ``nan``, ``None`` or an empty
cell), and an empty sample has NaN percentiles (a number that says "none", not a crash).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["MISSING", "fmt_number", "fmt_value", "percentiles"]

MISSING = "–"


def fmt_number(value: Any, spec: str = ".2f") -> str:
    """``value`` as text: numbers with ``spec``; None, NaN and ±inf as :data:`MISSING`.

    Booleans are ``yes``/``no``; anything else (a state name, a reason) is ``str(value)``.
    """
    if value is None:
        return MISSING
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (int, float, np.integer, np.floating)):
        return format(value, spec) if math.isfinite(value) else MISSING
    return str(value)


def fmt_value(value: Any, spec: str = ".4g") -> str:
    """A report cell: :func:`fmt_number` for one number, integers exact, lists and tables item by item.

    A list reads ``a, b, c``; a mapping ``key=value; key=value`` (an event's details).
    """
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return str(int(value))
    if isinstance(value, (list, tuple)):
        return ", ".join(fmt_value(x, spec) for x in value)
    if isinstance(value, dict):
        return "; ".join(f"{k}={fmt_value(x, spec)}" for k, x in value.items())
    return fmt_number(value, spec)


def _quantile_pct(key: str) -> float:
    """``"p50"`` -> 50, ``"p99"`` -> 99, ``"p999"`` -> 99.9 (the digits after ``p99`` are decimals)."""
    digits = key[1:]
    if not (key.startswith("p") and digits.isdigit()):
        raise ValueError(f"expected a percentile key like 'p50', 'p99', 'p999', 'max' or 'mean', got {key!r}")
    return float(f"{digits[:2]}.{digits[2:]}") if len(digits) > 2 else float(digits)


def percentiles(values: npt.ArrayLike, keys: Sequence[str] = ("p50", "p99", "max")) -> dict[str, float]:
    """Summary of a sample: ``{"p50": …, "p99": …, "max": …}`` for the given keys.

    Keys are ``pNN`` (``p999`` is the 99.9th percentile), ``max`` and ``mean``. Percentiles are numpy's
    default (linear interpolation). An empty sample gives NaN for every key; non-finite values are
    the caller's to drop (a NaN in the sample makes every percentile NaN, which is what it means).
    """
    v = np.asarray(values, dtype=float).reshape(-1)
    qs = {k: _quantile_pct(k) for k in keys if k not in ("max", "mean")}
    if v.size == 0:
        return {k: math.nan for k in keys}
    p = dict(zip(qs, np.percentile(v, list(qs.values())).tolist())) if qs else {}
    out = {}
    for k in keys:
        out[k] = float(v.max()) if k == "max" else float(v.mean()) if k == "mean" else float(p[k])
    return out
