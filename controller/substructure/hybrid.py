"""The per-step hybrid driver: numerical substructure + explicit integrator + measured force (pure core).

The controller loop runs at the control period ``dt_ctrl_s``; the substructure is integrated every
``n_sub`` control sub-steps (``dt_int_s = n_sub·dt_ctrl_s``, the seed's sub-stepping). Per
integration step i → i+1:

1. the integrator has already predicted ``x_{i+1}`` explicitly (CR or central difference);
2. for sub-steps j = 1..n_sub the loop takes :meth:`HybridSubstructure.next_target_m`,
   ``x_t = x_i,d + (j/n_sub)(x_{i+1},d − x_i,d)`` at the specimen DOF d (linear interpolation);
3. after the n_sub-th target the loop measures the specimen force and calls
   :meth:`HybridSubstructure.complete_step`, which closes the equation of motion
   ``M_N a + C_N v + K_N x = −M ι ẍ_g − e_d f_meas`` at step i+1 and predicts ``x_{i+2}``.

Displacements of every floor of the numerical model, the measured force and the ground input are
stored per integration step in preallocated arrays (for the metrics against the reference).
"""
from __future__ import annotations

import math

import numpy as np

from controller.substructure.ground_motions import GroundMotion, resample
from controller.substructure.integrators import INTEGRATORS, make_integrator
from controller.substructure.models import LinearModel, PartitionedModel, StructureConfig, build_model
from controller.substructure.reference import ReferenceSolution, reference_response
from rths_common.errors import ConfigError

__all__ = ["HybridSubstructure", "substeps_for"]


def substeps_for(dt_int_s: float, dt_ctrl_s: float) -> int:
    """``n_sub = dt_int_s / dt_ctrl_s``, which must be a whole number (within 1e-6)."""
    if not (dt_ctrl_s > 0 and dt_int_s > 0):
        raise ConfigError(f"expected positive steps, got dt_int_s={dt_int_s!r}, dt_ctrl_s={dt_ctrl_s!r}",
                          key="integration_step_s")
    ratio = dt_int_s / dt_ctrl_s
    n_sub = int(round(ratio))
    if n_sub < 1 or abs(ratio - n_sub) > 1e-6 * max(1.0, ratio):
        raise ConfigError(f"expected the integration step to be an integer multiple of the control "
                          f"period {dt_ctrl_s * 1e3:g} ms, got {dt_int_s * 1e3:g} ms (ratio {ratio:.6g})",
                          key="integration_step_s")
    return n_sub


class HybridSubstructure:
    """Numerical substructure of a real-time hybrid test, advanced one integration step at a time.

    Parameters
    ----------
    model:
        The partitioned structure (:func:`controller.substructure.models.partition`).
    motion:
        Ground acceleration; resampled once here to ``dt_int_s`` (linear interpolation).
    dt_ctrl_s:
        Control (sub-)step period.
    n_sub:
        Control sub-steps per integration step (``dt_int_s = n_sub·dt_ctrl_s``).
    integrator:
        ``"cr"`` (Chen–Ricles, unconditionally stable) or ``"central_difference"``. The integrator
        solves the numerical substructure ``(M_N, C_N, K_N)``; CR's parameters and the central
        difference stability limit are computed from the complete structure (see
        :mod:`controller.substructure.integrators`).

    Attributes
    ----------
    n_steps:
        Integration steps in the test (the last state is step ``n_steps``).
    time_s, disp_m, specimen_force_n, ground_acc_m_per_s2:
        Per integration step k = 0..n_steps: time, numerical floor displacements (n_steps+1, n_dof),
        the force fed to :meth:`complete_step`, and the resampled input. Filled as the test goes;
        rows beyond :attr:`step_index` are zero.
    """

    def __init__(self, model: PartitionedModel, motion: GroundMotion, *, dt_ctrl_s: float,
                 n_sub: int = 1, integrator: str = "cr"):
        if not isinstance(model, PartitionedModel):
            raise ConfigError("expected a PartitionedModel (use models.partition)", key="structure")
        if not (isinstance(n_sub, int) and n_sub >= 1):
            raise ConfigError(f"expected n_sub an integer >= 1, got {n_sub!r}", key="n_sub")
        if not (math.isfinite(dt_ctrl_s) and dt_ctrl_s > 0):
            raise ConfigError(f"expected dt_ctrl_s > 0, got {dt_ctrl_s!r}", key="dt_ctrl_s")
        if integrator not in INTEGRATORS:
            allowed = ", ".join(repr(k) for k in INTEGRATORS)
            raise ConfigError(f"expected integrator one of {allowed}, got {integrator!r}",
                              key="integrator")
        self.model = model
        self.dt_ctrl_s = float(dt_ctrl_s)
        self.n_sub = n_sub
        self.dt_int_s = self.dt_ctrl_s * n_sub
        self.dof = model.specimen.dof
        full, num = model.full, model.numerical
        if integrator == "cr":
            design = full
        else:  # numerical mass (specimen inertia arrives as a measured force), complete stiffness
            design = LinearModel(num.mass_kg, full.damping_n_s_per_m, full.stiffness_n_per_m)
        self.integrator = make_integrator(integrator, num, self.dt_int_s, design_model=design)
        self.motion = resample(motion, self.dt_int_s)
        self.ground_acc_m_per_s2 = self.motion.acc_m_per_s2
        self._ground_acc = self.ground_acc_m_per_s2.tolist()  # Python floats for the per-step product
        self.n_steps = self.ground_acc_m_per_s2.size - 1
        if self.n_steps < 1:
            raise ConfigError("the ground motion is shorter than one integration step", key="motion")
        self.n_substeps = self.n_steps * n_sub
        n = model.n_dof
        self._load_shape = -(full.mass_kg @ full.influence)  # p_k = −M ι ẍ_g,k
        self.time_s = np.arange(self.n_steps + 1) * self.dt_int_s
        self.disp_m = np.zeros((self.n_steps + 1, n))
        self.specimen_force_n = np.zeros(self.n_steps + 1)
        self._force = np.zeros(n)
        self.reset()

    @classmethod
    def from_config(cls, cfg: StructureConfig, motion: GroundMotion, *,
                    dt_ctrl_s: float) -> "HybridSubstructure":
        """Build from a test's ``[structure]`` table: model, integrator and integration step."""
        return cls(build_model(cfg), motion, dt_ctrl_s=dt_ctrl_s,
                   n_sub=substeps_for(cfg.integration_step_s, dt_ctrl_s), integrator=cfg.integrator)

    def reference(self) -> ReferenceSolution:
        """The complete structure's exact response to the same input, at the control rate.

        Row ``s`` is at ``s·dt_ctrl_s`` (the time of target ``s``); rows ``::n_sub`` are at the
        integration steps, aligned with :attr:`disp_m`.
        """
        return reference_response(self.model, self.ground_acc_m_per_s2, self.dt_int_s, n_sub=self.n_sub)

    # ------------------------------------------------------------------ lifecycle
    def reset(self) -> None:
        """Back to rest before step 0; step 0 (at rest, force 0) is completed immediately.

        The structure starts at rest with zero specimen force, so the loop feeds forces relative
        to the load cell's at-rest reading (tare it before the test).
        """
        self.integrator.reset()
        self.disp_m[:] = 0.0
        self.specimen_force_n[:] = 0.0
        self.step_index = 0      # last completed integration step
        self._sub = 0            # sub-steps taken in the current integration step
        self._complete(0, 0.0)

    def _complete(self, k: int, measured_force_n: float) -> None:
        force = self._force
        np.multiply(self._load_shape, self._ground_acc[k], out=force)
        d = self.dof
        force[d] = force.item(d) - measured_force_n
        integ = self.integrator
        integ.complete_step(force)
        self.disp_m[k] = integ.disp_m
        self.specimen_force_n[k] = measured_force_n
        self._x0 = integ.disp_m.item(d)
        self._dx = integ.disp_next_m.item(d) - self._x0

    # ------------------------------------------------------------------ per control sub-step
    @property
    def done(self) -> bool:
        """True once step ``n_steps`` is completed (no more targets)."""
        return self.step_index >= self.n_steps

    @property
    def sub_index(self) -> int:
        """Global index of the last target handed out (0 before the first)."""
        return self.step_index * self.n_sub + self._sub

    @property
    def awaiting_force(self) -> bool:
        """True after the last sub-step target of an integration step, until :meth:`complete_step`."""
        return self._sub == self.n_sub

    def target_m(self, sub_index: int) -> float:
        """Target displacement at global sub-step ``sub_index`` of the current integration step.

        Valid for ``step_index·n_sub <= sub_index <= (step_index+1)·n_sub`` (linear interpolation
        between the last completed and the predicted displacement of the specimen DOF).
        """
        j = sub_index - self.step_index * self.n_sub
        if not 0 <= j <= self.n_sub:
            raise IndexError(f"sub-step {sub_index} is outside the current integration step "
                             f"{self.step_index} (sub-steps {self.step_index * self.n_sub}.."
                             f"{(self.step_index + 1) * self.n_sub})")
        return self._x0 + self._dx * (j / self.n_sub)

    def next_target_m(self) -> float:
        """The target for the next control sub-step (call :meth:`complete_step` after every n_sub)."""
        if self._sub >= self.n_sub:
            raise RuntimeError("complete_step(measured_force_n) is due before the next target")
        if self.done:
            raise RuntimeError(f"the test has ended (all {self.n_steps} integration steps done)")
        self._sub += 1
        return self._x0 + self._dx * (self._sub / self.n_sub)

    def complete_step(self, measured_force_n: float) -> None:
        """Feed the specimen force measured at the end of the integration step, and advance.

        Parameters
        ----------
        measured_force_n:
            Force the specimen resists with, at the last target (positive in the direction of
            positive displacement: ``k_e x`` for a spring).
        """
        if self._sub != self.n_sub:
            raise RuntimeError(f"complete_step called after {self._sub} of {self.n_sub} sub-steps")
        k = self.step_index + 1
        self._complete(k, float(measured_force_n))
        self.step_index = k
        self._sub = 0

    # ------------------------------------------------------------------ state
    @property
    def predicted_disp_m(self) -> np.ndarray:
        """Predicted floor displacements at the end of the current integration step (a view)."""
        return self.integrator.disp_next_m
