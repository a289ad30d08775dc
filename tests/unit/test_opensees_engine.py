"""engine = "opensees": the OpenSees substructure against the native one, its reference, its errors."""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from controller.config.opensees_script import load_model_script
from controller.substructure import ground_motions as gm
from controller.substructure.hybrid import HybridSubstructure
from controller.substructure.models import StructureConfig, vrths_benchmark_case
from controller.substructure.reference import reference_response
from rths_common.errors import ConfigError
from rths_common.tomlconfig import from_mapping
from tests.conftest import program

ops = pytest.importorskip("openseespy.opensees", reason="the optional extra [opensees] is not installed")

from controller.substructure.opensees_engine import OpenSeesSubstructure, opensees_reference  # noqa: E402

SCENARIOS = Path(__file__).resolve().parents[2] / "controller" / "config" / "scenarios"
VRTHS_SCRIPT = SCENARIOS / "opensees" / "vrths_case1.py"


@pytest.fixture(scope="module")
def motion():
    """The first 6 s of El Centro (its strong part) and 1 s of free vibration."""
    m = gm.load_motion("elcentro")
    m = gm.GroundMotion(acc_m_per_s2=m.acc_m_per_s2[:301], dt_s=m.dt_s, start_s=m.start_s, name=m.name,
                        source=m.source)
    return gm.transform(m, scale=1.0, pad_s=1.0)


def run_ideal(sub, specimen) -> np.ndarray:
    """Ideal actuator and load cell: the specimen sits at each target; its force from the target
    history (backward differences at the integration step), the same for both engines."""
    targets = np.zeros(sub.n_substeps + 1)
    x1 = x2 = 0.0
    dt = sub.dt_int_s
    s = 0
    while not sub.done:
        for _ in range(sub.n_sub):
            s += 1
            targets[s] = sub.next_target_m()
        x = targets[s]
        f = (specimen.stiffness_n_per_m * x + specimen.damping_n_s_per_m * (x - x1) / dt
             + specimen.mass_kg * (x - 2 * x1 + x2) / dt ** 2)
        x2, x1 = x1, x
        sub.complete_step(f)
    return targets


@pytest.mark.parametrize("n_sub", [1, 3])
def test_vrths_script_equals_the_native_central_difference_step_for_step(motion, n_sub):
    """The shipped script is the native vRTHS partition; OpenSees' CentralDifference is the native
    central difference, so with the same forces fed back every target and floor agrees to rounding
    (1e-9 of the peak; the matrices are rebuilt in the script, so not bit for bit)."""
    native = HybridSubstructure(vrths_benchmark_case(1), motion, dt_ctrl_s=1e-3, n_sub=n_sub,
                                integrator="central_difference")
    osub = OpenSeesSubstructure(load_model_script(str(VRTHS_SCRIPT), None), motion, dt_ctrl_s=1e-3,
                                n_sub=n_sub, ops=ops)
    assert osub.specimen_mass_kg == pytest.approx(29.13, rel=1e-12)
    sp = vrths_benchmark_case(1).specimen
    t_nat, t_os = run_ideal(native, sp), run_ideal(osub, sp)
    peak = np.max(np.abs(t_nat))
    assert peak > 5e-3  # the strong motion is in (9.8 mm at full scale)
    assert np.max(np.abs(t_os - t_nat)) < 1e-9 * peak
    assert np.max(np.abs(osub.disp_m - native.disp_m)) < 1e-9 * np.max(np.abs(native.disp_m))
    np.testing.assert_array_equal(osub.specimen_force_n == 0.0, native.specimen_force_n == 0.0)


def test_opensees_reference_is_the_exact_solution_of_the_whole_structure(motion):
    """build + specimen in OpenSees (Newmark average acceleration, 4 steps per ms) against the exact
    first-order-hold solution: the period error of the first mode (ω₁h)²/12 ≈ 3e-6 over the ~20 rad
    memory of a 5 % damped response is ~5e-5 of the peak; 1e-4 allowed, displacement and force."""
    dt = 1e-3
    acc = gm.resample(motion, dt).acc_m_per_s2
    exact = reference_response(vrths_benchmark_case(1), acc, dt)
    ref = opensees_reference(ops, load_model_script(str(VRTHS_SCRIPT), None), acc, dt, substeps=4)
    assert ref.disp_m.shape == exact.disp_m.shape
    assert np.max(np.abs(ref.disp_m - exact.disp_m)) < 1e-4 * np.max(np.abs(exact.disp_m))
    peak_f = np.max(np.abs(exact.specimen_force_n))
    assert peak_f > 5e3
    assert np.max(np.abs(ref.specimen_force_n - exact.specimen_force_n)) < 1e-4 * peak_f


def _script(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "model.py"
    p.write_text(body)
    return p


SPRING = '''
def build(ops):
    ops.model("basic", "-ndm", 1, "-ndf", 1)
    ops.node(1, 0.0); ops.fix(1, 1)
    ops.node(2, 0.0, "-mass", {mass})
    ops.uniaxialMaterial("Elastic", 1, 4.0e5, 100.0)
    ops.element("zeroLength", 1, 1, 2, "-mat", 1, "-dir", 1)
    return {ret}
'''


@pytest.mark.parametrize("body, expect", [
    ("x = 1\n", "define build(ops)"),
    ("raise RuntimeError('oops')\n", "failed to load: RuntimeError: oops"),
    (SPRING.format(mass=1000.0, ret='{"node": 2}'), "'node' and 'dof'"),
    (SPRING.format(mass=1000.0, ret='{"node": 7, "dof": 1}'), "node 7"),
    (SPRING.format(mass=1000.0, ret='{"node": 2, "dof": 1, "color": 3}'), "unknown key(s) ['color']"),
    (SPRING.format(mass=0.0, ret='{"node": 2, "dof": 1}'), "expected mass at the attach DOF"),
])
def test_bad_model_scripts_are_refused_with_the_reason(tmp_path, motion, body, expect):
    with pytest.raises(ConfigError) as err:
        script = load_model_script(str(_script(tmp_path, body)), None)
        OpenSeesSubstructure(script, motion, dt_ctrl_s=1e-3, ops=ops)
    assert expect in str(err.value)


def test_structure_config_needs_a_script_and_keeps_engines_apart():
    with pytest.raises(ConfigError, match="needs script"):
        from_mapping(StructureConfig, {"engine": "opensees"})
    with pytest.raises(ConfigError, match="only with engine = 'opensees'"):
        from_mapping(StructureConfig, {"script": "m.py"})
    with pytest.raises(ConfigError, match="masses_kg"):
        from_mapping(StructureConfig, {"engine": "opensees", "script": "m.py", "masses_kg": [1.0]})
    assert from_mapping(StructureConfig, {"engine": "opensees", "script": "m.py"}).script == "m.py"


TEST_FILE = '''[test]
kind = "hybrid"
clock = "lockstep"
[hybrid]
integrator = "{integrator}"
duration_s = 1.0
pad_s = 0.0
[hybrid.structure]
engine = "opensees"
script = "{script}"
'''


def test_engine_opensees_needs_central_difference(tmp_path):
    p = tmp_path / "t.toml"
    p.write_text(TEST_FILE.format(integrator="cr", script=VRTHS_SCRIPT))
    out = subprocess.run(program("rths") + ["run", str(p)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    assert "error:" in out.stderr and "hybrid.integrator = 'central_difference'" in out.stderr


def test_without_the_extra_the_error_names_it_and_exits_2(tmp_path):
    """openseespy hidden (a package of that name that fails to import, first on the path): ``rths run``
    refuses before anything moves and names the extra."""
    fake = tmp_path / "hide" / "openseespy"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('No module named openseespy (hidden by the test)')\n")
    p = tmp_path / "t.toml"
    p.write_text(TEST_FILE.format(integrator="central_difference", script=VRTHS_SCRIPT))
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "hide")}
    out = subprocess.run(program("rths") + ["run", str(p)], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 2, out.stderr
    assert "error:" in out.stderr and "[opensees]" in out.stderr and "libblas3" in out.stderr


def test_an_unstable_central_difference_step_is_refused_with_the_limit(motion):
    """The vRTHS partition: the native engine's undamped limit 2/ω_max of (M_N, K_N + K_E) is 8.31 ms;
    the 5 % modal damping of the top mode lowers it by (√(1+ξ²) − ξ) = 0.951 to 7.905 ms. 7 ms runs,
    8 ms is refused, and the message names the limit."""
    script = load_model_script(str(VRTHS_SCRIPT), None)
    sub = OpenSeesSubstructure(script, motion, dt_ctrl_s=1e-3, n_sub=7, ops=ops)
    assert sub.stepper.dt_limit_s == pytest.approx(8.312e-3 * (np.sqrt(1 + 0.05 ** 2) - 0.05), rel=1e-3)
    with pytest.raises(ConfigError) as err:
        OpenSeesSubstructure(script, motion, dt_ctrl_s=1e-3, n_sub=8, ops=ops)
    assert "central difference is unstable" in str(err.value) and "7.905 ms" in str(err.value)
