"""The fused RK4 loop (rig_sim/hydraulic_rk4.py) is bit-for-bit the component methods' arithmetic.

The reference is ``HydraulicPlant(use_components=True)``, which calls ``UIConverter.step``,
``ServoValve.step``/``flows``, ``Cylinder.rates``/``project``, the specimen's ``force_and_rate`` and
``SensorChain.filter_step`` for every stage. Equality is exact (``==`` on every float of the state,
signed zeros included): a speed-up must not change a number. Every check runs twice: the generated
loop executed as Python (``compiled=False``, the ``RTHS_JIT=0`` path) and compiled to machine code
by numba (``compiled=True``; skipped where numba is off).
"""
from __future__ import annotations

import math
import random
import struct

import pytest

from rig_sim.config import RigConfig, default_rig_config
from rig_sim.plant import HydraulicPlant
from rths_common import jit, tomlconfig

VARIANTS = {
    "default": {},
    "none": {"specimen.kind": "none"},
    "stiffness_step": {"specimen.kind": "stiffness_step", "specimen.step_time_s": 0.05},
    "bouc_wen": {"specimen.kind": "bouc_wen"},
    "bouc_wen_n3": {"specimen.kind": "bouc_wen", "specimen.bouc_wen_exponent": 3.0,
                    "specimen.bouc_wen_gamma": -0.2},
    "leaky_overlap_filter2": {"servo_valve.overlap_frac": 0.05, "servo_valve.null_leak_frac": 0.01,
                              "cylinder.external_leakage_m3_per_s_pa": 1e-13,
                              "transducer.filter_order": 2, "transducer.amplifier_offset_v": 0.01,
                              "load_cell.filter_order": 2},
    "leak_only": {"servo_valve.null_leak_frac": 0.02, "load_cell.filter_order": 2},
    "return_0": {"cylinder.return_pressure_pa": 0.0},
}


BACKENDS = ("python", "compiled")


def _compiled(backend: str) -> bool:
    if backend == "compiled" and not jit.available():
        pytest.skip(f"numerical kernels are {jit.status()}")
    return backend == "compiled"


def _config(variant: str) -> RigConfig:
    data = tomlconfig.to_mapping(default_rig_config())
    for key, value in VARIANTS[variant].items():
        tomlconfig.set_dotted(data, key, value)
    return tomlconfig.from_mapping(RigConfig, data, source=f"variant {variant}")


def _state(p: HydraulicPlant) -> bytes:
    """Every float the plant carries between steps, as bytes (so -0.0 != 0.0 and NaN == NaN)."""
    values = (p._x, p._v, p._pa, p._pb, p._z, p._f_lc, p._ui.current_a, p._valve.spool_norm,
              p._valve.spool_rate_per_s, p._xdcr._y, p._xdcr._yd, p._lc._y, p._lc._yd,
              getattr(p._spec, "stiffness_n_per_m", 0.0), p._disp_meas, p._force_meas)
    return struct.pack(f"<{len(values)}d", *values) + struct.pack("<q", p._steps)


def _pair(variant: str, backend: str = "python") -> tuple[HydraulicPlant, HydraulicPlant]:
    cfg = _config(variant)
    fused = HydraulicPlant(cfg, seed=7, compiled=_compiled(backend))
    assert fused._fused.compiled is (backend == "compiled")
    return fused, HydraulicPlant(cfg, seed=7, use_components=True)


def _random_state(rng: random.Random, p: HydraulicPlant) -> dict:
    """A state anywhere in (and at the edges of) the physical range, edge values drawn often."""
    cyl = p.config.cylinder
    h, ps, pr = cyl.half_stroke_m, cyl.supply_pressure_pa, cyl.return_pressure_pa

    def pick(edges, lo, hi):
        return rng.choice(edges) if rng.random() < 0.3 else rng.uniform(lo, hi)

    return dict(
        x=pick([h, -h, 0.0, 0.999 * h], -h, h),
        v=pick([0.0, 0.3, -0.3, 1e-9], -0.6, 0.6),
        pa=pick([0.0, pr, ps, 1.02 * ps], 0.0, 1.05 * ps),
        pb=pick([0.0, pr, ps, 1.02 * ps], 0.0, 1.05 * ps),
        z=pick([0.0, 1.0, -1.0], -1.0, 1.0) if p._spec.__class__.__name__ == "BoucWenSpecimen" else 0.0,
        spool=pick([0.0, 1.0, -1.0, 0.05, -0.05, 1e-12], -1.0, 1.0),
        spool_rate=pick([0.0], -300.0, 300.0),
        current=pick([0.0, 0.01, -0.01], -0.01, 0.01),
        volts=pick([0.0, 10.0, -10.0, 1e-6], -12.0, 12.0),
        y=rng.uniform(-5.0, 5.0), yd=rng.uniform(-1e4, 1e4), f_lc=rng.uniform(-3e4, 3e4),
        supply=pick([0.0, pr, ps], 0.0, ps), steps=rng.choice([0, 499, 500, 501, 1234]),
    )


def _apply(p: HydraulicPlant, s: dict) -> None:
    p._x, p._v, p._pa, p._pb, p._z, p._f_lc = s["x"], s["v"], s["pa"], s["pb"], s["z"], s["f_lc"]
    p._valve.spool_norm, p._valve.spool_rate_per_s = s["spool"], s["spool_rate"]
    p._ui.current_a = s["current"]
    for chain in (p._xdcr, p._lc):
        chain._y, chain._yd = s["y"], s["yd"]
    p._steps = s["steps"]
    p.set_supply_pressure_pa(s["supply"])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_fused_steps_equal_component_steps_from_random_states(variant, backend):
    rng = random.Random(f"fused/{variant}")
    fused, ref = _pair(variant, backend)
    compared = 0
    for _ in range(400):
        s = _random_state(rng, fused)
        n = rng.choice([1, 1, 2, 10])
        for p in (fused, ref):
            _apply(p, s)
            p._spec.reset()
            p.advance(s["volts"], n * p.dt_s)
        got, want = _state(fused), _state(ref)
        if not all(math.isfinite(v) for v in struct.unpack(f"<{(len(want) - 8) // 8}d", want[:-8])):
            continue  # a state the explicit step cannot carry (a stiff edge); compared where finite
        assert got == want, f"state {s}, {n} steps"
        compared += 1
    assert compared >= 300


def _commands(rng: random.Random, n: int) -> list[float]:
    """Slams, holds, ramps and a noisy sine: every spool sign, saturation and end stop gets hit."""
    out: list[float] = []
    while len(out) < n:
        kind = rng.randrange(4)
        k = rng.randint(1, 60)
        if kind == 0:
            out += [rng.choice([-10.0, 10.0, 0.0])] * k
        elif kind == 1:
            out += [rng.uniform(-10.0, 10.0)] * k
        elif kind == 2:
            a = rng.uniform(0.1, 3.0)
            out += [a * math.sin(0.02 * j) + rng.gauss(0.0, 0.05) for j in range(k * 10)]
        else:
            out += [0.0] * k
    return out[:n]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_fused_trace_equals_component_trace(variant, backend):
    """Whole command sequences from rest, including a supply loss, sample by sample."""
    rng = random.Random(f"trace/{variant}")
    fused, ref = _pair(variant, backend)
    cmds = _commands(rng, 1500)
    for k, u in enumerate(cmds):
        if k == 1200:
            for p in (fused, ref):
                p.set_supply_pressure_pa(0.0)
        for p in (fused, ref):
            p.advance(u, 1e-3)
        assert fused.sample() == ref.sample(), f"ms {k}"
        assert _state(fused) == _state(ref), f"ms {k}"
    for p in (fused, ref):  # reset gives the same rest state to both
        p.reset()
        p.advance(2.0, 3e-3)
    assert _state(fused) == _state(ref)


def test_fused_source_is_specialised_per_configuration():
    """The generated loop carries only the code of its configuration (the speed comes from that)."""
    default, _ = _pair("default")
    bouc_wen, _ = _pair("bouc_wen")
    leaky, _ = _pair("leaky_overlap_filter2")
    assert "dz1" not in default._fused.source and "dz1" in bouc_wen._fused.source
    assert "a_pa = (xv0 - o) + leak" in leaky._fused.source
    assert "qa = kv * (xv0 * (d / sqrt(sqrt(d * d + dpt2))))" in default._fused.source
    assert "qa = kv * (xv0 *" not in leaky._fused.source
    assert "q11x * yx" not in default._fused.source and "q11f * yf" in leaky._fused.source


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("variant", ["default", "leaky_overlap_filter2", "leak_only", "return_0"])
def test_fused_orifice_flows_equal_servo_valve_flows_to_the_sign_of_zero(variant, backend):
    """The flow block alone, where a signed zero that no plant state would show still counts."""
    from rig_sim.hydraulic_rk4 import compile_flows

    p, _ = _pair(variant)
    flows = compile_flows(p._valve, compiled=_compiled(backend))
    cyl = p.config.cylinder
    ps0, pr = cyl.supply_pressure_pa, cyl.return_pressure_pa
    rng = random.Random(f"flows/{variant}")
    for _ in range(3000):
        xv = rng.choice([0.0, -0.0, 1.0, -1.0, 1e-300, -1e-300, 0.05, -0.05, rng.uniform(-1.0, 1.0)])
        ps = rng.choice([ps0, pr, max(pr, rng.uniform(0.0, ps0))])
        pa = rng.choice([0.0, pr, ps, 1.02 * ps, rng.uniform(-1e5, 1.05 * ps0)])
        pb = rng.choice([0.0, pr, ps, 1.02 * ps, rng.uniform(-1e5, 1.05 * ps0)])
        got = flows(xv, pa, pb, ps, pr)
        want = p._valve.flows(xv, pa, pb, ps, pr)
        assert struct.pack("<2d", *got) == struct.pack("<2d", *want), (xv, pa, pb, ps, pr)


def test_plant_takes_the_compiled_loop_by_default_and_python_with_rtths_jit_0(monkeypatch):
    """``compiled=None`` follows rths_common.jit: numba when it is on, Python with ``RTHS_JIT=0``;
    asking for the compiled loop where it is off is an error that names the switch."""
    from rths_common.errors import ConfigError

    cfg = _config("default")
    assert HydraulicPlant(cfg)._fused.compiled is jit.available()
    monkeypatch.setenv(jit.ENV, "0")
    jit._numba.cache_clear()
    try:
        assert HydraulicPlant(cfg)._fused.compiled is False
        with pytest.raises(ConfigError, match="RTHS_JIT"):
            HydraulicPlant(cfg, compiled=True)
    finally:
        monkeypatch.delenv(jit.ENV)
        jit._numba.cache_clear()
