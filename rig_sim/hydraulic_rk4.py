"""The hydraulic plant's internal steps with the component equations fused into one generated loop.

:class:`rig_sim.plant.HydraulicPlant` integrates U/I converter → spool → orifice bridge → cylinder +
specimen → measurement filters by classical RK4 at 0.1 ms. Calling the component methods for each of
the four stages costs about a dozen Python calls and tuples per step, most of the rig's time. This
module writes the same arithmetic as one loop over local floats, the four stages unrolled and
specialised for the plant's configuration (specimen kind, filter orders, valve with or without
overlap/leakage), generated once per plant: as Python about half the instructions of the component
calls (371 k against 710 k per 1 ms of rig time, callgrind), compiled to machine code by numba
through :func:`rths_common.jit.source_kernel` when numba is on 40 k (each figure with ``advance`` +
``sample`` around the loop; ``RTHS_JIT=0`` keeps the Python loop).

One set of equations: the component methods (``UIConverter.step``, ``ServoValve.step``/``flows``,
``Cylinder.rates``/``project``, the specimens' ``force_and_rate``, ``SensorChain.filter_step``) are
the reference, documented and tested one by one, and ``HydraulicPlant(use_components=True)``
integrates through them. The generated loop takes every coefficient from the same component objects
and performs the same floating-point operations in the same order, so it gives the same bits;
``tests/unit/test_rig_fused.py`` checks that on random states and command sequences for every
specimen kind, filter order and valve variant. Edit a component's equation, then the matching line
here: that test fails until both agree. The compiled loop is the same source (numba compiles
without ``fastmath``, so no reassociation, contraction into FMA or other reordering: IEEE operations
in source order, ``math.sqrt``/``math.tanh``/``**`` from the same C library as CPython's), and the
same test checks it against the components for every configuration. Where the Python loop would
raise (a division by an exactly zero chamber volume, ``**`` overflowing in Bouc–Wen), the compiled
one gives inf/NaN instead (numba's ``error_model="numpy"``); the rig node turns both into the same
FAULT (``F_INTERNAL``: an exception in ``advance`` or a non-finite sample), and no finite state
differs.

The only algebra that differs from a literal transcription is exact (it changes no bit):

* with no overlap and no leakage (``o = l = 0``, the default valve) an open spool has two closed
  lands whose products ``0·g`` are signed zeros; they are skipped. For finite pressures the open
  land's product is never ``-0.0`` (a difference of equal values is ``+0.0``), so ``y - (±0) == y``,
  and ``0.0 - y`` reproduces the reference's ``(+0) - y`` where ``y`` is zero. A centred spool
  (``x_v == 0``, at rest) takes the general form;
* without external leakage (``C_el = 0``, the default) the terms ``C_el·p`` of the chamber
  equations are signed zeros and are skipped: they can only flip the sign of a zero pressure rate,
  which a pressure that is never ``-0.0`` absorbs (``p + (±0) == p``);
* a specimen without internal state (linear, none, stiffness step) has ``ż = 0``, so ``z`` stays
  exactly ``0.0`` and is not integrated.

Pure numerical core: no I/O.
"""
from __future__ import annotations

import textwrap
from typing import Any, Callable

import numpy as np

from rig_sim.components.specimen import BoucWenSpecimen, StiffnessStepSpecimen
from rths_common import jit
from rths_common.errors import ConfigError

# Orifice flows (ServoValve.flows) at spool position {xv} and chamber pressures {pa}, {pb}.
_FLOWS = """\
if {xv} > o:
    a_pa = ({xv} - o) + leak
    a_at = leak
elif {xv} < neg_o:
    a_pa = leak
    a_at = (-{xv} - o) + leak
else:
    a_pa = a_at = leak
d = ps - {pa}
g_pa = d / sqrt(sqrt(d * d + dpt2))
d = {pa} - pr
g_at = d / sqrt(sqrt(d * d + dpt2))
d = ps - {pb}
g_pb = d / sqrt(sqrt(d * d + dpt2))
d = {pb} - pr
g_bt = d / sqrt(sqrt(d * d + dpt2))
qa = kv * (a_pa * g_pa - a_at * g_at)
qb = kv * (a_at * g_pb - a_pa * g_bt)
"""
# The same for o = l = 0 (see the module docstring for why this is exact).
_FLOWS_SHARP = """\
if {xv} > 0.0:
    d = ps - {pa}
    qa = kv * ({xv} * (d / sqrt(sqrt(d * d + dpt2))))
    d = {pb} - pr
    qb = kv * (0.0 - {xv} * (d / sqrt(sqrt(d * d + dpt2))))
elif {xv} < 0.0:
    a_at = -{xv}
    d = {pa} - pr
    qa = kv * (0.0 - a_at * (d / sqrt(sqrt(d * d + dpt2))))
    d = ps - {pb}
    qb = kv * (a_at * (d / sqrt(sqrt(d * d + dpt2))))
else:
"""
# Specimen force (force_and_rate); Bouc–Wen also gives ż.
_FORCE_LINEAR = "fs = k_spec * {x} + c_spec * {v}\n"
_FORCE_BOUC_WEN = """\
az = abs({z})
zn = az * az if n_is_2 else az ** n_bw
dz{k} = {v} * inv_xy * (1.0 - zn * (g_pos if {v} * {z} > 0.0 else g_neg))
fs = k_el * {x} + k_hys * {z} + c_spec * {v}
"""
# Cylinder.rates: (ẋ, ẍ, ṗ_A, ṗ_B) of stage {k}.
_RATES = """\
dp = {pa} - {pb}
dx{k} = {v}
dv{k} = (area * dp - c_visc * {v} - fc * tanh({v} * inv_vs) - fs) * inv_m
if {x} >= h and {v} >= 0.0:
    dx{k} = 0.0
    if dv{k} > 0.0:
        dv{k} = 0.0
elif {x} <= neg_h and {v} <= 0.0:
    dx{k} = 0.0
    if dv{k} < 0.0:
        dv{k} = 0.0
q_int = cil * dp
av = area * dx{k}
ax = area * {x}
dpa{k} = beta / (v0a + ax) * (qa - av - q_int - cel * {pa})
dpb{k} = beta / (v0b - ax) * (qb + av + q_int - cel * {pb})
"""
# The state of the next stage, {h} after the step's start along the slopes of stage {k}.
_NEXT = """\
x{n} = x + {h} * dx{k}
v{n} = v + {h} * dv{k}
pa{n} = pa + {h} * dpa{k}
pb{n} = pb + {h} * dpb{k}
"""
_NEXT_Z = "z{n} = z + {h} * dz{k}\n"
# Sensor filter (SensorChain.filter_step) of chain {c} with the step-mean {value}.
_FILTER1 = """\
u{c} = g{c} * ({value}) + off{c}
y{c} += (u{c} - y{c}) * a1{c}
"""
_FILTER2 = """\
u{c} = g{c} * ({value}) + off{c}
y{c}, yd{c} = q11{c} * y{c} + q12{c} * yd{c} + r1{c} * u{c}, q21{c} * y{c} + q22{c} * yd{c} + r2{c} * u{c}
"""

# Every coefficient, in the order of the loop's first statement (see FusedIntegrator.coefficients).
COEFFICIENTS = (
    "decay", "mean_w", "inv_i_rated", "p11", "p12", "p21", "p22", "g1", "g2",  # U/I converter, spool
    "o", "neg_o", "leak", "dpt2", "kv",  # orifice bridge
    "area", "c_visc", "fc", "inv_vs", "inv_m", "h", "neg_h", "cil", "cel", "beta", "v0a", "v0b",  # cylinder
    "k_el", "k_hys", "c_spec", "inv_xy", "n_bw", "g_pos", "g_neg", "k0", "k1", "t_step", "m_spec",  # specimen
    "gx", "offx", "a1x", "q11x", "q12x", "q21x", "q22x", "r1x", "r2x",  # displacement chain filter
    "gf", "offf", "a1f", "q11f", "q12f", "q21f", "q22f", "r1f", "r2f",  # load-cell chain filter
    "dt", "h2", "h6", "inv_dt",  # step
)
# The state carried between calls, in and out, in this order (then ``steps``).
STATE = ("x", "v", "pa", "pb", "z", "f_lc", "cur", "xs", "vs", "yx", "ydx", "yf", "ydf", "k_spec")
# numba's form of the signature: the coefficients as a float64 array, the state as floats and the
# step count, the held demand, supply and return pressures and the number of steps.
SIGNATURE = ("Tuple((" + "float64, " * len(STATE) + "int64))(float64[::1], " + "float64, " * len(STATE)
             + "int64, float64, float64, float64, int64)")

_HEAD = f"""\
def integrate(c, {", ".join(STATE)}, steps, demand_a, supply_pa, return_pa, n):
    ({", ".join(COEFFICIENTS)}) = c
    n_is_2 = n_bw == 2.0
    sqrt = math.sqrt
    tanh = math.tanh
    ps = supply_pa
    pr = return_pa
    for _ in range(n):
"""
_STEP_START = """\
# U/I converter (UIConverter.step) and spool (ServoValve.step)
diff = cur - demand_a
cur = demand_a + diff * decay
u = (demand_a + diff * mean_w) * inv_i_rated
xv0 = xs
xs, vs = p11 * xs + p12 * vs + g1 * u, p21 * xs + p22 * vs + g2 * u
if xs > 1.0:
    xs = 1.0
    if vs > 0.0:
        vs = 0.0
elif xs < -1.0:
    xs = -1.0
    if vs < 0.0:
        vs = 0.0
xvm = 0.5 * (xv0 + xs)
"""
_STEP_END = """\
# RK4 combination, end stops (Cylinder.project), cavitation floor
x_old = x
v_old = v
x = x + h6 * (dx1 + 2.0 * (dx2 + dx3) + dx4)
v = v + h6 * (dv1 + 2.0 * (dv2 + dv3) + dv4)
if x > h:
    x = h
    if not v < 0.0:
        v = 0.0
elif x < neg_h:
    x = neg_h
    if not v > 0.0:
        v = 0.0
pa += h6 * (dpa1 + 2.0 * (dpa2 + dpa3) + dpa4)
pb += h6 * (dpb1 + 2.0 * (dpb2 + dpb3) + dpb4)
if pa < 0.0:
    pa = 0.0
if pb < 0.0:
    pb = 0.0
"""
_TAIL = f"""\
    return {", ".join(STATE)}, steps
"""


def generate_source(*, hysteretic: bool, time_varying: bool, sharp_valve: bool, filter_order_x: int,
                    filter_order_f: int, external_leakage: bool = True) -> str:
    """Source of ``integrate(state, demand_a, supply_pa, return_pa, n)`` for one configuration."""
    step: list[str] = []
    if time_varying:
        step.append("k_spec = k1 if steps * dt >= t_step else k0\n")  # StiffnessStepSpecimen.begin_step
    step.append(_STEP_START)
    names = {1: dict(x="x", v="v", pa="pa", pb="pb", z="z", xv="xv0"),
             2: dict(x="x2", v="v2", pa="pa2", pb="pb2", z="z2", xv="xvm"),
             3: dict(x="x3", v="v3", pa="pa3", pb="pb3", z="z3", xv="xvm"),
             4: dict(x="x4", v="v4", pa="pa4", pb="pb4", z="z4", xv="xs")}
    for k in (1, 2, 3, 4):
        s = dict(names[k], k=k)
        step.append(f"# stage {k}: orifice flows, specimen, cylinder rates\n")
        if sharp_valve:
            step.append(_FLOWS_SHARP.format(**s) + textwrap.indent(_FLOWS.format(**s), "    "))
        else:
            step.append(_FLOWS.format(**s))
        step.append((_FORCE_BOUC_WEN if hysteretic else _FORCE_LINEAR).format(**s))
        rates = _RATES if external_leakage else _RATES.replace(" - cel * {pa}", "").replace(" - cel * {pb}", "")
        step.append(rates.format(**s))
        if k < 4:
            nxt = dict(n=k + 1, k=k, h="dt" if k == 3 else "h2")
            step.append(_NEXT.format(**nxt))
            if hysteretic:
                step.append(_NEXT_Z.format(**nxt))
    step.append(_STEP_END)
    if hysteretic:
        step.append("z += h6 * (dz1 + 2.0 * (dz2 + dz3) + dz4)\n")
    # the force at the step's end (the load cell's F_s; ż is not needed there)
    step.append((_FORCE_BOUC_WEN.splitlines(keepends=True)[-1] if hysteretic else _FORCE_LINEAR)
                .format(x="x", v="v", z="z"))
    step.append("steps += 1\nf_new = fs + m_spec * (v - v_old) * inv_dt\n")
    step.append((_FILTER2 if filter_order_x == 2 else _FILTER1).format(c="x", value="0.5 * (x_old + x)"))
    step.append((_FILTER2 if filter_order_f == 2 else _FILTER1).format(c="f", value="0.5 * (f_lc + f_new)"))
    step.append("f_lc = f_new\n")
    return _HEAD + textwrap.indent("".join(step), " " * 8) + _TAIL


def _module(function_source: str) -> str:
    """A complete module around one generated function (numba's cache needs it in a file)."""
    return ('"""Generated by rig_sim.hydraulic_rk4 for one plant configuration: do not edit."""\n'
            "import math\n\n\n" + function_source)


def _load(source: str, name: str, signature: str, compiled: bool | None, what: str) -> tuple[Callable, bool]:
    """``name`` of the module ``source``: compiled by numba (rths_common/jit.py) or executed as Python.

    ``compiled`` None takes numba when it is on; True requires it; False never uses it."""
    fn = None
    if compiled is not False:
        fn = jit.source_kernel(source, name, signature)
        if fn is None and compiled:
            raise ConfigError(f"expected a compiled {what}, but numerical kernels are {jit.status()}",
                              key=jit.ENV)
    if fn is not None:
        return fn, True
    namespace: dict[str, Any] = {}
    exec(compile(source, f"<{what}>", "exec"), namespace)  # noqa: S102
    return namespace[name], False


FLOWS_SIGNATURE = "UniTuple(float64, 2)(float64[::1], float64, float64, float64, float64, float64)"


def flows_source(sharp: bool) -> str:
    """Module text of ``flows(c, x_v, p_A, p_B, p_s, p_r)``: the loop's orifice-flow block alone."""
    body = _FLOWS.format(xv="xv", pa="pa", pb="pb")
    if sharp:
        body = _FLOWS_SHARP.format(xv="xv", pa="pa", pb="pb") + textwrap.indent(body, "    ")
    return _module("def flows(c, xv, pa, pb, ps, pr):\n"
                   "    o, neg_o, leak, dpt2, kv = c\n    sqrt = math.sqrt\n"
                   + textwrap.indent(body, "    ") + "    return qa, qb\n")


def compile_flows(valve: Any, compiled: bool | None = False
                  ) -> Callable[[float, float, float, float, float], tuple[float, float]]:
    """The orifice-flow block of the generated loop as ``flows(x_v, p_A, p_B, p_s, p_r)``.

    Same text as in the loop, so that it can be compared with :meth:`ServoValve.flows` alone
    (signed zeros included, which no plant state shows), as Python or compiled (``compiled``
    as for :class:`FusedIntegrator`)."""
    sharp = valve._overlap == 0.0 and valve._leak == 0.0
    fn, is_compiled = _load(flows_source(sharp), "flows", FLOWS_SIGNATURE, compiled, "fused orifice flows")
    coef = _orifice_coefficients(valve)
    c = np.array(coef) if is_compiled else coef
    return lambda xv, pa, pb, ps, pr: fn(c, xv, pa, pb, ps, pr)


class FusedIntegrator:
    """``n`` internal steps of a :class:`HydraulicPlant`'s components in one generated loop.

    Parameters
    ----------
    ui, valve, cyl, spec, xdcr, lc:
        The plant's component objects. Their coefficients are read once here; their states (current,
        spool, filter outputs, the stiffness of a stiffness-step specimen) are the caller's to pass
        in and write back (:meth:`HydraulicPlant.advance`).
    dt_s:
        Internal step.
    compiled:
        ``None`` (default): the loop compiled to machine code by numba when ``rths_common.jit`` is on
        (``RTHS_JIT`` not 0 and numba installed), else run as Python; ``True``: compiled or a
        :class:`ConfigError`; ``False``: Python. Both run the same source and give the same bits
        (tests/unit/test_rig_fused.py); compiling (or loading numba's cached machine code) happens
        here, never in a call of :attr:`kernel`.

    Notes
    -----
    :attr:`kernel` is the generated function, pure: ``kernel(c, *STATE, steps, demand_a,
    supply_pa, return_pa, n) -> (*STATE, steps)``, with ``c`` = :attr:`c` (:data:`COEFFICIENTS`)
    and ``n`` steps with the demand held. Compiled, a call passes only floats and ints and one
    array and touches no Python object inside. Measured here (callgrind): 22 k instructions for
    10 steps, of which 14 k are the call (numba's dispatcher, 20 arguments in, a 15-tuple out;
    ≈ 1 µs). An in-place float64 state array would pass fewer arguments (0.9 µs less per call in a
    test kernel) but cost 1.6 µs to fill from the components' attributes.
    """

    def __init__(self, ui: Any, valve: Any, cyl: Any, spec: Any, xdcr: Any, lc: Any, dt_s: float,
                 *, compiled: bool | None = None):
        hysteretic = isinstance(spec, BoucWenSpecimen)
        self.source = _module(generate_source(
            hysteretic=hysteretic, time_varying=isinstance(spec, StiffnessStepSpecimen),
            sharp_valve=valve._overlap == 0.0 and valve._leak == 0.0,
            external_leakage=cyl._cel != 0.0,
            filter_order_x=xdcr._order, filter_order_f=lc._order))
        (p11, p12), (p21, p22) = valve._phi
        g1, g2 = valve._gamma
        if hysteretic:
            spec_c = (spec._k_el, spec._k_hys, spec._c, spec._inv_xy, spec._n,
                      spec._gamma + spec._beta, spec._gamma + -spec._beta, 0.0, 0.0, 0.0, spec.mass_kg)
        else:
            spec_c = (0.0, 0.0, spec.damping_n_s_per_m, 0.0, 0.0, 0.0, 0.0,
                      getattr(spec, "_k0", 0.0), getattr(spec, "_k1", 0.0), getattr(spec, "_t_step", 0.0),
                      spec.mass_kg)
        coef = ((ui._decay, ui._mean_weight, valve._inv_i_rated, p11, p12, p21, p22, g1, g2)
                + _orifice_coefficients(valve)
                + (cyl._area, cyl._c, cyl._fc, cyl._inv_vs, cyl._inv_m, cyl._h, -cyl._h, cyl._cil,
                   cyl._cel, cyl._beta, cyl._v0a, cyl._v0b)
                + spec_c + _sensor_coefficients(xdcr) + _sensor_coefficients(lc)
                + (dt_s, 0.5 * dt_s, dt_s / 6.0, 1.0 / dt_s))
        if len(coef) != len(COEFFICIENTS):  # the generator and this list were edited apart
            raise RuntimeError(f"expected {len(COEFFICIENTS)} coefficients, got {len(coef)}")
        self.coefficients: tuple[float, ...] = tuple(float(v) for v in coef)
        self.kernel, self.compiled = _load(self.source, "integrate", SIGNATURE, compiled,
                                           f"fused RK4 of {type(spec).__name__}")
        self.c = np.array(self.coefficients) if self.compiled else self.coefficients
        """The coefficients as the kernel takes them (a float64 array compiled, a tuple in Python)."""


def _orifice_coefficients(valve: Any) -> tuple[float, ...]:
    return (valve._overlap, -valve._overlap, valve._leak, valve._dpt2, valve.k_v)


def _sensor_coefficients(chain: Any) -> tuple[float, ...]:
    (q11, q12), (q21, q22) = chain._phi
    r1, r2 = chain._gamma
    return (chain._gain_v, chain._offset_v, chain._a1, q11, q12, q21, q22, r1, r2)
