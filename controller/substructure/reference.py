"""Reference solution: the complete structure (numerical + specimen) solved exactly (pure core).

The hybrid test integrates the numerical substructure with an explicit integrator and a measured
specimen force; the reference solves the *complete* structure ``M ẍ + C ẋ + K x = −M ι ẍ_g`` for the
same ground acceleration, exactly for a piecewise-linear input, so every run can report how far it
is from the truth (DESIGN §7; the seed uses Duhamel integrals with mode superposition, which is the
same solution for a classically damped structure).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.signal

from controller.substructure.models import LinearModel, PartitionedModel
from rths_common.errors import ConfigError

__all__ = ["ReferenceSolution", "foh_matrices", "reference_response"]


@dataclass(frozen=True, eq=False)
class ReferenceSolution:
    """Response of the complete structure at ``time_s``.

    Attributes
    ----------
    time_s:
        ``k·dt_out_s``, k = 0..N.
    disp_m, vel_m_per_s, acc_m_per_s2:
        Floor displacement, velocity and acceleration relative to the ground, shape (N+1, n_dof).
    specimen_force_n:
        Coupling force at the specimen DOF, ``m_e ẍ_d + c_e ẋ_d + k_e x_d`` (what an ideal load
        cell measures), shape (N+1,). Zeros when solved for a bare :class:`LinearModel`.
    ground_acc_m_per_s2:
        The input at ``time_s``.
    """

    time_s: np.ndarray
    disp_m: np.ndarray
    vel_m_per_s: np.ndarray
    acc_m_per_s2: np.ndarray
    specimen_force_n: np.ndarray
    ground_acc_m_per_s2: np.ndarray


def _state_space(model: LinearModel) -> tuple[np.ndarray, np.ndarray]:
    n = model.n_dof
    m_inv = np.linalg.inv(model.mass_kg)
    a = np.zeros((2 * n, 2 * n))
    a[:n, n:] = np.eye(n)
    a[n:, :n] = -m_inv @ model.stiffness_n_per_m
    a[n:, n:] = -m_inv @ model.damping_n_s_per_m
    b = np.zeros((2 * n, 1))
    b[n:, 0] = -model.influence
    return a, b


def foh_matrices(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact discretization of ``ż = A z + B u`` for ``u`` linear between samples.

    Returns ``(Φ, Γ0, Γ1)`` with ``z_{k+1} = Φ z_k + Γ0 u_k + Γ1 u_{k+1}``.

    Notes
    -----
    With the augmented state ``[z, u, d]``, ``u̇ = d/h``, ``ḋ = 0`` and ``d = u_{k+1} − u_k``::

        expm([[A, B, 0], [0, 0, I/h], [0, 0, 0]] h) = [[Φ, Γ1', Γ2'], [0, I, I], [0, 0, I]]

    so ``z_{k+1} = Φ z_k + Γ1' u_k + Γ2' (u_{k+1} − u_k)``: ``Γ0 = Γ1' − Γ2'``, ``Γ1 = Γ2'``
    (Franklin, Powell & Workman, *Digital Control of Dynamic Systems*, §6.3.2 "triangle hold").
    """
    n, m = b.shape
    e = np.zeros((n + 2 * m, n + 2 * m))
    e[:n, :n] = a
    e[:n, n:n + m] = b
    e[n:n + m, n + m:] = np.eye(m) / dt_s
    f = scipy.linalg.expm(e * dt_s)
    phi = f[:n, :n]
    g1 = f[:n, n:n + m]
    g2 = f[:n, n + m:]
    return phi, g1 - g2, g2


def reference_response(model: PartitionedModel | LinearModel, ground_acc_m_per_s2: np.ndarray,
                       dt_s: float, *, n_sub: int = 1) -> ReferenceSolution:
    """Exact response of the complete structure to a piecewise-linear ground acceleration.

    Parameters
    ----------
    model:
        A :class:`PartitionedModel` (its ``full`` structure is solved and the specimen force is
        reported) or a bare :class:`LinearModel`.
    ground_acc_m_per_s2:
        Ground acceleration at ``k·dt_s`` (the hybrid test's integration grid), linear in between.
    dt_s:
        Its sampling interval.
    n_sub:
        Output ``n_sub`` points per input interval (at ``dt_s/n_sub``, the hybrid test's control
        rate); the input is interpolated linearly, which is the same input, so the result is exact
        on the finer grid too.

    Notes
    -----
    State ``z = [x, ẋ]``, ``A = [[0, I], [−M⁻¹K, −M⁻¹C]]``, ``B = [0, −ι]``. The first-order-hold
    recurrence :func:`foh_matrices` is diagonalised, ``A = V Λ V⁻¹``, ``q = V⁻¹ z``, and each
    (complex) mode ``q_{k+1} = e^{λh} q_k + g0 u_k + g1 u_{k+1}`` is run through
    :func:`scipy.signal.lfilter` (mode superposition, exact up to rounding). A defective or
    ill-conditioned ``V`` (cond > 1e8) falls back to the same recurrence stepped in state space.
    Relative acceleration ``ẍ = −M⁻¹(K x + C ẋ) − ι ẍ_g``.
    """
    if isinstance(model, PartitionedModel):
        full, specimen = model.full, model.specimen
    else:
        full, specimen = model, None
    if not (isinstance(n_sub, int) and n_sub >= 1):
        raise ConfigError(f"expected n_sub an integer >= 1, got {n_sub!r}", key="n_sub")
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ConfigError(f"expected dt_s > 0, got {dt_s!r}", key="dt_s")
    u_coarse = np.asarray(ground_acc_m_per_s2, dtype=float).reshape(-1)
    if u_coarse.size < 1 or not np.all(np.isfinite(u_coarse)):
        raise ConfigError("expected a non-empty, finite ground acceleration", key="ground_acc_m_per_s2")
    h = dt_s / n_sub
    if n_sub > 1:
        t_coarse = np.arange(u_coarse.size) * dt_s
        t_fine = np.arange((u_coarse.size - 1) * n_sub + 1) * h
        u = np.interp(t_fine, t_coarse, u_coarse)
    else:
        u = u_coarse
    n = full.n_dof
    a, b = _state_space(full)
    phi, g0, g1 = foh_matrices(a, b, h)
    lam, v = np.linalg.eig(a)
    z = None
    if np.linalg.cond(v) < 1e8:
        v_inv = np.linalg.inv(v)
        lam_d = np.exp(lam * h)
        b0 = (v_inv @ g0)[:, 0]
        b1 = (v_inv @ g1)[:, 0]
        q = np.empty((lam.size, u.size), dtype=complex)
        for j in range(lam.size):
            # q_k = λd q_{k-1} + b1 u_k + b0 u_{k-1}, at rest: q_0 = 0 -> initial condition -b1 u_0
            q[j] = scipy.signal.lfilter([b1[j], b0[j]], [1.0, -lam_d[j]], u,
                                        zi=[-b1[j] * u[0]])[0]
        z = np.real(v @ q).T
    if z is None:  # pragma: no cover - defective systems are unusual for damped buildings
        z = np.zeros((u.size, 2 * n))
        g0v, g1v = g0[:, 0], g1[:, 0]
        for k in range(u.size - 1):
            z[k + 1] = phi @ z[k] + g0v * u[k] + g1v * u[k + 1]
    disp = np.ascontiguousarray(z[:, :n])
    vel = np.ascontiguousarray(z[:, n:])
    m_inv = np.linalg.inv(full.mass_kg)
    acc = -(disp @ full.stiffness_n_per_m.T + vel @ full.damping_n_s_per_m.T) @ m_inv.T
    acc -= u[:, None] * full.influence[None, :]
    if specimen is not None:
        d = specimen.dof
        force = specimen.force_n(disp[:, d], vel[:, d], acc[:, d])
    else:
        force = np.zeros(u.size)
    return ReferenceSolution(time_s=np.arange(u.size) * h, disp_m=disp, vel_m_per_s=vel,
                             acc_m_per_s2=acc, specimen_force_n=force, ground_acc_m_per_s2=u)
