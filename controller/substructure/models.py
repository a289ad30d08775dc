"""Linear MDOF shear-building models and their partition into numerical and experimental parts.

A model is ``M ẍ + C ẋ + K x = −M ι ẍ_g`` in floor displacements relative to the ground (``ι`` a
vector of ones). The experimental substructure (the specimen) is a spring–dashpot–mass fraction of
one DOF, as in the vRTHS benchmark (Silva et al. 2020; ``rths_literature.md`` §1.4)::

    M_N = M − M_E,   C_N = C − C_E,   K_N = K − K_E,     (M_E = m_e e_d e_dᵀ, etc.)
    M_N ẍ + C_N ẋ + K_N x = −M ι ẍ_g − e_d f_meas,      f_meas = m_e ẍ_d + c_e ẋ_d + k_e x_d

so the numerical substructure carries the ground inertia of the whole structure and the measured
specimen force closes the loop. This module is a pure core (no I/O).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.linalg

from rths_common.errors import ConfigError
from rths_common.tomlconfig import param

__all__ = [
    "LinearModel", "Specimen", "PartitionedModel", "shear_stiffness", "rayleigh_damping",
    "modal_damping", "natural_frequencies_hz", "partition", "vrths_benchmark_case",
    "sdof_instability_case_b", "SpecimenConfig", "StructureConfig", "build_model",
    "VRTHS_STIFFNESS_N_PER_M",
]

#: Case_1..4 stiffness matrix of the vRTHS benchmark reference frame (N/m), rths_literature.md §1.4.
VRTHS_STIFFNESS_N_PER_M = 1e7 * np.array([[2.6055, -2.3134, 0.5937],
                                          [-2.3134, 3.2561, -1.4420],
                                          [0.5937, -1.4420, 0.9267]])
_VRTHS_CASES = {1: (1000.0, 0.05), 2: (1100.0, 0.04), 3: (1300.0, 0.03), 4: (1000.0, 0.03)}


def _as_matrix(value, n: int | None, name: str) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.ndim == 1 and name == "mass":
        arr = np.diag(arr)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise ConfigError(f"expected {name} to be a square matrix, got shape {arr.shape}", key=name)
    if n is not None and arr.shape[0] != n:
        raise ConfigError(f"expected {name} of size {n}x{n}, got {arr.shape}", key=name)
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"expected finite {name} entries, got {arr!r}", key=name)
    if not np.allclose(arr, arr.T, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(arr).max()))):
        raise ConfigError(f"expected a symmetric {name} matrix", key=name)
    return 0.5 * (arr + arr.T)


def _is_pos_def(a: np.ndarray) -> bool:
    try:
        np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        return False
    return True


@dataclass(frozen=True, eq=False)
class LinearModel:
    """Mass, damping and stiffness matrices of a linear structure (SI: kg, N·s/m, N/m).

    ``M`` must be positive definite, ``K`` and ``C`` symmetric positive semi-definite. The arrays are
    copied and made read-only.
    """

    mass_kg: np.ndarray
    damping_n_s_per_m: np.ndarray
    stiffness_n_per_m: np.ndarray

    def __post_init__(self) -> None:
        m = _as_matrix(self.mass_kg, None, "mass")
        n = m.shape[0]
        c = _as_matrix(self.damping_n_s_per_m, n, "damping")
        k = _as_matrix(self.stiffness_n_per_m, n, "stiffness")
        if not _is_pos_def(m):
            raise ConfigError("expected a positive definite mass matrix (every DOF needs mass)",
                              key="mass")
        for arr, name in ((k, "stiffness"), (c, "damping")):
            lam_min = float(np.linalg.eigvalsh(arr).min()) if n else 0.0
            if lam_min < -1e-9 * max(1.0, float(np.abs(arr).max())):
                raise ConfigError(f"expected a positive semi-definite {name} matrix, "
                                  f"smallest eigenvalue {lam_min:.4g}", key=name)
        for arr, name in ((m, "mass_kg"), (c, "damping_n_s_per_m"), (k, "stiffness_n_per_m")):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_dof(self) -> int:
        """Number of degrees of freedom."""
        return int(self.mass_kg.shape[0])

    @property
    def influence(self) -> np.ndarray:
        """Ground-motion influence vector ι (ones: every floor moves with the ground)."""
        return np.ones(self.n_dof)


@dataclass(frozen=True)
class Specimen:
    """The experimental substructure: a spring–dashpot–mass at one DOF.

    Parameters
    ----------
    dof:
        Zero-based DOF index (0 = first floor).
    mass_kg, stiffness_n_per_m, damping_ratio:
        ``m_e``, ``k_e`` and ``ζ_e``; the dashpot is ``c_e = 2 ζ_e √(k_e m_e)``.
    """

    dof: int
    mass_kg: float
    stiffness_n_per_m: float
    damping_ratio: float

    @property
    def damping_n_s_per_m(self) -> float:
        """c_e = 2 ζ_e √(k_e m_e) (114.2 N·s/m for the benchmark specimen)."""
        return 2.0 * self.damping_ratio * math.sqrt(self.stiffness_n_per_m * self.mass_kg)

    def force_n(self, disp_m, vel_m_per_s, acc_m_per_s2):
        """Force the specimen resists with: ``m_e ẍ + c_e ẋ + k_e x`` (arrays or floats)."""
        return (self.mass_kg * acc_m_per_s2 + self.damping_n_s_per_m * vel_m_per_s
                + self.stiffness_n_per_m * disp_m)


@dataclass(frozen=True, eq=False)
class PartitionedModel:
    """A complete structure, its specimen, and the numerical remainder ``(M−M_E, C−C_E, K−K_E)``.

    Build it with :func:`partition`.
    """

    full: LinearModel
    numerical: LinearModel
    specimen: Specimen
    name: str = ""

    @property
    def n_dof(self) -> int:
        return self.full.n_dof


def shear_stiffness(storey_stiffnesses_n_per_m: Sequence[float]) -> np.ndarray:
    """Tridiagonal stiffness matrix of a shear building from storey stiffnesses (ground storey first).

    Notes
    -----
    ``K[i,i] = k_i + k_{i+1}``, ``K[i,i+1] = K[i+1,i] = −k_{i+1}``, ``K[n−1,n−1] = k_{n−1}``.
    """
    k = np.asarray(storey_stiffnesses_n_per_m, dtype=float)
    if k.ndim != 1 or k.size == 0 or np.any(~np.isfinite(k)) or np.any(k <= 0):
        raise ConfigError(f"expected positive storey stiffnesses, got {k.tolist()}",
                          key="storey_stiffnesses_n_per_m")
    n = k.size
    out = np.zeros((n, n))
    for i in range(n):
        out[i, i] += k[i]
        if i > 0:
            out[i - 1, i - 1] += k[i]
            out[i - 1, i] -= k[i]
            out[i, i - 1] -= k[i]
    return out


def _modes(mass: np.ndarray, stiffness: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w2, phi = scipy.linalg.eigh(stiffness, mass)
    return np.sqrt(np.clip(w2, 0.0, None)), phi


def natural_frequencies_hz(mass: np.ndarray, stiffness: np.ndarray) -> np.ndarray:
    """Undamped natural frequencies (Hz), ascending."""
    return _modes(np.asarray(mass, float), np.asarray(stiffness, float))[0] / (2 * math.pi)


def modal_damping(mass: np.ndarray, stiffness: np.ndarray, ratios) -> np.ndarray:
    """Classical damping matrix with the given modal damping ratio(s).

    Notes
    -----
    With mass-normalised modes Φ (Φᵀ M Φ = I) and ω_j, ``C = M Φ diag(2 ζ_j ω_j) Φᵀ M``
    (Chopra, *Dynamics of Structures*, §11.5). ``ratios`` is a scalar (every mode) or one per mode.
    """
    mass = np.asarray(mass, float)
    w, phi = _modes(mass, np.asarray(stiffness, float))
    z = np.broadcast_to(np.asarray(ratios, float), w.shape)
    if np.any(z < 0) or np.any(~np.isfinite(z)):
        raise ConfigError(f"expected damping ratios >= 0, got {np.asarray(ratios).tolist()}",
                          key="damping_ratio")
    c = mass @ phi @ np.diag(2 * z * w) @ phi.T @ mass
    return 0.5 * (c + c.T)


def rayleigh_damping(mass: np.ndarray, stiffness: np.ndarray, modes: tuple[int, int] = (1, 2),
                     ratios: tuple[float, float] = (0.05, 0.05)) -> np.ndarray:
    """Rayleigh damping ``C = a0 M + a1 K`` matching two modal damping ratios.

    Parameters
    ----------
    modes:
        One-based mode numbers i, j (ascending frequency).
    ratios:
        ζ_i, ζ_j.

    Notes
    -----
    ``ζ = a0/(2ω) + a1 ω/2`` at ω_i and ω_j gives ``a1 = 2(ζ_j ω_j − ζ_i ω_i)/(ω_j² − ω_i²)``,
    ``a0 = 2 ζ_i ω_i − a1 ω_i²`` (Chopra §11.4).
    """
    mass = np.asarray(mass, float)
    stiffness = np.asarray(stiffness, float)
    w, _ = _modes(mass, stiffness)
    i, j = modes
    if not (1 <= i <= w.size and 1 <= j <= w.size and i != j):
        raise ConfigError(f"expected two different mode numbers in 1..{w.size}, got {modes}",
                          key="rayleigh_modes")
    wi, wj = w[i - 1], w[j - 1]
    zi, zj = ratios
    a1 = 2 * (zj * wj - zi * wi) / (wj ** 2 - wi ** 2)
    a0 = 2 * zi * wi - a1 * wi ** 2
    return a0 * mass + a1 * stiffness


def partition(full: LinearModel, specimen: Specimen, name: str = "") -> PartitionedModel:
    """Split ``full`` into the specimen and the numerical remainder (literature §1.4).

    Raises
    ------
    ConfigError
        If the DOF is out of range, or the remainder is not a valid model (the specimen would
        take all the mass of its DOF, or more stiffness or damping than the structure has there).
    """
    if not 0 <= specimen.dof < full.n_dof:
        raise ConfigError(f"expected specimen dof in 0..{full.n_dof - 1} (zero-based), "
                          f"got {specimen.dof}", key="specimen.dof")
    for value, key in ((specimen.mass_kg, "mass_kg"), (specimen.stiffness_n_per_m,
                       "stiffness_n_per_m"), (specimen.damping_ratio, "damping_ratio")):
        if not (math.isfinite(value) and value >= 0):
            raise ConfigError(f"expected specimen {key} >= 0, got {value!r}", key=f"specimen.{key}")
    d = specimen.dof
    m, c, k = (np.array(a) for a in (full.mass_kg, full.damping_n_s_per_m,
                                     full.stiffness_n_per_m))
    m[d, d] -= specimen.mass_kg
    c[d, d] -= specimen.damping_n_s_per_m
    k[d, d] -= specimen.stiffness_n_per_m
    try:
        numerical = LinearModel(m, c, k)
    except ConfigError as err:
        raise ConfigError(f"the numerical substructure M-ME, C-CE, K-KE is invalid: {err.message}",
                          key="specimen") from None
    return PartitionedModel(full=full, numerical=numerical, specimen=specimen, name=name)


def vrths_benchmark_case(case: int = 1) -> PartitionedModel:
    """The vRTHS benchmark reference frame and partition (Silva et al. 2020; literature §1.4).

    Three floors, ``M = diag(m)`` with m = 1000/1100/1300/1000 kg and modal damping 5/4/3/3 % for
    cases 1..4, the Case_1 stiffness matrix :data:`VRTHS_STIFFNESS_N_PER_M`, and the specimen
    m_e = 29.13 kg, k_e = 1.19e6 N/m, ζ_e = 0.0097 at DOF 1 (index 0). Case 1 modes are
    3.61/16.00/38.09 Hz.
    """
    if case not in _VRTHS_CASES:
        raise ConfigError(f"expected benchmark case 1..4, got {case!r}", key="case")
    floor_mass_kg, zeta = _VRTHS_CASES[case]
    mass = np.eye(3) * floor_mass_kg
    k = VRTHS_STIFFNESS_N_PER_M
    full = LinearModel(mass, modal_damping(mass, k, zeta), k)
    specimen = Specimen(dof=0, mass_kg=29.13, stiffness_n_per_m=1.19e6, damping_ratio=0.0097)
    return partition(full, specimen, name=f"vrths_case{case}")


def sdof_instability_case_b() -> PartitionedModel:
    """SDOF with a stiff specimen (literature §6, case B): unstable with a 14 ms lag.

    ``m = 1000 kg``, ``f_n = √((k_n+k_e)/m)/2π = 3 Hz``, ``ζ = c/(2 m ω) = 0.02`` and
    ``α = k_e/(k_n+k_e) = 0.5``; the specimen is a pure spring (m_e = c_e = 0), so the loop is
    ``m ẍ + c ẋ + k_n x + k_e x(t−τ) = −m ẍ_g``. Critical delay ≈ c/k_e = 4.24 ms; at τ = 14 ms
    ``ζ_eq = ζ − α ω τ/2 = −0.046`` and the growth rate is ≈ 0.85 1/s.
    """
    m = 1000.0
    w = 2 * math.pi * 3.0
    k_total = m * w * w
    full = LinearModel([[m]], [[2 * 0.02 * m * w]], [[k_total]])
    specimen = Specimen(dof=0, mass_kg=0.0, stiffness_n_per_m=0.5 * k_total, damping_ratio=0.0)
    return partition(full, specimen, name="sdof_case_b")


# ----------------------------------------------------------------------------- configuration

PRESETS = ("vrths_case1", "vrths_case2", "vrths_case3", "vrths_case4", "sdof_case_b", "custom")


@dataclass(frozen=True)
class SpecimenConfig:
    """The specimen (experimental substructure) of a user-defined structure."""

    dof: int = param(1, ge=1, doc="one-based floor the specimen belongs to (1 = first floor)")
    mass_kg: float = param(29.13, unit="kg", ge=0, doc="specimen + moving mass m_e")
    stiffness_n_per_m: float = param(1.19e6, unit="N/m", ge=0, doc="specimen stiffness k_e")
    damping_ratio: float = param(0.0097, ge=0, lt=1, doc="ζ_e; c_e = 2 ζ_e √(k_e m_e)")


@dataclass(frozen=True)
class StructureConfig:
    """The structure of a test: a shipped preset or a user-defined shear building.

    With ``preset = "custom"`` give ``masses_kg`` and either ``storey_stiffnesses_n_per_m`` or a full
    ``stiffness_n_per_m`` matrix; damping is ``modal`` (``damping_ratio`` on every mode) or
    ``rayleigh`` (``rayleigh_modes``/``rayleigh_ratios``). For a preset only ``integrator`` and
    ``integration_step_s`` apply; the other keys must be left out.
    """

    engine: str = param("native", choices=("native", "opensees"),
                        doc="'native' (the models here) or 'opensees' (an openseespy model script)")
    script: str | None = param(None, doc="engine 'opensees': the model script (build(ops), specimen(ops, node, "
                                         "dof); docs/opensees.md), relative to the test file")
    worker: str = param("inline", choices=("inline", "process"),
                        doc="engine 'opensees': integrate in the loop's process ('inline') or in a worker process "
                            "(multi-rate, docs/opensees.md)")
    ready_substep: int | None = param(None, ge=1, doc="engine 'opensees', multi-rate: the sub-step at which the "
                                                      "worker's step is needed (default n_sub)")
    preset: str = param("vrths_case1", choices=PRESETS, doc="shipped structure, or 'custom' (engine 'native')")
    masses_kg: tuple[float, ...] | None = param(None, unit="kg", gt=0, doc="floor masses, floor 1 first")
    storey_stiffnesses_n_per_m: tuple[float, ...] | None = param(
        None, unit="N/m", gt=0, doc="storey stiffnesses, ground storey first (shear building)")
    stiffness_n_per_m: tuple[tuple[float, ...], ...] | None = param(
        None, unit="N/m", doc="full stiffness matrix (instead of storey stiffnesses)")
    damping: str = param("modal", choices=("modal", "rayleigh"), doc="damping model")
    damping_ratio: float = param(0.05, ge=0, lt=1, doc="modal damping ratio (every mode)")
    rayleigh_modes: tuple[int, ...] = param((1, 2), ge=1, doc="two one-based mode numbers")
    rayleigh_ratios: tuple[float, ...] = param((0.05, 0.05), ge=0, lt=1, doc="ζ at those modes")
    specimen: SpecimenConfig = dataclasses.field(default_factory=SpecimenConfig)
    integrator: str = param("cr", choices=("cr", "central_difference"), doc="explicit integrator")
    integration_step_s: float = param(1e-3, unit="s", gt=0, le=0.1,
                                      doc="integration step; an integer multiple of the control period")

    def validate(self) -> None:
        custom_keys = ("masses_kg", "storey_stiffnesses_n_per_m", "stiffness_n_per_m")
        if self.engine == "opensees":
            if not self.script:
                raise ConfigError("engine = 'opensees' needs script = 'model.py' (an openseespy model script)",
                                  key="script")
            for key in custom_keys:
                if getattr(self, key) is not None:
                    raise ConfigError(f"'{key}' applies only to engine 'native' (the OpenSees model script "
                                      f"defines the structure)", key=key)
            return
        for key, default in (("script", None), ("worker", "inline"), ("ready_substep", None)):
            if getattr(self, key) != default:
                raise ConfigError(f"'{key}' applies only with engine = 'opensees'", key=key)
        if self.preset != "custom":
            for key in custom_keys:
                if getattr(self, key) is not None:
                    raise ConfigError(f"'{key}' applies only with preset = 'custom', "
                                      f"got preset = '{self.preset}'", key=key)
            return
        if self.masses_kg is None or len(self.masses_kg) == 0:
            raise ConfigError("preset = 'custom' needs masses_kg", key="masses_kg")
        n = len(self.masses_kg)
        if (self.storey_stiffnesses_n_per_m is None) == (self.stiffness_n_per_m is None):
            raise ConfigError("give exactly one of storey_stiffnesses_n_per_m and stiffness_n_per_m",
                              key="stiffness_n_per_m")
        if self.storey_stiffnesses_n_per_m is not None and len(self.storey_stiffnesses_n_per_m) != n:
            raise ConfigError(f"expected {n} storey stiffnesses (one per mass), "
                              f"got {len(self.storey_stiffnesses_n_per_m)}",
                              key="storey_stiffnesses_n_per_m")
        if self.stiffness_n_per_m is not None and (
                len(self.stiffness_n_per_m) != n or any(len(r) != n for r in self.stiffness_n_per_m)):
            raise ConfigError(f"expected a {n}x{n} stiffness matrix", key="stiffness_n_per_m")
        if self.damping == "rayleigh":
            if len(self.rayleigh_modes) != 2 or len(self.rayleigh_ratios) != 2:
                raise ConfigError("expected two rayleigh_modes and two rayleigh_ratios",
                                  key="rayleigh_modes")
            if max(self.rayleigh_modes) > n or self.rayleigh_modes[0] == self.rayleigh_modes[1]:
                raise ConfigError(f"expected two different mode numbers in 1..{n}, "
                                  f"got {list(self.rayleigh_modes)}", key="rayleigh_modes")
        if self.specimen.dof > n:
            raise ConfigError(f"expected specimen.dof <= {n} (number of floors), "
                              f"got {self.specimen.dof}", key="specimen.dof")
        build_model(self)  # the partition itself must be valid (remainder positive definite)


def build_model(cfg: StructureConfig) -> PartitionedModel:
    """The :class:`PartitionedModel` a :class:`StructureConfig` describes."""
    if cfg.preset.startswith("vrths_case"):
        return vrths_benchmark_case(int(cfg.preset[-1]))
    if cfg.preset == "sdof_case_b":
        return sdof_instability_case_b()
    mass = np.diag(np.asarray(cfg.masses_kg, float))
    if cfg.storey_stiffnesses_n_per_m is not None:
        k = shear_stiffness(cfg.storey_stiffnesses_n_per_m)
    else:
        k = np.asarray(cfg.stiffness_n_per_m, float)
    if cfg.damping == "modal":
        c = modal_damping(mass, k, cfg.damping_ratio)
    else:
        c = rayleigh_damping(mass, k, tuple(cfg.rayleigh_modes), tuple(cfg.rayleigh_ratios))
    try:
        full = LinearModel(mass, c, k)
    except ConfigError as err:
        raise ConfigError(err.message, key=f"stiffness_n_per_m ({err.key})") from None
    if not _is_pos_def(k):
        raise ConfigError("expected a positive definite stiffness matrix (the structure must be "
                          "restrained)", key="stiffness_n_per_m")
    sp = cfg.specimen
    specimen = Specimen(dof=sp.dof - 1, mass_kg=sp.mass_kg, stiffness_n_per_m=sp.stiffness_n_per_m,
                        damping_ratio=sp.damping_ratio)
    return partition(full, specimen, name="custom")
