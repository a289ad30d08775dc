"""The hybrid test as the loop's target source: numerical substructure in, measured force back.

``[test] kind = "hybrid"`` runs a real-time hybrid simulation. Per RUNNING control cycle k the loop
calls :meth:`HybridSource.target_m` (the next sub-step target of the experimental DOF, linearly
interpolated by :class:`~controller.substructure.hybrid.HybridSubstructure`) and, after sending the
command, :meth:`HybridSource.feedback` with the measurement read at the start of that cycle; after
the ``n_sub``-th sub-step of an integration step that measured force closes the step
(``complete_step``) and the integrator predicts the next displacement.

Time alignment (one convention for everything, the loop's): the measurement read at the start of
cycle k is the realization of target k — a compensator drives ``x_m[k] → x_t[k]``, an ideal
actuator would show J1 = one control period. Target k is the structure's displacement at sub-step
k+1 (time ``(k+1)·dt``), so the measured force of cycle k is the force at that instant, and the
reference row for cycle k is row k+1 of the control-rate reference solution.

A test file::

    [test]
    kind = "hybrid"
    name = "vRTHS El Centro 100 % (osi)"

    [hybrid]
    record = "elcentro"          # or a .AT2 / two-column file, relative to the test file
    scale = 1.0
    pad_s = 10.0
    integrator = "cr"
    n_sub = 1
    noise_rms_m = 5.0e-6         # displacement noise, for the J2 floor statement

    [hybrid.structure]
    preset = "vrths_case1"

    [compensation]
    name = "osi"
"""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from controller.substructure.ground_motions import ELCENTRO, GroundMotion, load_motion, transform
from controller.substructure.hybrid import HybridSubstructure
from controller.substructure.models import StructureConfig, build_model
from controller.substructure.multirate import MultiRateSubstructure
from controller.substructure.opensees_engine import OpenSeesSubstructure
from controller.substructure.reference import ReferenceSolution
from rths_common.errors import ConfigError
from rths_common.tomlconfig import from_mapping, param

__all__ = ["HybridConfig", "HybridSource", "build_hybrid_source", "hybrid_config_from_mapping",
           "load_record", "SUBSTRUCTURE_NPZ"]

log = logging.getLogger(__name__)

SUBSTRUCTURE_NPZ = "substructure.npz"
RECORD_UNITS = ("g", "m/s2", "cm/s2")


@dataclass(frozen=True)
class HybridConfig:
    """``[hybrid]``: structure, ground motion and integration of a hybrid test.

    The integration step is ``n_sub`` control periods (``n_sub / test.rate_hz``); the integrator
    and the step are set here, not in ``[hybrid.structure]``.
    """

    structure: StructureConfig = dataclasses.field(default_factory=StructureConfig)
    record: str = param(ELCENTRO, doc="'elcentro' (vendored 1940 NS) or a .AT2 / two-column file, "
                                      "relative to the test file")
    units: str = param("g", choices=RECORD_UNITS, doc="acceleration units of a two-column file")
    scale: float = param(1.0, gt=0.0, le=10.0, doc="amplitude scale factor (0.4 = 40 %)")
    time_scale: float = param(1.0, gt=0.0, le=100.0, doc="multiplies the record's time step")
    duration_s: float | None = param(None, unit="s", gt=0.0,
                                     doc="use only the first duration_s of the record (before pad_s)")
    pad_s: float = param(10.0, unit="s", ge=0.0, le=600.0,
                         doc="zeros appended (free vibration; the benchmark appends ~10 s)")
    integrator: str = param("cr", choices=("cr", "central_difference"),
                            doc="explicit integrator (CR: unconditionally stable)")
    n_sub: int = param(1, ge=1, le=1000, doc="control sub-steps per integration step")
    noise_rms_m: float = param(5.0e-6, unit="m", ge=0.0, le=0.1,
                               doc="rms displacement noise of the rig, for the J2 noise-floor statement")
    tare_force: bool = param(False, doc="subtract the force of the first RUNNING cycle (load-cell tare)")


def hybrid_config_from_mapping(data: Mapping[str, Any] | None, *, source: str = "test file") -> HybridConfig:
    """Strictly load ``[hybrid]`` (unknown keys, ranges, the structure's own rules)."""
    data = dict(data or {})
    structure = data.get("structure")
    if isinstance(structure, Mapping):
        for key, instead in (("integrator", "hybrid.integrator"), ("integration_step_s", "hybrid.n_sub")):
            if key in structure:
                raise ConfigError(f"in a hybrid test set {instead} instead (the integration step is "
                                  f"n_sub control periods)", source=source, key=f"hybrid.structure.{key}")
    return from_mapping(HybridConfig, data, source=source, prefix="hybrid")


def load_record(cfg: HybridConfig, base_dir: Path | None) -> GroundMotion:
    """The ground motion of ``cfg``: read (errors name file and line), cut, scaled, padded."""
    spec: str | Path = cfg.record
    if cfg.record.lower() != ELCENTRO:
        path = Path(cfg.record).expanduser()
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        if not path.is_file():
            raise ConfigError(f"record file not found: {path}", key="hybrid.record")
        spec = path
    motion = load_motion(spec, units=cfg.units, time_scale=cfg.time_scale)
    if cfg.duration_s is not None:
        n = int(math.floor((cfg.duration_s - motion.start_s) / motion.dt_s + 1e-9)) + 1
        if n < 2:
            raise ConfigError(f"expected duration_s to keep at least 2 samples of the record "
                              f"(dt {motion.dt_s:g} s), got {cfg.duration_s:g} s", key="hybrid.duration_s")
        motion = dataclasses.replace(motion, acc_m_per_s2=motion.acc_m_per_s2[:n])
    return transform(motion, scale=cfg.scale, pad_s=cfg.pad_s)


class HybridSource:
    """A :class:`~controller.runtime.loop.TargetSource` that runs the numerical substructure.

    Parameters
    ----------
    substructure:
        The per-step driver (model, integrator, motion, sub-stepping).
    noise_rms_m:
        Displacement noise of the rig, for the J2 floor (``noise_rms_m`` attribute; the runner
        reads it).
    tare_force:
        Subtract the force read in the first RUNNING cycle from every force fed back.
    config:
        The :class:`HybridConfig` it was built from (kept for the run folder), optional.

    Notes
    -----
    Per cycle k: ``target_m(k)`` = :meth:`HybridSubstructure.next_target_m` (sub-step k+1);
    ``feedback(k, x_m, f_m)`` calls ``complete_step(f_m − f_tare)`` when k is the last sub-step of
    an integration step. A non-finite force (the loop aborts on it anyway) is replaced by the last
    finite one and counted in :attr:`bad_forces`. Both calls are O(1).
    """

    def __init__(self, substructure: HybridSubstructure | OpenSeesSubstructure | MultiRateSubstructure, *,
                 noise_rms_m: float | None = None,
                 tare_force: bool = False, config: HybridConfig | None = None):
        self.sub = substructure
        self.config = config
        self.noise_rms_m = noise_rms_m
        self.tare_force = bool(tare_force)
        self.n_cycles = substructure.n_substeps
        self.dt_s = substructure.dt_ctrl_s
        self._reference: ReferenceSolution | None = None
        self.reset()

    def reset(self) -> None:
        """Back to rest before cycle 0."""
        self.sub.reset()
        self._k = -1
        self._target = 0.0
        self._tare_n = 0.0
        self._last_force_n = 0.0
        self.bad_forces = 0

    # ------------------------------------------------------------------ TargetSource
    def target_m(self, k: int) -> float:
        """Target of RUNNING cycle ``k`` (repeatable for the same k: the loop peeks at cycle 0)."""
        if k == self._k:
            return self._target
        if k != self._k + 1:
            raise RuntimeError(f"targets must be taken in order: expected cycle {self._k + 1}, got {k}")
        self._target = self.sub.next_target_m()
        self._k = k
        return self._target

    def feedback(self, k: int, measured_m: float, force_n: float) -> None:
        """Measurement of cycle ``k``: closes the integration step after its last sub-step."""
        if k == 0 and self.tare_force and math.isfinite(force_n):
            self._tare_n = force_n
        if not self.sub.awaiting_force:
            return
        f = force_n - self._tare_n
        if not math.isfinite(f):
            self.bad_forces += 1
            f = self._last_force_n
        self._last_force_n = f
        self.sub.complete_step(f)

    # ------------------------------------------------------------------ results
    @property
    def reference(self) -> ReferenceSolution:
        """The complete structure's exact response at the control rate (computed once)."""
        if self._reference is None:
            self._reference = self.sub.reference()
        return self._reference

    def metrics(self, running: np.ndarray) -> dict[str, Any]:
        """J1..J9 (literature §1.5) of the RUNNING telemetry rows against the reference solution.

        J1–J3: target vs measured; J4/J5: measured vs reference at the specimen DOF; J6–J9:
        numerical floors 2 and 3 vs reference (None below 3 floors). Also the loop area, the J2
        noise floor ``100·σ_noise/σ(x_t)``, and how much of the test was completed. Criteria that
        do not apply (J6–J9 for fewer than 3 floors, the floor without a noise figure) are omitted.
        """
        from controller.reports import metrics as mt

        n = min(len(running), self.n_cycles)
        out: dict[str, Any] = {"completed_steps": int(self.sub.step_index), "n_steps": int(self.sub.n_steps),
                               "completed_fraction": self.sub.step_index / self.sub.n_steps,
                               "bad_forces": self.bad_forces}
        if isinstance(self.sub, MultiRateSubstructure):
            out["late_steps"] = self.sub.late_steps  # worker results not ready at ready_substep (waited for)
        if self.noise_rms_m is not None:
            out["noise_rms_m"] = self.noise_rms_m
        target = np.asarray(running["target_m"][:n], float)
        measured = np.asarray(running["measured_m"][:n], float)
        ok = np.isfinite(target) & np.isfinite(measured)
        steps = self.sub.step_index
        if ok.sum() < 10 or steps < 2:
            out["note"] = "too few RUNNING cycles for J1..J9"
            return out
        ref = self.reference
        dof = self.sub.dof
        ref_floor = ref.disp_m[1:n + 1, dof]
        num = self.sub.disp_m[:steps + 1]
        ref_steps = ref.disp_m[::self.sub.n_sub][:steps + 1]
        # a non-finite sample (a lost frame) would poison every sum: compare the finite cycles only
        j = mt.rths_metrics(target[ok], measured[ok], self.dt_s, ref_floor1_m=ref_floor[ok],
                            num_disp_m=num, ref_disp_m=ref_steps)
        out.update(j)
        out["J2_noise_floor_pct"] = (mt.j2_noise_floor_pct(self.noise_rms_m, target[ok])
                                     if self.noise_rms_m is not None else None)
        ref_f = ref.specimen_force_n[::self.sub.n_sub][:steps + 1]
        meas_f = self.sub.specimen_force_n[:steps + 1]
        out["force_nrms_pct"] = mt.nrms_error_pct(meas_f, ref_f)
        out["peak_reference_floor1_m"] = float(np.max(np.abs(ref.disp_m[:, dof])))
        out["peak_reference_force_n"] = float(np.max(np.abs(ref.specimen_force_n)))
        # criteria that do not apply (J6–J9 below 3 floors) are left out rather than None
        return {k: v for k, v in out.items() if v is not None}

    def arrays(self) -> dict[str, np.ndarray]:
        """What :meth:`save` writes: per integration step, completed steps only."""
        steps = self.sub.step_index
        ref = self.reference
        rows = slice(0, steps + 1)
        return {
            "t_s": self.sub.time_s[rows].copy(),
            "floors_m": self.sub.disp_m[rows].copy(),
            "reference_floors_m": ref.disp_m[::self.sub.n_sub][rows].copy(),
            "reference_force_n": ref.specimen_force_n[::self.sub.n_sub][rows].copy(),
            "measured_force_n": self.sub.specimen_force_n[rows].copy(),
            "ground_acc_m_per_s2": self.sub.ground_acc_m_per_s2[rows].copy(),
            "specimen_dof": np.array(self.sub.dof),
            "n_sub": np.array(self.sub.n_sub),
        }

    def save(self, run_dir: Path) -> Path:
        """Write ``substructure.npz`` into the run folder (the report reads it)."""
        path = Path(run_dir) / SUBSTRUCTURE_NPZ
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, **self.arrays())
        tmp.replace(path)
        return path


def build_hybrid_source(cfg, base_dir: Path | None) -> HybridSource:
    """The source of a ``kind = "hybrid"`` test (called by the runner before the bus opens).

    Every configuration error surfaces here, before anything moves: unknown keys, a record that
    cannot be read (the error names file and line), and an integration step beyond the
    integrator's stability limit.
    """
    hcfg = hybrid_config_from_mapping(cfg.hybrid)
    motion = load_record(hcfg, base_dir)
    dt_s = 1.0 / cfg.test.rate_hz
    if hcfg.structure.engine == "opensees":
        return _opensees_source(hcfg, motion, dt_s, base_dir)
    model = build_model(hcfg.structure)
    try:
        sub = HybridSubstructure(model, motion, dt_ctrl_s=dt_s, n_sub=hcfg.n_sub, integrator=hcfg.integrator)
    except ConfigError as err:
        if err.key == "integration_step_s":
            raise ConfigError(f"{err.message} (integration step = hybrid.n_sub {hcfg.n_sub} x control "
                              f"period {dt_s * 1e3:g} ms)", key="hybrid.n_sub") from None
        raise err.located(key_prefix="hybrid") from None
    log.info("hybrid: %s, %s x %g, %d steps of %g ms (n_sub %d, %s)", model.name or "custom",
             motion.name, hcfg.scale, sub.n_steps, sub.dt_int_s * 1e3, hcfg.n_sub, hcfg.integrator)
    return HybridSource(sub, noise_rms_m=hcfg.noise_rms_m, tare_force=hcfg.tare_force, config=hcfg)


def _opensees_source(hcfg: HybridConfig, motion: GroundMotion, dt_s: float, base_dir: Path | None) -> HybridSource:
    """``engine = "opensees"``: the model script integrated by OpenSees' CentralDifference."""
    from controller.config.opensees_script import load_model_script
    from controller.substructure.opensees_engine import OpenSeesSubstructure, import_opensees

    if hcfg.integrator != "central_difference":
        raise ConfigError(f"engine 'opensees' integrates with OpenSees' CentralDifference: expected "
                          f"hybrid.integrator = 'central_difference', got {hcfg.integrator!r}", key="hybrid.integrator")
    ops = import_opensees()
    assert hcfg.structure.script is not None  # StructureConfig.validate
    script = load_model_script(hcfg.structure.script, base_dir)
    st = hcfg.structure
    sub: OpenSeesSubstructure | MultiRateSubstructure
    try:
        if st.worker == "inline" and st.ready_substep is None:
            sub = OpenSeesSubstructure(script, motion, dt_ctrl_s=dt_s, n_sub=hcfg.n_sub, ops=ops)
        else:
            sub = _multirate(hcfg, script, motion, dt_s, ops)
    except ConfigError as err:
        if err.key == "integration_step_s":
            raise ConfigError(f"{err.message} (integration step = hybrid.n_sub {hcfg.n_sub} x control "
                              f"period {dt_s * 1e3:g} ms)", key="hybrid.n_sub") from None
        located = err.key and err.key.startswith("hybrid.")
        raise (err if located else err.located(key_prefix="hybrid.structure")) from None
    log.info("hybrid: OpenSees model %s, %s x %g, %d steps of %g ms (n_sub %d, CentralDifference, worker %s)",
             script.source, motion.name, hcfg.scale, sub.n_steps, sub.dt_int_s * 1e3, hcfg.n_sub, st.worker)
    return HybridSource(sub, noise_rms_m=hcfg.noise_rms_m, tare_force=hcfg.tare_force, config=hcfg)


def _multirate(hcfg: HybridConfig, script, motion: GroundMotion, dt_s: float, ops) -> MultiRateSubstructure:
    """The multi-rate driver over a worker process (or, for a deterministic check of the schedule, inline)."""
    from controller.substructure.ground_motions import resample
    from controller.substructure.multirate import InlineStepper
    from controller.substructure.opensees_engine import OpenSeesStepper, opensees_reference

    dt_int = dt_s * hcfg.n_sub
    acc = resample(motion, dt_int).acc_m_per_s2
    stepper: Any
    if hcfg.structure.worker == "process":
        from controller.runtime.opensees_worker import ProcessStepper

        stepper = ProcessStepper(script.source, acc, dt_int)
        attach, m_e = stepper.attach, stepper.specimen_mass_kg
    else:
        inline = OpenSeesStepper(script, acc, dt_int, ops=ops)
        attach, m_e = inline.attach, inline.specimen_mass_kg
        stepper = InlineStepper(inline)

    def reference() -> ReferenceSolution:
        if isinstance(stepper, InlineStepper):
            inline.invalidate()
        return opensees_reference(ops, script, acc, dt_int, n_sub=hcfg.n_sub)

    return MultiRateSubstructure(stepper, acc, dt_ctrl_s=dt_s, n_sub=hcfg.n_sub, n_floors=len(attach.floors),
                                 dof=attach.floor_index, specimen_mass_kg=m_e,
                                 ready_substep=hcfg.structure.ready_substep, reference=reference)
