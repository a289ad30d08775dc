"""Scenario targets for ``rths compare``: the displacement of an SDOF structure under a real record.

A compensator bake-off needs targets that look like what an RTHS test asks of an actuator: the
narrow-band, non-stationary response of a structure to an earthquake. The target kind
``sdof_record`` (a ``[compare.target]`` table of a compare scenario, see ``docs/compare.md``)
is the relative displacement of a linear single-degree-of-freedom oscillator

    ẍ + 2ζω ẋ + ω² x = −ẍ_g(t),      ω = 2π f_n,

under a ground-motion record (default the vendored 1940 El Centro NS), solved exactly for the
piecewise-linear record (:func:`controller.substructure.reference.reference_response`, first-order
hold) directly on the control grid ``k·dt_s``, then scaled so that its peak is ``peak_m`` and
tapered (raised cosine) at both ends. A target at the control rate has no interpolation kinks,
so derivative-based anchors (polynomial order 3, model-based x⃛) are not handicapped by it.

``rths compare`` writes the samples as a two-column file into its output folder and runs the test
with a ``[target] kind = "file"`` table pointing at it, so every run folder's ``config.toml`` is an
ordinary test definition that ``rths run`` repeats.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from controller.config.targets import from_kind_table
from rths_common.errors import ConfigError
from rths_common.tomlconfig import param

__all__ = ["SdofRecordTarget", "SCENARIO_TARGET_KINDS", "scenario_target_from_mapping", "sdof_response_m",
           "sdof_record_samples", "write_two_column"]


@dataclass(frozen=True)
class SdofRecordTarget:
    """``kind = "sdof_record"``: SDOF relative displacement under a record, scaled to a peak."""

    record: str = param("elcentro", doc="'elcentro', a PEER .AT2 file or a two-column file (time s, acc)")
    units: str = param("g", choices=("g", "m/s2", "cm/s2"), doc="acceleration units of a two-column file")
    frequency_hz: float = param(2.0, unit="Hz", gt=0.0, le=50.0, doc="natural frequency f_n")
    damping_ratio: float = param(0.05, ge=0.0, lt=1.0, doc="viscous damping ratio ζ")
    peak_m: float = param(0.015, unit="m", gt=0.0, le=0.09,
                          doc="the response is scaled to this peak |x| (inside the rig's stroke limit)")
    max_duration_s: float | None = param(None, unit="s", gt=0.0,
                                         doc="use only the first max_duration_s of the record (short tests)")
    pad_s: float = param(0.0, unit="s", ge=0.0, le=120.0, doc="free vibration appended after the record")
    taper_s: float = param(1.0, unit="s", ge=0.0, doc="raised-cosine fade in/out")


#: kind name -> configuration class (kinds that ``controller.config.targets`` does not have).
SCENARIO_TARGET_KINDS: dict[str, type] = {"sdof_record": SdofRecordTarget}


def scenario_target_from_mapping(data: Mapping[str, Any], *, source: str = "<config>",
                                 prefix: str = "compare.target") -> SdofRecordTarget:
    """Strictly build a scenario target from its table (``kind`` selects the class)."""
    return from_kind_table(SCENARIO_TARGET_KINDS, data, source=source, prefix=prefix)


def sdof_response_m(ground_acc_m_per_s2: np.ndarray, dt_s: float, frequency_hz: float,
                    damping_ratio: float) -> np.ndarray:
    """Relative displacement of a unit-mass SDOF oscillator under ``ground_acc`` sampled at ``dt_s``.

    Notes
    -----
    ``ẍ + 2ζω ẋ + ω² x = −ẍ_g``, exact for a ground acceleration linear between samples
    (first-order hold; :func:`controller.substructure.reference.reference_response`). Pure.
    """
    from controller.substructure.models import LinearModel
    from controller.substructure.reference import reference_response

    omega = 2.0 * math.pi * frequency_hz
    model = LinearModel(np.array([[1.0]]), np.array([[2.0 * damping_ratio * omega]]), np.array([[omega ** 2]]))
    return reference_response(model, ground_acc_m_per_s2, dt_s).disp_m[:, 0].copy()


def sdof_record_samples(cfg: SdofRecordTarget, dt_s: float, *, base_dir: str | Path | None = None) -> np.ndarray:
    """Target samples at ``t_k = k·dt_s`` [m] for an :class:`SdofRecordTarget` (reads the record).

    The record is resampled to ``dt_s`` (linear, as the reference solution assumes), cut to
    ``max_duration_s`` if given, padded with ``pad_s`` of zeros, the SDOF response computed, scaled to
    ``peak_m`` and tapered.
    """
    from controller.config.targets import apply_taper
    from controller.substructure.ground_motions import load_motion

    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ConfigError(f"expected dt_s > 0 s, got {dt_s!r}", key="dt_s")
    spec: str | Path = cfg.record
    if cfg.record.lower() != "elcentro" and base_dir is not None and not Path(cfg.record).is_absolute():
        spec = Path(base_dir) / cfg.record
    motion = load_motion(spec, units=cfg.units, dt_s=dt_s)
    acc = motion.acc_m_per_s2
    if cfg.max_duration_s is not None:
        acc = acc[: int(round(cfg.max_duration_s / dt_s)) + 1]
    acc = np.concatenate([acc, np.zeros(int(math.ceil(cfg.pad_s / dt_s - 1e-9)))])
    x = sdof_response_m(acc, dt_s, cfg.frequency_hz, cfg.damping_ratio)
    peak = float(np.max(np.abs(x)))
    if not peak > 0:
        raise ConfigError(f"the record {cfg.record!r} gives a zero response", key="record")
    x *= cfg.peak_m / peak
    if 2.0 * cfg.taper_s > (x.size - 1) * dt_s:
        raise ConfigError(f"expected 2·taper_s <= record length {(x.size - 1) * dt_s:g} s, got "
                          f"taper_s = {cfg.taper_s:g}", key="taper_s")
    return apply_taper(x, dt_s, cfg.taper_s)


def write_two_column(path: str | Path, disp_m: np.ndarray, dt_s: float, *, header: str = "") -> Path:
    """Write ``time_s, disp_m`` (the ``file`` target format of :mod:`controller.config.targets`)."""
    path = Path(path)
    t = np.arange(disp_m.size) * dt_s
    lines = [f"# {line}" for line in header.splitlines()] + ["time_s,disp_m"]
    lines += [f"{ti:.6f},{xi:.9e}" for ti, xi in zip(t, disp_m)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
