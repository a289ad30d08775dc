"""Plants the rig node drives: the servo-hydraulic component model and the vRTHS benchmark plant.

Both have the same small API, called by the rig node once per received command:

``reset()``, ``advance(valve_v, duration_s)`` (command held, whole internal steps, O(steps)),
``sample() -> PlantSample`` and ``set_supply_pressure_pa(p)`` (supply-loss faults).

This module is a numerical core (no clocks, files, logging or bus); scipy is used only in
constructors.
"""
from __future__ import annotations

import dataclasses
import math
import random
from typing import NamedTuple

import numpy as np

from rig_sim.components.cylinder import Cylinder
from rig_sim.components.servo_valve import ServoValve
from rig_sim.components.specimen import BoucWenSpecimen, StiffnessStepSpecimen, build_specimen
from rig_sim.components.transducer import displacement_chain, load_cell_chain
from rig_sim.components.ui_converter import UIConverter
from rig_sim.config import BenchmarkParams, RigConfig
from rig_sim.hydraulic_rk4 import FusedIntegrator
from rths_common.errors import ConfigError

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


def _steps_for(carry_s: float, dt_s: float) -> int:
    return int(carry_s / dt_s + _STEP_EPS)


class HydraulicPlant:
    """Servo-hydraulic actuator + specimen + measurement chains, integrated at a fixed step.

    Parameters
    ----------
    config:
        Rig configuration (``profile.kind`` is not checked here; see :func:`build_plant`).
    seed:
        Seed of the two noise streams (displacement and force).
    use_components:
        Integrate through the component methods, stage by stage (the readable reference), instead of
        the fused loop of :mod:`rig_sim.hydraulic_rk4` (the same arithmetic, bit for bit, about twice
        as fast as Python, 5–10 times compiled).
    compiled:
        The fused loop compiled by numba (``None``: when ``rths_common.jit`` is on; see
        :class:`rig_sim.hydraulic_rk4.FusedIntegrator`). Compilation, or loading numba's cached
        machine code, happens here.

    Notes
    -----
    Per internal step ``dt`` (``config.sim.internal_step_s``), with the command ``u`` held:

    1. U/I converter, exact: ``i(k+1) = i* + (i(k) − i*)e^{−dt/τ}``, ``i* = sat(K_ui u)``;
    2. spool, exact ZOH of the 2nd-order model with the step's mean current;
    3. hydraulics + mechanics (state ``x, ẋ, p_A, p_B`` and the Bouc–Wen ``z``) by classical RK4,
       the spool position interpolated linearly across the step; then the end-stop projection
       and a cavitation floor ``p ≥ 0``;
    4. the anti-alias filters see the step-mean displacement and load-cell force
       ``F_lc = F_s + m_s ẍ`` (``ẍ`` as the step's mean acceleration).

    At the end of each ``advance`` both ADCs convert once (one noise draw each), so
    ``sample()`` is pure and a run is bit-reproducible for a given seed and command sequence.
    Equations of each block are in the component modules and in ``docs/rig_model.md``.
    """

    def __init__(self, config: RigConfig, seed: int = 0, *, use_components: bool = False,
                 compiled: bool | None = None):
        if not isinstance(config, RigConfig):
            raise TypeError(f"expected RigConfig, got {type(config).__name__}")
        config.validate()
        self.config = config
        self.seed = int(seed)
        dt = config.sim.internal_step_s
        self.dt_s = dt
        self._ui = UIConverter(config.ui_converter, dt)
        self._valve = ServoValve(config.servo_valve, dt)
        self._spec = build_specimen(config.specimen)
        self._cyl = Cylinder(config.cylinder, attached_mass_kg=self._spec.mass_kg)
        self._xdcr = displacement_chain(config.transducer, dt, f"{self.seed}/disp")
        self._lc = load_cell_chain(config.load_cell, dt, f"{self.seed}/force")
        self._time_varying = isinstance(self._spec, StiffnessStepSpecimen)
        self._hysteretic = isinstance(self._spec, BoucWenSpecimen)
        self._return_pa = config.cylinder.return_pressure_pa
        self._fused = FusedIntegrator(self._ui, self._valve, self._cyl, self._spec, self._xdcr, self._lc, dt,
                                      compiled=compiled)
        self.use_components = bool(use_components)
        self.reset()

    # -- state ---------------------------------------------------------------------------------
    def reset(self) -> None:
        """Initial rest: mid-stroke, still, both chambers at (p_s + p_r)/2, filters settled, noise
        streams restarted, supply back to the configured value, time 0."""
        cyl = self.config.cylinder
        self._ui.reset()
        self._valve.reset()
        self._spec.reset()
        self._xdcr.reset()
        self._lc.reset()
        self._supply_pa = cyl.supply_pressure_pa
        self._supply_eff_pa = cyl.supply_pressure_pa
        p0 = 0.5 * (cyl.supply_pressure_pa + cyl.return_pressure_pa)
        self._x = 0.0
        self._v = 0.0
        self._pa = p0
        self._pb = p0
        self._z = 0.0
        self._f_lc = 0.0
        self._steps = 0
        self._carry_s = 0.0
        self._spec.begin_step(0.0)
        self._disp_meas = self._xdcr.measure()
        self._force_meas = self._lc.measure()
        self._sample: PlantSample | None = None

    def set_supply_pressure_pa(self, pressure_pa: float) -> None:
        """Change the supply pressure (a supply-loss fault); values below return act as return."""
        if not (math.isfinite(pressure_pa) and pressure_pa >= 0.0):
            raise ValueError(f"expected a finite supply pressure >= 0 Pa, got {pressure_pa!r}")
        self._supply_pa = float(pressure_pa)
        self._supply_eff_pa = max(float(pressure_pa), self._return_pa)
        self._sample = None

    @property
    def time_s(self) -> float:
        return self._steps * self.dt_s

    # -- integration ---------------------------------------------------------------------------
    def advance(self, valve_v: float, duration_s: float) -> None:
        """Hold ``valve_v`` and integrate whole internal steps covering ``duration_s``.

        A duration that is not a whole number of steps leaves its remainder for the next call, so
        plant time follows the caller's clock without drift (real-time mode).
        """
        if not math.isfinite(valve_v):
            raise ValueError(f"expected a finite valve command in V, got {valve_v!r}")
        if not duration_s >= 0.0:
            raise ValueError(f"expected duration_s >= 0, got {duration_s!r}")
        dt = self.dt_s
        self._carry_s += duration_s
        n = _steps_for(self._carry_s, dt)
        self._carry_s -= n * dt
        if self._carry_s < 0.0:
            self._carry_s = 0.0
        if n:
            if self.use_components:
                self._integrate_components(valve_v, n)
            else:  # the generated loop (its state passed in and written back: see FusedIntegrator)
                ui, valve, xdcr, lc, fused = self._ui, self._valve, self._xdcr, self._lc, self._fused
                k_spec = 0.0 if self._hysteretic else self._spec.stiffness_n_per_m
                (self._x, self._v, self._pa, self._pb, self._z, self._f_lc, ui.current_a, valve.spool_norm,
                 valve.spool_rate_per_s, xdcr._y, xdcr._yd, lc._y, lc._yd, k_spec, self._steps
                 ) = fused.kernel(fused.c, self._x, self._v, self._pa, self._pb, self._z, self._f_lc,
                                  ui.current_a, valve.spool_norm, valve.spool_rate_per_s, xdcr._y, xdcr._yd,
                                  lc._y, lc._yd, k_spec, self._steps, ui.demand_a(valve_v),
                                  self._supply_eff_pa, self._return_pa, n)
                if not self._hysteretic:  # a linear specimen's stiffness is state (a stiffness step)
                    self._spec.stiffness_n_per_m = k_spec
        self._disp_meas = self._xdcr.measure()
        self._force_meas = self._lc.measure()
        self._sample = None

    def _integrate_components(self, valve_v: float, n: int) -> None:
        """The reference: each RK4 stage through the component methods."""
        dt = self.dt_s
        h2 = 0.5 * dt
        h6 = dt / 6.0
        inv_dt = 1.0 / dt
        ui_step = self._ui.step
        demand = self._ui.demand_a(valve_v)
        valve = self._valve
        valve_step = valve.step
        flows = valve.flows
        cyl = self._cyl
        rates = cyl.rates
        project = cyl.project
        spec = self._spec
        force_rate = spec.force_and_rate
        begin_step = spec.begin_step if self._time_varying else None
        m_spec = spec.mass_kg
        xdcr_step = self._xdcr.filter_step
        lc_step = self._lc.filter_step
        ps = self._supply_eff_pa
        pr = self._return_pa
        x, v, pa, pb, z = self._x, self._v, self._pa, self._pb, self._z
        f_lc = self._f_lc
        steps = self._steps
        for _ in range(n):
            if begin_step is not None:
                begin_step(steps * dt)
            xv0 = valve.spool_norm
            xv1 = valve_step(ui_step(demand))
            xvm = 0.5 * (xv0 + xv1)
            # stage 1
            qa, qb = flows(xv0, pa, pb, ps, pr)
            fs, dz1 = force_rate(x, v, z)
            dx1, dv1, dpa1, dpb1 = rates(pa, pb, x, v, qa, qb, fs)
            # stage 2
            x2, v2, pa2, pb2, z2 = x + h2 * dx1, v + h2 * dv1, pa + h2 * dpa1, pb + h2 * dpb1, z + h2 * dz1
            qa, qb = flows(xvm, pa2, pb2, ps, pr)
            fs, dz2 = force_rate(x2, v2, z2)
            dx2, dv2, dpa2, dpb2 = rates(pa2, pb2, x2, v2, qa, qb, fs)
            # stage 3
            x3, v3, pa3, pb3, z3 = x + h2 * dx2, v + h2 * dv2, pa + h2 * dpa2, pb + h2 * dpb2, z + h2 * dz2
            qa, qb = flows(xvm, pa3, pb3, ps, pr)
            fs, dz3 = force_rate(x3, v3, z3)
            dx3, dv3, dpa3, dpb3 = rates(pa3, pb3, x3, v3, qa, qb, fs)
            # stage 4
            x4, v4, pa4, pb4, z4 = x + dt * dx3, v + dt * dv3, pa + dt * dpa3, pb + dt * dpb3, z + dt * dz3
            qa, qb = flows(xv1, pa4, pb4, ps, pr)
            fs, dz4 = force_rate(x4, v4, z4)
            dx4, dv4, dpa4, dpb4 = rates(pa4, pb4, x4, v4, qa, qb, fs)
            x_old, v_old = x, v
            x, v = project(x + h6 * (dx1 + 2.0 * (dx2 + dx3) + dx4),
                           v + h6 * (dv1 + 2.0 * (dv2 + dv3) + dv4))
            pa += h6 * (dpa1 + 2.0 * (dpa2 + dpa3) + dpa4)
            pb += h6 * (dpb1 + 2.0 * (dpb2 + dpb3) + dpb4)
            if pa < 0.0:
                pa = 0.0
            if pb < 0.0:
                pb = 0.0
            z += h6 * (dz1 + 2.0 * (dz2 + dz3) + dz4)
            steps += 1
            fs, _ = force_rate(x, v, z)
            f_new = fs + m_spec * (v - v_old) * inv_dt
            xdcr_step(0.5 * (x_old + x))
            lc_step(0.5 * (f_lc + f_new))
            f_lc = f_new
        self._x, self._v, self._pa, self._pb, self._z = x, v, pa, pb, z
        self._f_lc = f_lc
        self._steps = steps

    def sample(self) -> PlantSample:
        """The state at the end of the last :meth:`advance` (pure: no noise is drawn here)."""
        smp = self._sample
        if smp is None:  # built once per advance (the node reads it for limits and for feedback)
            smp = self._sample = PlantSample(self._disp_meas, self._force_meas, self._x, self._v, self._pa,
                                             self._pb, self._supply_pa, self._valve.spool_norm,
                                             self._ui.current_a, self._steps * self.dt_s)
        return smp

    @property
    def specimen_state(self) -> float:
        """Bouc–Wen hysteretic variable z (0 for other specimens)."""
        return self._z

    @property
    def load_cell_force_true_n(self) -> float:
        """Load-cell force before the measurement chain (specimen force + specimen inertia)."""
        return self._f_lc


# ------------------------------------------------------------------------------------------------
# vRTHS benchmark plant
# ------------------------------------------------------------------------------------------------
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
        n = _steps_for(self._carry_s, self.dt_s)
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


Plant = HydraulicPlant | BenchmarkPlant


def build_plant(config: RigConfig, seed: int | None = None) -> Plant:
    """The plant named by ``config.profile.kind``; ``seed`` defaults to ``config.sim.seed``."""
    seed = config.sim.seed if seed is None else seed
    if config.profile.kind == "hydraulic":
        return HydraulicPlant(config, seed)
    if config.profile.kind == "benchmark":
        return BenchmarkPlant(config, seed)
    raise ConfigError(f"expected one of 'hydraulic', 'benchmark', got {config.profile.kind!r}",
                      key="profile.kind")
