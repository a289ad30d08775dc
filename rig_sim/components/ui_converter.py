"""Voltage-to-current (U/I) converter that drives the servo-valve torque motor.

Pure numerical core: no I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from rig_sim.components._check import validated
from rths_common.tomlconfig import param


@dataclass(frozen=True)
class UIConverterParams:
    """Parameters of the U/I converter (TOML table ``[ui_converter]``)."""

    gain_a_per_v: float = param(1.0e-3, unit="A/V", gt=0, le=1.0,
                                doc="transconductance: coil current per command volt")
    time_constant_s: float = param(2.0e-4, unit="s", gt=0, le=0.1,
                                   doc="first-order lag of the current loop")
    current_limit_a: float = param(10.0e-3, unit="A", gt=0, le=10.0,
                                   doc="output saturation +/- current_limit_a (i_max)")


class UIConverter:
    """First-order current source with output saturation, exactly discretized.

    Parameters
    ----------
    params:
        Converter parameters.
    dt_s:
        Internal step of the plant; the command voltage is held over each step.

    Notes
    -----
    Continuous model (Merritt-type, ``reference/rths_literature.md`` §5.1):

    .. math:: \\tau \\dot i = \\operatorname{sat}_{i_{max}}(K_{ui} u) - i

    The saturation acts on the current demand, so a state that starts inside ``±i_max`` stays
    inside. With the demand ``i*`` held over a step of length ``dt`` the exact update is
    ``i(k+1) = i* + (i(k) − i*) e^{−dt/τ}``; :meth:`step` also returns the mean current over the step,
    ``ī = i* + (i(k) − i*) τ/dt (1 − e^{−dt/τ})``, which the spool model uses as its held input.
    """

    __slots__ = ("params", "dt_s", "_decay", "_mean_weight", "current_a")

    def __init__(self, params: UIConverterParams, dt_s: float):
        self.params = validated(params, UIConverterParams, "ui_converter")
        if not dt_s > 0:
            raise ValueError(f"expected dt_s > 0, got {dt_s!r}")
        self.dt_s = float(dt_s)
        tau = params.time_constant_s
        self._decay = math.exp(-self.dt_s / tau)
        self._mean_weight = tau / self.dt_s * (1.0 - self._decay)
        self.current_a = 0.0

    def reset(self) -> None:
        """Initial rest: zero current."""
        self.current_a = 0.0

    def demand_a(self, valve_v: float) -> float:
        """The saturated current demand ``sat(K_ui·u)`` for a command voltage."""
        i_max = self.params.current_limit_a
        i = self.params.gain_a_per_v * valve_v
        return i_max if i > i_max else (-i_max if i < -i_max else i)

    def step(self, demand_a: float) -> float:
        """Advance one step with the demand held; return the mean current over the step (A)."""
        i0 = self.current_a
        diff = i0 - demand_a
        self.current_a = demand_a + diff * self._decay
        return demand_a + diff * self._mean_weight
