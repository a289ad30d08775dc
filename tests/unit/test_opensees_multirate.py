"""Multi-rate: the worker-step schedule (extrapolate, then interpolate to the integrated step), the worker process."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from controller.config.opensees_script import load_model_script
from controller.substructure import ground_motions as gm
from controller.substructure.models import vrths_benchmark_case
from controller.substructure.multirate import InlineStepper, MultiRateSubstructure

ops = pytest.importorskip("openseespy.opensees", reason="the optional extra [opensees] is not installed")

from controller.substructure.opensees_engine import OpenSeesStepper, OpenSeesSubstructure  # noqa: E402

VRTHS_SCRIPT = (Path(__file__).resolve().parents[2] / "controller" / "config" / "scenarios" / "opensees"
                / "vrths_case1.py")
SPECIMEN = vrths_benchmark_case(1).specimen


@pytest.fixture(scope="module")
def motion():
    m = gm.load_motion("elcentro")
    m = gm.GroundMotion(acc_m_per_s2=m.acc_m_per_s2[:301], dt_s=m.dt_s, start_s=m.start_s, name=m.name,
                        source=m.source)
    return gm.transform(m, scale=1.0, pad_s=1.0)


def run_ideal(sub) -> tuple[np.ndarray, np.ndarray]:
    """Ideal actuator and load cell (as in test_opensees_engine); targets, and the last-sub-step ones."""
    targets = np.zeros(sub.n_substeps + 1)
    x1 = x2 = 0.0
    dt = sub.dt_int_s
    s = 0
    while not sub.done:
        for _ in range(sub.n_sub):
            s += 1
            targets[s] = sub.next_target_m()
        x = targets[s]
        f = (SPECIMEN.stiffness_n_per_m * x + SPECIMEN.damping_n_s_per_m * (x - x1) / dt
             + SPECIMEN.mass_kg * (x - 2 * x1 + x2) / dt ** 2)
        x2, x1 = x1, x
        sub.complete_step(f)
    return targets, targets[::sub.n_sub]


def multirate(motion, n_sub: int, r: int, stepper=None):
    script = load_model_script(str(VRTHS_SCRIPT), None)
    dt_int = 1e-3 * n_sub
    acc = gm.resample(motion, dt_int).acc_m_per_s2
    if stepper is None:
        inline = OpenSeesStepper(script, acc, dt_int, ops=ops)
        stepper, m_e = InlineStepper(inline), inline.specimen_mass_kg
    else:
        m_e = getattr(stepper, "specimen_mass_kg", None) or stepper._stepper.specimen_mass_kg
    # m_e as the model gives it (29.129999999999995: OpenSees' mass after minus before the specimen)
    return MultiRateSubstructure(stepper, acc, dt_ctrl_s=1e-3, n_sub=n_sub, n_floors=3, dof=0,
                                 specimen_mass_kg=m_e, ready_substep=r)


def test_ready_at_the_first_substep_is_the_single_rate_engine(motion):
    """r = 1: the result is taken before the first target, so the targets are the plain interpolation
    (to rounding: the multi-rate driver ends each interval on x_{k+1} itself, not on x_k + 1.0·Δx)."""
    single = OpenSeesSubstructure(load_model_script(str(VRTHS_SCRIPT), None), motion, dt_ctrl_s=1e-3, n_sub=4,
                                  ops=ops)
    t_single, _ = run_ideal(single)
    t_multi, _ = run_ideal(multirate(motion, 4, 1))
    assert np.max(np.abs(t_multi - t_single)) < 1e-12 * np.max(np.abs(t_single))


def test_extrapolated_schedule_lands_on_the_integrated_step_and_stays_close(motion):
    """r = n_sub = 5 (5 ms steps): every interval ends exactly on the integrated x_{k+1} (so the force
    closes the step at the displacement the integrator assumed), and the extrapolated sub-steps leave the
    response within 1 % NRMS of the single-rate run: quadratic extrapolation over one step errs by about
    (ωΔt)³ of a mode's amplitude, 1.4e-3 for the first mode (ω₁Δt = 0.11), the second and third modes
    (0.50, 1.2) carry a few per cent of the floor-1 response."""
    single = OpenSeesSubstructure(load_model_script(str(VRTHS_SCRIPT), None), motion, dt_ctrl_s=1e-3, n_sub=5,
                                  ops=ops)
    t_single, _ = run_ideal(single)
    sub = multirate(motion, 5, 5)
    t_multi, ends = run_ideal(sub)
    np.testing.assert_array_equal(ends[1:], sub.disp_m[1:, 0])
    assert sub.late_steps == 0
    nrms = np.sqrt(np.mean((t_multi - t_single) ** 2)) / np.sqrt(np.mean(t_single ** 2))
    assert nrms < 0.01
    assert nrms > 0.0  # the extrapolated sub-steps are not the interpolated ones


class _Late(InlineStepper):
    """Every third result is 'not ready yet' when the driver asks."""

    def __init__(self, inner):
        super().__init__(inner)
        self.asks = 0

    def ready(self) -> bool:
        self.asks += 1
        return self.asks % 3 != 0


def test_a_result_not_ready_at_its_substep_is_waited_for_and_counted(motion):
    script = load_model_script(str(VRTHS_SCRIPT), None)
    acc = gm.resample(motion, 4e-3).acc_m_per_s2
    late = _Late(OpenSeesStepper(script, acc, 4e-3, ops=ops))
    sub = multirate(motion, 4, 3, stepper=late)
    run_ideal(sub)
    assert late.asks == sub.n_steps
    assert sub.late_steps == sub.n_steps // 3


def test_the_worker_process_computes_what_the_inline_stepper_does(motion):
    """The model in its own process (spawned, one pipe message each way per step): the same targets,
    bit for bit, as the same schedule in the loop's process."""
    from controller.runtime.opensees_worker import ProcessStepper

    acc = gm.resample(motion, 4e-3).acc_m_per_s2
    proc = ProcessStepper(str(VRTHS_SCRIPT), acc, 4e-3)
    try:
        assert proc.specimen_mass_kg == pytest.approx(SPECIMEN.mass_kg, rel=1e-12)
        sub = multirate(motion, 4, 4, stepper=proc)
        sub.reset()  # as HybridSource does before a run: step 0 was submitted and not taken yet
        t_proc, _ = run_ideal(sub)
        assert proc.steps == 2 + (acc.size - 2)  # step 0 twice (construction, reset), then one per step
    finally:
        proc.close()
    assert not proc._proc.is_alive()
    t_inline, _ = run_ideal(multirate(motion, 4, 4))
    np.testing.assert_array_equal(t_proc, t_inline)
