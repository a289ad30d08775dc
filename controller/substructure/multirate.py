"""Multi-rate driver: the numerical substructure integrates in a worker while the loop keeps its rate.

For models whose integration step costs more than a control period (OpenSees frames with 100+ DOF),
the step ``x_k → x_{k+1}`` is handed to a *stepper* that computes it elsewhere (a worker process,
``controller/runtime/opensees_worker.py``) while the loop takes the ``n_sub`` sub-step targets of
that interval. The result is needed only at sub-step ``r`` (``ready_substep``); before it the targets
are extrapolated, from it on interpolated to the true ``x_{k+1}`` (Nakashima & Masaoka 1999, the
extrapolation–interpolation scheme of real-time substructure tests)::

    x̂_{k+1} = 3x_k − 3x_{k−1} + x_{k−2}                          (quadratic extrapolation)
    j <  r:  x_t(j) = x_k + (j/n_sub)(x̂_{k+1} − x_k)
    j >= r:  x_t(j) = x_t(r−1) + (x_{k+1} − x_t(r−1)) (j−r+1)/(n_sub−r+1)

so the target at the last sub-step is the integrated ``x_{k+1}`` (the measured force closes the step
there), and the stepper has about ``r − 1`` control periods (plus the rest of the cycle that fed the
force) for the step. The schedule is fixed, not "whenever the result comes", so a lockstep run is
deterministic. A result not ready at sub-step r is waited for and counted (:attr:`late_steps`);
``r = 1`` is plain interpolation (the same targets as the single-rate engine). Pure core: the stepper
does the I/O.
"""
from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from controller.substructure.reference import ReferenceSolution
from rths_common.errors import ConfigError

__all__ = ["AsyncStepper", "InlineStepper", "MultiRateSubstructure"]


class AsyncStepper(Protocol):
    """One integration step computed elsewhere: ``submit`` the attach-DOF load, later take ``result``."""

    def reset(self) -> None: ...

    def submit(self, load_n: float) -> None: ...

    def ready(self) -> bool: ...

    def result(self) -> np.ndarray: ...


class MultiRateSubstructure:
    """The hybrid driver's interface (:class:`~controller.substructure.hybrid.HybridSubstructure`) over an
    :class:`AsyncStepper`.

    Parameters
    ----------
    stepper:
        Integrates ``x_k → x_{k+1}`` given the attach-DOF load at step k; returns the floors.
    ground_acc_m_per_s2:
        The input at the integration steps ``k·dt_int_s`` (already resampled).
    dt_ctrl_s, n_sub:
        Control period and sub-steps per integration step.
    n_floors, dof, specimen_mass_kg:
        Floors the stepper returns, the attach DOF's column among them, and ``m_e`` (its ground
        inertia is part of the load).
    ready_substep:
        ``r`` in 1..n_sub (default ``n_sub``: the most time for the step).
    reference:
        Computes the reference solution after the run.
    """

    def __init__(self, stepper: AsyncStepper, ground_acc_m_per_s2: np.ndarray, *, dt_ctrl_s: float, n_sub: int,
                 n_floors: int, dof: int, specimen_mass_kg: float, ready_substep: int | None = None,
                 reference: Callable[[], ReferenceSolution] | None = None):
        r = n_sub if ready_substep is None else int(ready_substep)
        if not 1 <= r <= n_sub:
            raise ConfigError(f"expected ready_substep in 1..n_sub ({n_sub}), got {ready_substep!r}",
                              key="ready_substep")
        self.stepper = stepper
        self.ready_substep = r
        self.dt_ctrl_s = float(dt_ctrl_s)
        self.n_sub = int(n_sub)
        self.dt_int_s = self.dt_ctrl_s * self.n_sub
        self.ground_acc_m_per_s2 = np.asarray(ground_acc_m_per_s2, float)
        self._ground_acc = self.ground_acc_m_per_s2.tolist()
        self.n_steps = self.ground_acc_m_per_s2.size - 1
        if self.n_steps < 1:
            raise ConfigError("the ground motion is shorter than one integration step", key="motion")
        self.n_substeps = self.n_steps * self.n_sub
        self.dof = int(dof)
        self.specimen_mass_kg = float(specimen_mass_kg)
        self._reference = reference
        self.time_s = np.arange(self.n_steps + 1) * self.dt_int_s
        self.disp_m = np.zeros((self.n_steps + 1, n_floors))
        self.specimen_force_n = np.zeros(self.n_steps + 1)
        self._next = np.zeros(n_floors)
        self.reset()

    def reset(self) -> None:
        """Back to rest before step 0; step 0 (at rest, force 0) is submitted at once."""
        self.stepper.reset()
        self.disp_m[:] = 0.0
        self.specimen_force_n[:] = 0.0
        self.late_steps = 0
        self.step_index = 0
        self._sub = 0
        self._hist = [0.0, 0.0]   # x_{k-1}, x_{k-2} at the attach DOF
        self._complete(0, 0.0)

    def _complete(self, k: int, measured_force_n: float) -> None:
        self.specimen_force_n[k] = measured_force_n
        if k > 0:
            self.disp_m[k] = self._next
        self._have_next = False
        if k < self.n_steps:
            self.stepper.submit(-(self.specimen_mass_kg * self._ground_acc[k] + measured_force_n))
        x_k = float(self.disp_m[k, self.dof])
        x1, x2 = self._hist
        self._x0 = x_k
        self._dx_hat = (3.0 * x_k - 3.0 * x1 + x2) - x_k
        self._hist = [x_k, x1]
        self._last = x_k

    @property
    def done(self) -> bool:
        return self.step_index >= self.n_steps

    @property
    def sub_index(self) -> int:
        return self.step_index * self.n_sub + self._sub

    @property
    def awaiting_force(self) -> bool:
        return self._sub == self.n_sub

    def next_target_m(self) -> float:
        """The target of the next sub-step: extrapolated before ``ready_substep``, interpolated from it."""
        if self._sub >= self.n_sub:
            raise RuntimeError("complete_step(measured_force_n) is due before the next target")
        if self.done:
            raise RuntimeError(f"the test has ended (all {self.n_steps} integration steps done)")
        j = self._sub + 1
        self._sub = j
        r = self.ready_substep
        if j < r:
            x = self._x0 + self._dx_hat * (j / self.n_sub)
        else:
            if not self._have_next:
                if not self.stepper.ready():
                    self.late_steps += 1
                self._next[:] = self.stepper.result()
                self._have_next = True
                self._from = self._last
            x_end = float(self._next[self.dof])
            if j == self.n_sub:
                x = x_end  # exactly the integrated step (no rounding of the blend): the force closes it
            else:
                x = self._from + (x_end - self._from) * ((j - r + 1) / (self.n_sub - r + 1))
        self._last = x
        return x

    def complete_step(self, measured_force_n: float) -> None:
        """Feed the force measured at the last target (= the integrated ``x_{k+1}``) and submit the next step."""
        if self._sub != self.n_sub:
            raise RuntimeError(f"complete_step called after {self._sub} of {self.n_sub} sub-steps")
        k = self.step_index + 1
        self._complete(k, float(measured_force_n))
        self.step_index = k
        self._sub = 0

    def reference(self) -> ReferenceSolution:
        """The reference solution (computed by the callable given at construction)."""
        if self._reference is None:
            raise RuntimeError("no reference solution was configured for this substructure")
        return self._reference()


class InlineStepper:
    """An :class:`AsyncStepper` that steps at once, in the caller's thread (tests; the schedule without a worker)."""

    def __init__(self, stepper):
        self._stepper = stepper
        self._result = np.zeros(0)

    def reset(self) -> None:
        self._stepper.reset()

    def submit(self, load_n: float) -> None:
        self._result = np.array(self._stepper.step(load_n))

    def ready(self) -> bool:
        return True

    def result(self) -> np.ndarray:
        return self._result
