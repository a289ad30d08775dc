"""Explicit time integrators for real-time hybrid simulation (pure core, fixed cost per step).

Both integrators advance ``M a + C v + K x = f`` where ``f`` is the net external force (ground
load minus the measured specimen force). They share one RTHS-shaped contract:

* :attr:`disp_next_m` is the displacement of the next step, known explicitly *before* the force
  at that displacement is measured (the actuator is sent there);
* :meth:`complete_step` takes the force vector at that step (load at that time minus the force
  measured there), completes the state of that step (:attr:`disp_m`, :attr:`vel_m_per_s`,
  :attr:`acc_m_per_s2`) and computes the next :attr:`disp_next_m`.

Every matrix product a step needs is precomputed in the constructor; a step is a handful of
small matrix–vector products into preallocated arrays.
"""
from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import scipy.linalg

from controller.substructure import _cr_kernel
from controller.substructure.models import LinearModel
from rths_common import jit
from rths_common.errors import ConfigError

__all__ = ["CentralDifference", "ChenRicles", "INTEGRATORS", "make_integrator", "max_frequency_rad_s"]


def max_frequency_rad_s(mass_kg: np.ndarray, stiffness_n_per_m: np.ndarray) -> float:
    """Highest undamped natural circular frequency ω_max of ``(M, K)`` (rad/s)."""
    w2 = scipy.linalg.eigh(stiffness_n_per_m, mass_kg, eigvals_only=True)
    return float(math.sqrt(max(float(w2.max()), 0.0)))


class _Explicit:
    name = ""

    def __init__(self, model: LinearModel, dt_s: float):
        if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
            raise ConfigError(f"expected integration dt_s > 0, got {dt_s!r}", key="integration_step_s")
        self.model = model
        self.dt_s = float(dt_s)
        n = model.n_dof
        self.n_dof = n
        self._m_inv = np.linalg.inv(model.mass_kg)
        self.disp_m = np.zeros(n)
        self.vel_m_per_s = np.zeros(n)
        self.acc_m_per_s2 = np.zeros(n)
        self.disp_next_m = np.zeros(n)
        self._tmp = np.zeros(n)
        self._tmp2 = np.zeros(n)
        self.step_index = -1

    def _check_ic(self, value: npt.ArrayLike | None, name: str) -> np.ndarray:
        arr = np.zeros(self.n_dof) if value is None else np.asarray(value, float).reshape(-1)
        if arr.shape != (self.n_dof,) or not np.all(np.isfinite(arr)):
            raise ConfigError(f"expected {self.n_dof} finite values for {name}, got {value!r}", key=name)
        return arr


class ChenRicles(_Explicit):
    """The CR algorithm (Chen & Ricles, J. Struct. Eng. 134(4) 2008 598–606).

    Parameters
    ----------
    model:
        The matrices used in the equilibrium ``M a_{i+1} = f_{i+1} − C v_{i+1} − K x_{i+1}`` (in a
        hybrid test: the numerical substructure; the specimen force is part of ``f``).
    dt_s:
        Integration step Δt.
    design_model:
        The matrices the integration parameters are computed from; Chen & Ricles use the complete
        structure (numerical + the specimen's initial properties). Defaults to ``model``.

    Notes
    -----
    ::

        v_{i+1} = v_i + Δt α1 a_i
        x_{i+1} = x_i + Δt v_i + Δt² α2 a_i
        α1 = α2 = 4 (4M + 2ΔtC + Δt²K)⁻¹ M

    Explicit in displacement and velocity; for a linear system it has the spectral properties of
    the trapezoidal rule (constant average acceleration): unconditionally stable, no numerical
    damping, period elongation ΔT/T ≈ (ωΔt)²/12, numerical frequency ``2 atan(ωΔt/2)/Δt``.

    From ``x_{i+1} = x_i + Δt v_{i+1}`` the velocity variable is the backward difference, half a step
    behind ``v(t_i)``. Starting at rest (a hybrid test) this changes nothing; for a start with
    ``a_0 ≠ 0`` (initial deflection) the first step uses ``v_0' = v_0 + Δt(I/2 − α) a_0`` so that
    ``x_1 = x_0 + Δt v_0 + Δt²/2 a_0`` and the solution stays second order.
    """

    name = "cr"

    def __init__(self, model: LinearModel, dt_s: float, *, design_model: LinearModel | None = None):
        super().__init__(model, dt_s)
        d = design_model or model
        if d.n_dof != model.n_dof:
            raise ConfigError("design_model and model differ in size", key="design_model")
        h = self.dt_s
        alpha = 4.0 * np.linalg.solve(4 * d.mass_kg + 2 * h * d.damping_n_s_per_m
                                      + h * h * d.stiffness_n_per_m, d.mass_kg)
        self._h_alpha = h * alpha          # Δt α1
        self._h2_alpha = h * h * alpha     # Δt² α2
        # the state as rows of one array, so the compiled step takes it as one argument
        self._state = np.zeros((6, self.n_dof))
        (self.disp_m, self.vel_m_per_s, self.acc_m_per_s2, self.disp_next_m, self._vel_next,
         self._vel_start) = self._state
        self._kernel = jit.kernel(_cr_kernel.complete_step, _cr_kernel.SIGNATURE)
        self._kernel_mats = np.array([model.stiffness_n_per_m, model.damping_n_s_per_m, self._m_inv,
                                      self._h_alpha, self._h2_alpha], dtype=float)
        self.reset()

    def reset(self, disp_m: npt.ArrayLike | None = None, vel_m_per_s: npt.ArrayLike | None = None) -> None:
        """Back to the state before step 0: ``disp_next_m = x0`` (default: at rest)."""
        self.disp_next_m[:] = self._check_ic(disp_m, "disp_m")
        self._vel_next[:] = self._check_ic(vel_m_per_s, "vel_m_per_s")
        self.disp_m[:] = self.disp_next_m
        self.vel_m_per_s[:] = self._vel_next
        self.acc_m_per_s2[:] = 0.0
        self.step_index = -1

    def complete_step(self, force_n: np.ndarray) -> None:
        """Take the force at :attr:`disp_next_m`, complete that step, predict the next displacement.

        ``force_n`` (length ``n_dof``) = external load at that time minus the measured restoring
        force vector there. Computes ``a_i = M⁻¹(f_i − C v_i − K x_i)`` and then ``x_{i+1}``, ``v_{i+1}``.
        """
        if self._kernel is not None:
            if not (type(force_n) is np.ndarray and force_n.dtype == np.float64 and force_n.flags.c_contiguous):
                force_n = np.ascontiguousarray(force_n, dtype=float)  # the kernel's signature
            self._kernel(self._kernel_mats, self.dt_s, force_n, self._state, self.step_index < 0)
            self.step_index += 1
            return
        self._complete_step_numpy(force_n)

    def _complete_step_numpy(self, force_n: np.ndarray) -> None:
        """:meth:`complete_step` in numpy (RTHS_JIT=0, no numba): the reference of the compiled kernel."""
        m = self.model
        self.disp_m[:] = self.disp_next_m
        self.vel_m_per_s[:] = self._vel_next
        t = self._tmp
        np.dot(m.stiffness_n_per_m, self.disp_m, out=t)
        np.dot(m.damping_n_s_per_m, self.vel_m_per_s, out=self._tmp2)
        t += self._tmp2
        np.subtract(force_n, t, out=t)
        np.dot(self._m_inv, t, out=self.acc_m_per_s2)
        v = self.vel_m_per_s
        if self.step_index < 0 and np.any(self.acc_m_per_s2):
            # start from non-rest conditions: CR's velocity variable is (x_i − x_{i−1})/Δt, half a
            # step behind v(t_i); v0' = v0 + Δt(I/2 − α) a0 makes x_1 = x0 + Δt v0 + Δt²/2 a0, so
            # the start keeps second order (without it a free vibration from x0 has O(Δt) error).
            v = self._vel_start
            np.dot(self._h_alpha, self.acc_m_per_s2, out=v)
            v *= -1.0
            v += self.vel_m_per_s
            v += (0.5 * self.dt_s) * self.acc_m_per_s2
        # x_{i+1} = x_i + Δt v_i + Δt² α a_i ;  v_{i+1} = v_i + Δt α a_i  (into the preallocated arrays)
        np.dot(self._h2_alpha, self.acc_m_per_s2, out=t)
        np.add(t, self.disp_m, out=self.disp_next_m)
        np.multiply(v, self.dt_s, out=t)
        self.disp_next_m += t
        np.dot(self._h_alpha, self.acc_m_per_s2, out=self._tmp2)
        np.add(v, self._tmp2, out=self._vel_next)
        self.step_index += 1


class CentralDifference(_Explicit):
    """Explicit central difference (Newmark β = 0, γ = ½), conditionally stable.

    Parameters
    ----------
    model:
        Equilibrium matrices (the numerical substructure in a hybrid test).
    dt_s:
        Integration step Δt; must satisfy ``Δt < 2/ω_max``.
    design_model:
        The matrices whose ω_max sets the stability limit. Defaults to ``model``; a hybrid test
        passes the numerical mass with the complete stiffness (the specimen's stiffness acts through
        the measured force, its inertia is not on the integrator's side).

    Raises
    ------
    ConfigError
        ``dt_s ≥ 2/ω_max``: the scheme would diverge. The message names the limit.

    Notes
    -----
    ::

        a_i = (x_{i+1} − 2x_i + x_{i−1})/Δt²,   v_i = (x_{i+1} − x_{i−1})/(2Δt)
        (M/Δt² + C/2Δt) x_{i+1} = f_i − K x_i + (2M/Δt²) x_i − (M/Δt² − C/2Δt) x_{i−1}

    so ``x_{i+1}`` depends only on step-i quantities (explicit in the restoring force). Start:
    ``x_{−1} = x_0 − Δt v_0 + Δt²/2 a_0``. Period shortening ΔT/T ≈ −(ωΔt)²/24; numerical frequency
    ``2 asin(ωΔt/2)/Δt`` (Chopra, *Dynamics of Structures*, §5.3).
    """

    name = "central_difference"

    def __init__(self, model: LinearModel, dt_s: float, *, design_model: LinearModel | None = None):
        super().__init__(model, dt_s)
        d = design_model or model
        w_max = max_frequency_rad_s(d.mass_kg, d.stiffness_n_per_m)
        self.dt_limit_s = 2.0 / w_max if w_max > 0 else math.inf
        if not self.dt_s < self.dt_limit_s:
            raise ConfigError(
                f"central difference is unstable for this structure: expected integration step "
                f"< 2/omega_max = {self.dt_limit_s * 1e3:.4g} ms (f_max = {w_max / (2 * math.pi):.4g} Hz), "
                f"got {self.dt_s * 1e3:.4g} ms; use a smaller step or integrator 'cr'",
                key="integration_step_s")
        h = self.dt_s
        mm, cc, kk = model.mass_kg, model.damping_n_s_per_m, model.stiffness_n_per_m
        keff_inv = np.linalg.inv(mm / h ** 2 + cc / (2 * h))
        self._b = keff_inv
        self._a1 = keff_inv @ (2 * mm / h ** 2 - kk)
        self._a2 = keff_inv @ (mm / h ** 2 - cc / (2 * h))
        self._disp_prev = np.zeros(self.n_dof)
        self._vel0 = np.zeros(self.n_dof)
        self.reset()

    def reset(self, disp_m: npt.ArrayLike | None = None, vel_m_per_s: npt.ArrayLike | None = None) -> None:
        """Back to the state before step 0: ``disp_next_m = x0`` (default: at rest)."""
        self.disp_next_m[:] = self._check_ic(disp_m, "disp_m")
        self._vel0[:] = self._check_ic(vel_m_per_s, "vel_m_per_s")
        self.disp_m[:] = self.disp_next_m
        self.vel_m_per_s[:] = self._vel0
        self.acc_m_per_s2[:] = 0.0
        self.step_index = -1

    def complete_step(self, force_n: np.ndarray) -> None:
        """Take the force at :attr:`disp_next_m`, complete that step, predict the next displacement."""
        h = self.dt_s
        if self.step_index < 0:
            # a_0 from equilibrium, then the fictitious x_{-1}
            m = self.model
            t = self._tmp
            np.dot(m.stiffness_n_per_m, self.disp_next_m, out=t)
            np.dot(m.damping_n_s_per_m, self._vel0, out=self._tmp2)
            t += self._tmp2
            np.subtract(force_n, t, out=t)
            a0 = self._m_inv @ t
            self._disp_prev[:] = self.disp_next_m - h * self._vel0 + 0.5 * h * h * a0
        self.disp_m[:] = self.disp_next_m
        t = self._tmp
        np.dot(self._b, force_n, out=t)
        np.dot(self._a1, self.disp_m, out=self._tmp2)
        t += self._tmp2
        np.dot(self._a2, self._disp_prev, out=self._tmp2)
        t -= self._tmp2
        self.disp_next_m[:] = t
        # state at step i from the centred differences
        np.subtract(self.disp_next_m, self._disp_prev, out=self.vel_m_per_s)
        self.vel_m_per_s *= 1.0 / (2 * h)
        np.subtract(self.disp_next_m, self.disp_m, out=self.acc_m_per_s2)
        self.acc_m_per_s2 -= self.disp_m
        self.acc_m_per_s2 += self._disp_prev
        self.acc_m_per_s2 *= 1.0 / (h * h)
        self._disp_prev[:] = self.disp_m
        self.step_index += 1


INTEGRATORS: dict[str, type[ChenRicles] | type[CentralDifference]] = {"cr": ChenRicles,
                                                                     "central_difference": CentralDifference}


def make_integrator(name: str, model: LinearModel, dt_s: float, *,
                    design_model: LinearModel | None = None) -> ChenRicles | CentralDifference:
    """An integrator by registry name (``"cr"`` or ``"central_difference"``)."""
    try:
        cls = INTEGRATORS[name]
    except KeyError:
        allowed = ", ".join(repr(k) for k in INTEGRATORS)
        raise ConfigError(f"expected integrator one of {allowed}, got {name!r}",
                          key="integrator") from None
    return cls(model, dt_s, design_model=design_model)
