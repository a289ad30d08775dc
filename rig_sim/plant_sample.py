"""What every plant of the rig hands the node: one sample, and how a held duration becomes whole steps."""
from __future__ import annotations

from typing import NamedTuple

__all__ = ["PlantSample", "steps_for"]

# Steps are counted as integers; a duration is converted with this tolerance so that 1e-3 s at
# 1e-4 s gives exactly 10 steps despite binary rounding.
_STEP_EPS = 1.0e-9


class PlantSample(NamedTuple):
    """One sample of the plant, taken at the end of the last ``advance``.

    ``disp_m`` and ``force_n`` are what the transducer chains deliver (filtered, noisy, quantized);
    the other fields are true model states. For the benchmark plant, ``p_a_pa``/``p_b_pa`` are the
    actuator force expressed as a load pressure on the configured piston area about mid-pressure,
    and ``spool_norm``/``current_a`` are 0 (not modelled).
    """

    disp_m: float
    force_n: float
    true_disp_m: float
    vel_m_per_s: float
    p_a_pa: float
    p_b_pa: float
    supply_pa: float
    spool_norm: float
    current_a: float
    time_s: float


def steps_for(carry_s: float, dt_s: float) -> int:
    return int(carry_s / dt_s + _STEP_EPS)
