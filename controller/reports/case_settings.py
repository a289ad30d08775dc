"""What differs between the cases of a comparison: compensator, loop options and every compensator
parameter whose value is not the same in all of them, with what the parameter does.

The values are what each run used: the parameters its resolved ``config.toml`` gives, the registered
default where it gives none. What a parameter does is its own documentation (the ``doc`` of its
:func:`rths_common.tomlconfig.param`), so this table cannot drift from the code. Used by the
comparison report (``rths demo``: uncompensated, OSI as published, OSI with the identification
delay).
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

__all__ = ["differing_settings"]

#: the table's value for a key a run does not have (another compensator, no such option)
ABSENT = "–"


def _loop(cfg: Mapping[str, Any]) -> str:
    control = cfg.get("control", {}) or {}
    law = str(control.get("law", "?"))
    dp = control.get("delta_p", {}) or {}
    return law + (" + delta-P compensation" if dp.get("enabled") else "")


def _resolved_params(name: str, given: Mapping[str, Any]) -> dict[str, Any] | None:
    """Every parameter of compensator ``name``: the given ones over the registered defaults (None:
    not a registered compensator)."""
    from controller.compensation import REGISTRY, describe

    if name not in REGISTRY:
        return None
    values = {row["key"]: row["default"] for row in describe(name)}
    for key, value in given.items():
        values["forgetting_factor" if (name == "osi" and key == "lambda") else key] = value
    return values


def differing_settings(configs: Sequence[Mapping[str, Any]]) -> list[list[Any]]:
    """Rows ``[setting, value in case 1, ..., value in case N, what it does]``.

    ``configs`` are the runs' resolved test definitions (their ``config.toml`` as dicts). The first
    rows are the compensator and the control loop (always shown); then one row per compensator
    parameter whose value differs between the runs that use that compensator (a run with another
    compensator shows ``–``), in the order the compensator declares them.
    """
    from controller.compensation import describe

    names = [str((c.get("compensation", {}) or {}).get("name", "none")) for c in configs]
    rows: list[list[Any]] = [
        ["compensator", *names, "the registered compensator the case runs (controller/compensation)"],
        ["control loop", *[_loop(c) for c in configs], "the displacement law and its options (the same "
                                                        "in every case unless this row says otherwise)"],
    ]
    resolved = [_resolved_params(n, (c.get("compensation", {}) or {}).get("params", {}) or {})
                for n, c in zip(names, configs)]
    for name in dict.fromkeys(names):
        if name == "none" or all(r is None for r, n in zip(resolved, names) if n == name):
            continue
        for row in describe(name):
            key = row["key"]
            values = [r[key] if (n == name and r is not None) else ABSENT for r, n in zip(resolved, names)]
            used = [v for v, n in zip(values, names) if n == name]
            if len(used) > 1 and any(v != used[0] for v in used):
                unit = f" ({row['unit']})" if row["unit"] else ""
                rows.append([f"{name}.{key}{unit}", *values, row["doc"]])
    return rows
