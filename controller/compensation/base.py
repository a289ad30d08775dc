"""The one plug-in boundary for phase-lag compensators.

A compensator turns the target displacement ``u_c(n)`` of a control sub-step and the latest measured
displacement ``u_m(n)`` into the command displacement ``u_ctrl(n)`` sent to the displacement
controller. It is a discrete-time object with a fixed ``dt_s`` (python-control style), validated in
the constructor, O(1) in time and memory per :meth:`Compensator.step`, and :meth:`Compensator.reset`
returns it to initial rest (scipy.signal filter-state contract): after ``reset()`` the same input
sequence gives bit-identical outputs.

Parameters of every compensator are declared once, as a frozen dataclass ``Params`` whose fields use
:func:`rths_common.tomlconfig.param` (unit, range, doc). The same declaration validates keyword
arguments, TOML tables and produces ``--help`` text (:func:`controller.compensation.describe`).

Input policy, common to every compensator (documented in docs/compensators.md):

* a non-finite ``target_m`` is replaced by the last finite target (initially 0): the loop's safety
  layer is responsible for aborting on it; the compensator only guarantees a finite output;
* a non-finite ``measured_m`` is treated as a missing sample: the last finite measurement is held and
  adaptive compensators skip the adaptation that would use it;
* the returned command is always finite.
"""
from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from typing import Any, ClassVar

from rths_common.errors import ConfigError
from rths_common.tomlconfig import from_mapping


@dataclasses.dataclass(frozen=True)
class NoParams:
    """A compensator without parameters."""


class Compensator(ABC):
    """Base class: target and measurement in, command displacement out.

    Parameters
    ----------
    dt_s:
        Control sub-step in s (the period at which :meth:`step` is called), > 0 and finite.
    **params:
        Compensator parameters, the fields of the class's ``Params`` dataclass. Unknown names or
        values outside their range raise :class:`~rths_common.errors.ConfigError` naming the
        parameter and its allowed range.
    """

    #: Registry name (``"osi"``, ``"polynomial"``...).
    name: ClassVar[str] = ""
    #: Frozen dataclass declaring the parameters with :func:`rths_common.tomlconfig.param`.
    Params: ClassVar[type] = NoParams
    #: The fixed diagnostic keys, in order (one telemetry column each).
    DIAGNOSTIC_KEYS: ClassVar[tuple[str, ...]] = ("delta_u_m", "healthy")
    def stale_cycles_passed(self) -> int | None:
        """How the loop passes a cycle without a new feedback frame (real time, or injected late
        feedback): None (default) repeats the last measured value, always; an integer N repeats it
        for the first N such cycles in a row and passes ``measured_m = NaN`` (the measurement of this
        sample is missing) from the (N+1)-th on. For compensators that identify from the timing of
        the residual (OSI): a run of repeated samples is a feedback outage they would learn a false
        lag from. Read once, when the loop is built."""
        return None

    def __init__(self, dt_s: float, **params: Any) -> None:
        if isinstance(dt_s, bool) or not isinstance(dt_s, (int, float)) or not math.isfinite(dt_s) \
                or not dt_s > 0:
            raise ConfigError(f"expected dt_s > 0 s (finite), got {dt_s!r}", key="dt_s",
                              source=f"compensator '{self.name}'")
        self.dt_s = float(dt_s)
        self.params = from_mapping(self.Params, params, source=f"compensator '{self.name}'")

    @abstractmethod
    def reset(self) -> None:
        """Return to initial rest (all histories zero, adaptive parameters at their initial values)."""

    @abstractmethod
    def step(self, target_m: float, measured_m: float) -> float:
        """Advance one sub-step and return the command displacement ``u_ctrl(n)`` in m (finite)."""

    @abstractmethod
    def diagnostics(self) -> dict[str, float]:
        """Per-cycle telemetry: a dict with exactly :attr:`DIAGNOSTIC_KEYS`, all finite floats."""


class _InputGuard:
    """Replace non-finite inputs by the last finite value (the common input policy above)."""

    __slots__ = ("target_m", "measured_m", "nan_inputs")

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.target_m = 0.0
        self.measured_m = 0.0
        self.nan_inputs = 0

    def target(self, value: float) -> float:
        value = float(value)
        if math.isfinite(value):
            self.target_m = value
            return value
        self.nan_inputs += 1
        return self.target_m

    def measured(self, value: float) -> tuple[float, bool]:
        """(value to use, whether the sample was valid)."""
        value = float(value)
        if math.isfinite(value):
            self.measured_m = value
            return value, True
        self.nan_inputs += 1
        return self.measured_m, False


def finite_or(value: float, fallback: float) -> float:
    """``value`` if finite else ``fallback`` (the last line of defence before a command leaves)."""
    return value if math.isfinite(value) else fallback
