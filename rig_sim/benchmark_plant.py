"""The vRTHS benchmark plant (Silva et al. 2020): a linear state-space actuator-specimen model.

Same API as :class:`rig_sim.plant.HydraulicPlant` (``reset``, ``advance``, ``sample``,
``set_supply_pressure_pa``). A numerical core: no clocks, files, logging or bus; scipy only in the
constructor.
"""
from __future__ import annotations

import dataclasses
import math
import random

import numpy as np

from rig_sim.config import BenchmarkParams, RigConfig
from rig_sim.plant_sample import PlantSample, steps_for
from rths_common.errors import ConfigError

__all__ = ["BenchmarkPlant", "benchmark_state_space", "benchmark_frequency_response",
           "perturbed_benchmark_params"]


def benchmark_state_space(params: BenchmarkParams) -> tuple[np.ndarray, np.ndarray]:
    """Continuous state space (A, B) of the benchmark plant, state ``[x, ẋ, f, y_v, ẏ_v]``.

    Notes
    -----
    Block structure of Silva et al. (2020) / ``F1_input_file.m`` (literature §1.2–1.3), with the
    reference ``r = g·u``:

    .. math::
        \\ddot y_v + β_1 \\dot y_v + β_2 y_v = a_1β_0 (r − x),\\quad
        \\dot f = −a_3 f + y_v − a_2 \\dot x,\\quad
        m_e \\ddot x + c_e \\dot x + k_e x = f

    Its transfer function ``x/u`` is the published closed form
    ``G_p = g a_1β_0 / [(s²+β_1 s+β_2)((s+a_3)(m_e s²+c_e s+k_e) + a_2 s) + a_1β_0]``, and the state
    ``f`` is the specimen force ``m_e ẍ + c_e ẋ + k_e x``.
    """
    p = params
    m, k = p.mass_kg, p.stiffness_n_per_m
    c = 2.0 * p.damping_ratio * math.sqrt(k * m)
    a = np.array([
        [0.0, 1.0, 0.0, 0.0, 0.0],
        [-k / m, -c / m, 1.0 / m, 0.0, 0.0],
        [0.0, -p.a2_n_per_m, -p.a3_per_s, 1.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 1.0],
        [-p.a1_beta0_n_per_m_s3, 0.0, 0.0, -p.beta2_per_s2, -p.beta1_per_s],
    ])
    b = np.array([0.0, 0.0, 0.0, 0.0, p.a1_beta0_n_per_m_s3 * p.dc_gain])
    return a, b


def benchmark_frequency_response(params: BenchmarkParams, freqs_hz: np.ndarray) -> np.ndarray:
    """Closed-form ``G_p(j2πf)`` of literature §1.2 (displacement per command metre)."""
    p = params
    s = 2j * np.pi * np.asarray(freqs_hz, dtype=float)
    m, k = p.mass_kg, p.stiffness_n_per_m
    c = 2.0 * p.damping_ratio * math.sqrt(k * m)
    den = ((s * s + p.beta1_per_s * s + p.beta2_per_s2)
           * ((s + p.a3_per_s) * (m * s * s + c * s + k) + p.a2_n_per_m * s) + p.a1_beta0_n_per_m_s3)
    return p.dc_gain * p.a1_beta0_n_per_m_s3 / den


def perturbed_benchmark_params(params: BenchmarkParams, seed: int) -> BenchmarkParams:
    """A perturbed benchmark plant: a3, β1, β2, k_e drawn from N(nominal, σ) with ``seed``.

    As the benchmark's perturbed runs (``nom = 1`` in ``F1_input_file.m``). A draw with a
    non-positive value (a3 has σ/μ = 0.39, so about 1 draw in 200) is drawn again, so the plant stays
    physical and stable; the result is a deterministic function of ``seed``.
    """
    rng = np.random.default_rng(seed)
    p = params
    for _ in range(1000):
        a3, b1, b2, ke = (float(v) for v in rng.normal(
            [p.a3_per_s, p.beta1_per_s, p.beta2_per_s2, p.stiffness_n_per_m],
            [p.a3_sigma_per_s, p.beta1_sigma_per_s, p.beta2_sigma_per_s2, p.stiffness_sigma_n_per_m]))
        if a3 > 0 and b1 > 0 and b2 > 0 and ke > 0:
            return dataclasses.replace(p, a3_per_s=a3, beta1_per_s=b1, beta2_per_s2=b2,
                                       stiffness_n_per_m=ke)
    raise ConfigError("could not draw a physical perturbed plant in 1000 draws; check the sigmas",
                      key="benchmark.perturbation_seed")


class BenchmarkPlant:
    """The vRTHS benchmark control plant, exactly discretized (ZOH) at the internal step.

    Parameters
    ----------
    config:
        Rig configuration; ``[benchmark]`` holds the plant, ``benchmark.perturbation_seed`` (if set)
        selects a perturbed parameter set (:func:`perturbed_benchmark_params`).
    seed:
        Seed of the measurement-noise streams.

    Notes
    -----
    Input: the node's valve command in volts, read as a displacement command
    ``u_m = valve_v / command_gain_v_per_m``. With ``u`` held over ``n`` internal steps the state
    advances exactly: ``s ← Φⁿ s + Γ_n u`` (``Φ = e^{A dt}``, ``Γ_n = Σ_{j<n} Φʲ Γ``), cached per ``n``,
    so an advance costs O(1) after the first call with a given ``n`` (at most O(n) otherwise).
    Output: ``disp_m = x + n_x``, ``force_n = f + n_f`` with Gaussian noise of the benchmark
    (0.016 mm and 2.18 N rms by default). The benchmark's ±3.8 V / 18-bit ADC is not modelled:
    its LSB (2.9e-5 V) is far below the noise.

    Supply loss scales the valve input by ``√(p/p_nominal)`` (orifice flow gain ∝ √supply).
    """

    def __init__(self, config: RigConfig, seed: int = 0):
        from scipy.linalg import expm

        if not isinstance(config, RigConfig):
            raise TypeError(f"expected RigConfig, got {type(config).__name__}")
        self.config = config
        self.seed = int(seed)
        p = config.benchmark
        if p.perturbation_seed is not None:
            p = perturbed_benchmark_params(p, p.perturbation_seed)
        self.params = p
        self.dt_s = config.sim.internal_step_s
        a, b = benchmark_state_space(p)
        # Van Loan with diagonal state scaling for conditioning (entries span 1e0..1e13).
        scale = np.array([1.0, 1.0e2, p.stiffness_n_per_m, p.stiffness_n_per_m * 1.0e2,
                          p.stiffness_n_per_m * 1.0e4])
        a_s = a * scale[None, :] / scale[:, None]
        b_s = b / scale
        aug = np.zeros((6, 6))
        aug[:5, :5] = a_s * self.dt_s
        aug[:5, 5] = b_s * self.dt_s
        e = expm(aug)
        phi = e[:5, :5] * scale[:, None] / scale[None, :]
        gam = e[:5, 5] * scale
        self._phi1 = phi
        self._gam1 = gam
        self._cache: dict[int, tuple[tuple[tuple[float, ...], ...], tuple[float, ...]]] = {}
        self._inv_cmd_gain = 1.0 / p.command_gain_v_per_m
        self._nominal_supply_pa = config.cylinder.supply_pressure_pa
        self._p_mid = 0.5 * (config.cylinder.supply_pressure_pa + config.cylinder.return_pressure_pa)
        self._inv_area = 1.0 / config.cylinder.piston_area_m2
        self._sx = p.disp_noise_rms_m
        self._sf = p.force_noise_rms_n
        self.reset()

    def reset(self) -> None:
        """Initial rest, noise streams restarted, nominal supply, time 0."""
        self._s = [0.0] * 5
        self._steps = 0
        self._carry_s = 0.0
        self._supply_pa = self._nominal_supply_pa
        self._supply_factor = 1.0
        self._rng_x = random.Random(f"{self.seed}/disp")
        self._rng_f = random.Random(f"{self.seed}/force")
        self._measure()

    def set_supply_pressure_pa(self, pressure_pa: float) -> None:
        """Change the supply pressure; the input gain scales as √(p/p_nominal)."""
        if not (math.isfinite(pressure_pa) and pressure_pa >= 0.0):
            raise ValueError(f"expected a finite supply pressure >= 0 Pa, got {pressure_pa!r}")
        self._supply_pa = float(pressure_pa)
        self._supply_factor = math.sqrt(min(pressure_pa / self._nominal_supply_pa, 1.0))

    def _matrices(self, n: int) -> tuple[tuple[tuple[float, ...], ...], tuple[float, ...]]:
        got = self._cache.get(n)
        if got is None:
            phi_n = np.linalg.matrix_power(self._phi1, n)
            gam_n = np.zeros(5)
            acc = np.eye(5)
            for _ in range(n):  # Γ_n = Σ Φ^j Γ (O(n) once per distinct n)
                gam_n += acc @ self._gam1
                acc = acc @ self._phi1
            got = (tuple(tuple(float(v) for v in row) for row in phi_n), tuple(float(v) for v in gam_n))
            if len(self._cache) < 64:
                self._cache[n] = got
        return got

    def advance(self, valve_v: float, duration_s: float) -> None:
        """Hold the command and advance whole internal steps covering ``duration_s`` (exact)."""
        if not math.isfinite(valve_v):
            raise ValueError(f"expected a finite valve command in V, got {valve_v!r}")
        if not duration_s >= 0.0:
            raise ValueError(f"expected duration_s >= 0, got {duration_s!r}")
        self._carry_s += duration_s
        n = steps_for(self._carry_s, self.dt_s)
        self._carry_s = max(self._carry_s - n * self.dt_s, 0.0)
        if n:
            phi, gam = self._matrices(n)
            u = valve_v * self._inv_cmd_gain * self._supply_factor
            s = self._s
            self._s = [sum(r[j] * s[j] for j in range(5)) + g * u for r, g in zip(phi, gam)]
            self._steps += n
        self._measure()

    def _measure(self) -> None:
        x, f = self._s[0], self._s[2]
        self._disp_meas = x + (self._rng_x.gauss(0.0, self._sx) if self._sx > 0 else 0.0)
        self._force_meas = f + (self._rng_f.gauss(0.0, self._sf) if self._sf > 0 else 0.0)

    def sample(self) -> PlantSample:
        """The state at the end of the last :meth:`advance` (pure)."""
        s = self._s
        half_dp = 0.5 * s[2] * self._inv_area
        return PlantSample(self._disp_meas, self._force_meas, s[0], s[1], self._p_mid + half_dp,
                           self._p_mid - half_dp, self._supply_pa, 0.0, 0.0, self._steps * self.dt_s)

    @property
    def time_s(self) -> float:
        return self._steps * self.dt_s
