"""JSON that every reader can parse: strict JSON has no NaN or infinity, so they become ``null``.

Used by the data layer (run folder, events, sweep and comparison files) and by the command lines'
``--json`` output alike; it imports nothing but the standard library.
"""
from __future__ import annotations

import math
from typing import Any

__all__ = ["sanitize"]


def sanitize(data: Any) -> Any:
    """``data`` with every non-finite float replaced by None (recursively through dicts, lists, tuples;
    dict keys become strings)."""
    if isinstance(data, float):
        return data if math.isfinite(data) else None
    if isinstance(data, dict):
        return {str(k): sanitize(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [sanitize(v) for v in data]
    return data
