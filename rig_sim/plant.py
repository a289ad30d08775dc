"""Plants the rig node drives: the servo-hydraulic component model here, the vRTHS benchmark plant in
:mod:`rig_sim.benchmark_plant`, and :func:`build_plant` that picks one by the profile.

Both have the same small API, called by the rig node once per received command:

``reset()``, ``advance(valve_v, duration_s)`` (command held, whole internal steps, O(steps)),
``sample() -> PlantSample`` and ``set_supply_pressure_pa(p)`` (supply-loss faults).

This module is a numerical core (no clocks, files, logging or bus); scipy is used only in
constructors.
"""
from __future__ import annotations

import math

from rig_sim.benchmark_plant import (
    BenchmarkPlant,
    benchmark_frequency_response,
    benchmark_state_space,
    perturbed_benchmark_params,
)
from rig_sim.components.cylinder import Cylinder
from rig_sim.components.servo_valve import ServoValve
from rig_sim.components.specimen import BoucWenSpecimen, StiffnessStepSpecimen, build_specimen
from rig_sim.components.transducer import displacement_chain, load_cell_chain
from rig_sim.components.ui_converter import UIConverter
from rig_sim.config import RigConfig
from rig_sim.hydraulic_rk4 import FusedIntegrator
from rig_sim.plant_sample import PlantSample, steps_for
from rths_common.errors import ConfigError

# the benchmark plant lives in its own module; its names are the plants' public API here too
__all__ = ["HydraulicPlant", "BenchmarkPlant", "PlantSample", "Plant", "build_plant", "benchmark_state_space",
           "benchmark_frequency_response", "perturbed_benchmark_params"]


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
        n = steps_for(self._carry_s, dt)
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
