"""OpenSees (openseespy) as the numerical substructure: the same per-step driver as the native engine.

A model script (docs/opensees.md) gives two functions, loaded by ``controller/config/opensees_script.py``
and handed here as callables (this module reads no file)::

    def build(ops) -> dict:      # the numerical substructure, in a fresh model (wiped before)
        ...                      # nodes with mass, elements, damping
        return {"node": 2, "dof": 1, "floors": [(2, 1), (3, 1), (4, 1)]}

    def specimen(ops, node, dof) -> dict:   # the experimental part, added to build()'s model
        ...                                 # for the offline reference only
        return {"elements": [101]}

Per integration step i (the same contract as :class:`~controller.substructure.hybrid.HybridSubstructure`):
the measured specimen force ``f_i`` at the last target ``x_i`` is imposed at the attach DOF as a nodal
load ``−(m_e ẍ_g,i + f_i)`` beside the ground motion (``UniformExcitation`` on the model's own masses;
``m_e``, the specimen's mass, is the mass ``specimen()`` adds at the attach DOF: the numerical side
carries the ground inertia of the whole structure, as in the native partition), and one OpenSees
``CentralDifference`` step from ``t_i`` gives ``x_{i+1}``, which is explicit: it needs only step-i
quantities, so the loop interpolates the ``n_sub`` targets between ``x_i`` and ``x_{i+1}``::

    (M/Δt² + C/2Δt) x_{i+1} = p_i − r(x_i) + (2M/Δt²) x_i − (M/Δt² − C/2Δt) x_{i−1}

with ``r`` the elements' restoring force (nonlinear materials allowed). OpenSees starts with
``x_{−1} = x_0``; at rest with ``ẍ_g,0 = 0`` (a record starts from rest) that is the native start.

openseespy holds one model per process (a module-level domain): one engine at a time, and
:func:`opensees_reference` wipes it. Pure core: no file, clock, logging or print.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Callable, Mapping

import numpy as np

from controller.substructure.ground_motions import GroundMotion, resample
from controller.substructure.reference import ReferenceSolution
from rths_common.errors import ConfigError

__all__ = ["ModelScript", "AttachPoint", "OpenSeesStepper", "OpenSeesSubstructure", "opensees_reference",
           "central_difference_limit_s", "import_opensees", "OPENSEES_EXTRA_HINT"]

OPENSEES_EXTRA_HINT = ("engine 'opensees' needs openseespy, the optional extra [opensees]: "
                       "pip install -e '.[opensees]' (its Linux wheel needs the system BLAS and LAPACK: "
                       "apt-get install libblas3 liblapack3)")

_TS_GROUND, _TS_CONST = 9001, 9002
_PAT_GROUND, _PAT_FORCE = 9001, 9002
_PARAM_FORCE = 9001


def import_opensees() -> ModuleType:
    """``openseespy.opensees``, or a :class:`ConfigError` that names the extra to install."""
    try:
        import openseespy.opensees as ops
    except ImportError as err:  # the wheel is missing, or its BLAS/LAPACK
        raise ConfigError(f"{OPENSEES_EXTRA_HINT} ({err})", key="hybrid.structure.engine") from None
    return ops


@dataclass(frozen=True)
class ModelScript:
    """The two functions of a model script, and where it came from (for messages)."""

    build: Callable[[Any], Mapping[str, Any]]
    specimen: Callable[[Any, int, int], Mapping[str, Any]] | None
    source: str = "model script"


@dataclass(frozen=True)
class AttachPoint:
    """What ``build()`` declared: the attach node/DOF, the recorded floors and the analysis choices."""

    node: int
    dof: int
    floors: tuple[tuple[int, int], ...]
    system: str = "BandGeneral"
    numberer: str = "RCM"
    constraints: str = "Plain"

    @property
    def floor_index(self) -> int:
        """Column of the attach DOF among :attr:`floors`."""
        return self.floors.index((self.node, self.dof))


_BUILD_KEYS = {"node", "dof", "floors", "system", "numberer", "constraints"}


def _attach_point(decl: Any, source: str) -> AttachPoint:
    if not isinstance(decl, Mapping):
        raise ConfigError(f"expected build(ops) to return a dict with 'node' and 'dof', got "
                          f"{type(decl).__name__}", source=source, key="build")
    unknown = set(decl) - _BUILD_KEYS
    if unknown:
        raise ConfigError(f"unknown key(s) {sorted(unknown)} in build(ops)'s result; expected some of "
                          f"{sorted(_BUILD_KEYS)}", source=source, key="build")
    try:
        node, dof = int(decl["node"]), int(decl["dof"])
        floors = tuple((int(n), int(d)) for n, d in decl.get("floors", [(node, dof)]))
    except (KeyError, TypeError, ValueError) as err:
        raise ConfigError(f"expected build(ops) to return 'node' and 'dof' as integers and 'floors' as "
                          f"(node, dof) pairs ({err})", source=source, key="build") from None
    if (node, dof) not in floors:
        raise ConfigError(f"expected the attach DOF ({node}, {dof}) among 'floors' {list(floors)}",
                          source=source, key="build.floors")
    opts = {k: str(decl[k]) for k in ("system", "numberer", "constraints") if k in decl}
    return AttachPoint(node, dof, floors, **opts)


def _build(ops: ModuleType, script: ModelScript, *, with_specimen: bool) -> tuple[AttachPoint, float, list[int]]:
    """Fresh model: build(), optionally specimen(); returns the attach point, m_e and specimen elements."""
    ops.wipe()
    try:
        attach = _attach_point(script.build(ops), script.source)
        node_tags = set(ops.getNodeTags())
        for n, d in attach.floors:
            if n not in node_tags or not 1 <= d <= ops.getNDF(n)[0]:
                raise ConfigError(f"build(ops) named DOF {d} of node {n}, which the model does not have",
                                  source=script.source, key="build.floors")
        m_num = float(ops.nodeMass(attach.node, attach.dof))
        if m_num <= 0.0:
            raise ConfigError(f"expected mass at the attach DOF ({attach.node}, {attach.dof}) of the numerical "
                              f"model (an explicit scheme needs it), got {m_num:g} kg",
                              source=script.source, key="build")
        elements: list[int] = []
        m_e = 0.0
        if with_specimen:
            if script.specimen is None:
                raise ConfigError("the reference solution needs specimen(ops, node, dof) in the model script",
                                  source=script.source, key="specimen")
            decl = script.specimen(ops, attach.node, attach.dof) or {}
            elements = [int(e) for e in decl.get("elements", [])]
            m_e = float(ops.nodeMass(attach.node, attach.dof)) - m_num
            if m_e < 0.0:
                raise ConfigError(f"specimen() lowered the mass at the attach DOF by {-m_e:g} kg "
                                  "(set the node's total mass: numerical + specimen)",
                                  source=script.source, key="specimen")
    except ConfigError:
        raise
    except Exception as err:  # an OpenSees command refused inside the user's script
        raise ConfigError(f"the model script failed: {type(err).__name__}: {err}", source=script.source,
                          key="build") from err
    return attach, m_e, elements


def _matrix(ops: ModuleType, script: ModelScript, mck: tuple[float, float, float], *,
            with_specimen: bool) -> np.ndarray:
    """``m·M + c·C + k·K`` of the model as OpenSees assembles it (``GimmeMCK``, a dense system), at rest."""
    _build(ops, script, with_specimen=with_specimen)
    ops.constraints("Plain")
    ops.numberer("Plain")
    ops.system("FullGeneral")
    ops.algorithm("Linear")
    ops.integrator("GimmeMCK", *mck)
    ops.analysis("Transient")
    ops.analyze(1, 0.0)
    a = np.array(ops.printA("-ret"), dtype=float)
    n = int(round(math.sqrt(a.size)))
    return a.reshape(n, n)


def central_difference_limit_s(ops: ModuleType, script: ModelScript) -> float:
    """The largest stable central-difference step of the hybrid partition (``inf`` if it cannot be told).

    As for the native engine the design matrices are the numerical mass ``M_N`` (the specimen's
    inertia arrives as a measured force) and the complete initial stiffness ``K_N + K_E`` (build +
    specimen). With damping the limit of each mode j is ``(2/ω_j)(√(1+ξ_j²) − ξ_j)``, ``ξ_j =
    φ_jᵀ C_N φ_j / (2ω_j)`` (mass-normalised φ; exact for classical damping, the modal projection
    otherwise); the smallest over the modes is returned. A model with a massless DOF (rotations of a
    frame) is not checked here (``inf``): OpenSees itself refuses a singular ``M/Δt² + C/2Δt``.
    """
    import scipy.linalg

    k = _matrix(ops, script, (0.0, 0.0, 1.0), with_specimen=script.specimen is not None)
    m = _matrix(ops, script, (1.0, 0.0, 0.0), with_specimen=False)
    c = _matrix(ops, script, (0.0, 1.0, 0.0), with_specimen=False)
    ops.wipe()
    if k.shape != m.shape or k.shape != c.shape:
        return math.inf
    try:
        w2, phi = scipy.linalg.eigh(0.5 * (k + k.T), 0.5 * (m + m.T))
    except np.linalg.LinAlgError:  # M not positive definite
        return math.inf
    w = np.sqrt(np.clip(w2, 0.0, None))
    xi = np.einsum("ij,ik,kj->j", phi, c, phi) / np.where(w > 0, 2.0 * w, np.inf)
    limits = np.where(w > 0, (2.0 / np.where(w > 0, w, 1.0)) * (np.sqrt(1.0 + xi ** 2) - xi), np.inf)
    return float(np.min(limits))


def _ground_pattern(ops: ModuleType, acc_m_per_s2: np.ndarray, dt_s: float, direction: int) -> None:
    ops.timeSeries("Path", _TS_GROUND, "-dt", dt_s, "-values", *acc_m_per_s2.tolist())
    ops.pattern("UniformExcitation", _PAT_GROUND, direction, "-accel", _TS_GROUND)


def _analysis(ops: ModuleType, attach: AttachPoint) -> None:
    ops.constraints(attach.constraints)
    ops.numberer(attach.numberer)
    ops.system(attach.system)


class OpenSeesStepper:
    """The OpenSees side of the hybrid step: one model, one ``CentralDifference`` step per call.

    ``step(load_n)`` imposes ``load_n`` at the attach DOF (beside the ground motion), integrates from
    ``t_i`` to ``t_{i+1}`` and returns the floors' displacements at ``t_{i+1}``. :class:`OpenSeesSubstructure`
    calls it in the loop's thread; a worker process (``controller/runtime/opensees_worker.py``) calls
    the same code for the multi-rate driver.
    """

    def __init__(self, script: ModelScript, ground_acc_m_per_s2: np.ndarray, dt_int_s: float, *, ops: ModuleType):
        self.ops = ops
        self.script = script
        self.dt_int_s = float(dt_int_s)
        self.ground_acc_m_per_s2 = np.asarray(ground_acc_m_per_s2, float)
        self.dt_limit_s = central_difference_limit_s(ops, script)
        if not self.dt_int_s < self.dt_limit_s:
            raise ConfigError(f"central difference is unstable for this model: expected integration step < "
                              f"{self.dt_limit_s * 1e3:.4g} ms (the limit of M_N, K_N + K_E and the damping), got "
                              f"{self.dt_int_s * 1e3:.4g} ms; use a smaller step or less stiffness-proportional "
                              f"damping", key="integration_step_s")
        # m_e: what specimen() adds at the attach DOF (the ground inertia the numerical side carries)
        self.specimen_mass_kg = 0.0
        if script.specimen is not None:
            _, self.specimen_mass_kg, _ = _build(ops, script, with_specimen=True)
        self.attach = _build(ops, script, with_specimen=False)[0]
        self._model_built = True
        self._out = np.zeros(len(self.attach.floors))
        self.step_index = 0

    def reset(self) -> None:
        """A fresh model at rest at t = 0 (OpenSees cannot go back in time: rebuilt unless just built)."""
        ops, a = self.ops, self.attach
        if not self._model_built:
            _build(ops, self.script, with_specimen=False)
        self._model_built = False
        _ground_pattern(ops, self.ground_acc_m_per_s2, self.dt_int_s, a.dof)
        ops.timeSeries("Constant", _TS_CONST)
        ops.pattern("Plain", _PAT_FORCE, _TS_CONST)
        ops.load(a.node, *([0.0] * ops.getNDF(a.node)[0]))
        ops.parameter(_PARAM_FORCE, "loadPattern", _PAT_FORCE, "loadAtNode", a.node, a.dof)
        _analysis(ops, a)
        ops.algorithm("Linear")
        ops.integrator("CentralDifference")
        ops.analysis("Transient")
        self.step_index = 0

    def step(self, load_n: float) -> np.ndarray:
        """Integrate one step with ``load_n`` at the attach DOF; the floors at the new step (reused array)."""
        ops = self.ops
        ops.updateParameter(_PARAM_FORCE, load_n)
        if ops.analyze(1, self.dt_int_s) != 0:
            raise FloatingPointError(f"OpenSees failed at integration step {self.step_index + 1}")
        self.step_index += 1
        out = self._out
        disp = ops.nodeDisp
        for j, (n, d) in enumerate(self.attach.floors):
            out[j] = disp(n, d)
        return out

    def invalidate(self) -> None:
        """The model was wiped (the reference): the next reset() rebuilds it."""
        self._model_built = False


class OpenSeesSubstructure:
    """The numerical substructure as an OpenSees model, advanced one integration step at a time.

    The same interface as :class:`~controller.substructure.hybrid.HybridSubstructure` (what
    :class:`~controller.config.hybrid_source.HybridSource` calls): :meth:`next_target_m` per control
    sub-step, :meth:`complete_step` with the measured force after every ``n_sub``, the per-step
    arrays ``time_s``, ``disp_m`` (the script's ``floors``), ``specimen_force_n``, ``ground_acc_m_per_s2``.

    Parameters
    ----------
    script:
        The model script's ``build`` (and ``specimen``, for :meth:`reference` and ``m_e``).
    motion:
        Ground acceleration; resampled once to ``dt_int_s`` (linear interpolation, as the native engine).
    dt_ctrl_s, n_sub:
        Control period and control sub-steps per integration step.
    ops:
        ``openseespy.opensees`` (:func:`import_opensees`).
    reference_substeps:
        Steps of the offline reference per control period (Newmark average acceleration).
    """

    def __init__(self, script: ModelScript, motion: GroundMotion, *, dt_ctrl_s: float, n_sub: int = 1,
                 ops: ModuleType, reference_substeps: int = 4):
        if not (isinstance(n_sub, int) and n_sub >= 1):
            raise ConfigError(f"expected n_sub an integer >= 1, got {n_sub!r}", key="n_sub")
        if not (math.isfinite(dt_ctrl_s) and dt_ctrl_s > 0):
            raise ConfigError(f"expected dt_ctrl_s > 0, got {dt_ctrl_s!r}", key="dt_ctrl_s")
        self.ops = ops
        self.script = script
        self.dt_ctrl_s = float(dt_ctrl_s)
        self.n_sub = n_sub
        self.dt_int_s = self.dt_ctrl_s * n_sub
        self.reference_substeps = int(reference_substeps)
        self.motion = resample(motion, self.dt_int_s)
        self.ground_acc_m_per_s2 = self.motion.acc_m_per_s2
        self._ground_acc = self.ground_acc_m_per_s2.tolist()
        self.n_steps = self.ground_acc_m_per_s2.size - 1
        if self.n_steps < 1:
            raise ConfigError("the ground motion is shorter than one integration step", key="motion")
        self.n_substeps = self.n_steps * n_sub
        self.stepper = OpenSeesStepper(script, self.ground_acc_m_per_s2, self.dt_int_s, ops=ops)
        self.specimen_mass_kg = self.stepper.specimen_mass_kg
        self.attach = self.stepper.attach
        self.dof = self.attach.floor_index
        self.name = script.source
        self.time_s = np.arange(self.n_steps + 1) * self.dt_int_s
        self.disp_m = np.zeros((self.n_steps + 1, len(self.attach.floors)))
        self.specimen_force_n = np.zeros(self.n_steps + 1)
        self.reset()

    # ------------------------------------------------------------------ lifecycle
    def reset(self) -> None:
        """Back to rest before step 0 (a fresh model); step 0 (at rest, force 0) is completed at once."""
        self.stepper.reset()
        self.disp_m[:] = 0.0
        self.specimen_force_n[:] = 0.0
        self._next = np.zeros(len(self.attach.floors))
        self.step_index = 0
        self._sub = 0
        self._complete(0, 0.0)

    def _complete(self, k: int, measured_force_n: float) -> None:
        self.disp_m[k] = self._next           # x_k, predicted one step ago (at rest for k = 0)
        self.specimen_force_n[k] = measured_force_n
        if k < self.n_steps:
            self._next[:] = self.stepper.step(-(self.specimen_mass_kg * self._ground_acc[k] + measured_force_n))
        d = self.dof
        self._x0 = float(self.disp_m[k, d])
        self._dx = float(self._next[d]) - self._x0

    # ------------------------------------------------------------------ per control sub-step
    @property
    def done(self) -> bool:
        return self.step_index >= self.n_steps

    @property
    def sub_index(self) -> int:
        return self.step_index * self.n_sub + self._sub

    @property
    def awaiting_force(self) -> bool:
        return self._sub == self.n_sub

    def next_target_m(self) -> float:
        """The target for the next control sub-step (linear between ``x_i`` and ``x_{i+1}``)."""
        if self._sub >= self.n_sub:
            raise RuntimeError("complete_step(measured_force_n) is due before the next target")
        if self.done:
            raise RuntimeError(f"the test has ended (all {self.n_steps} integration steps done)")
        self._sub += 1
        return self._x0 + self._dx * (self._sub / self.n_sub)

    def complete_step(self, measured_force_n: float) -> None:
        """Impose the force measured at the last target and integrate to the next step."""
        if self._sub != self.n_sub:
            raise RuntimeError(f"complete_step called after {self._sub} of {self.n_sub} sub-steps")
        k = self.step_index + 1
        self._complete(k, float(measured_force_n))
        self.step_index = k
        self._sub = 0

    @property
    def predicted_disp_m(self) -> np.ndarray:
        """Predicted floor displacements at the end of the current integration step."""
        return self._next

    def reference(self) -> ReferenceSolution:
        """The whole structure (build + specimen) in OpenSees, offline, at the control rate.

        Wipes the hybrid model (call it after the run).
        """
        self.stepper.invalidate()
        return opensees_reference(self.ops, self.script, self.ground_acc_m_per_s2, self.dt_int_s,
                                  n_sub=self.n_sub, substeps=self.reference_substeps)


def _coupling_force(ops: ModuleType, elements: list[int], node: int, dof: int, m_e: float) -> float:
    """``m_e ẍ_d`` (relative) plus the specimen elements' resisting force at the attach DOF."""
    f = m_e * ops.nodeAccel(node, dof)
    for e in elements:
        nodes = ops.eleNodes(e)
        forces = ops.eleForce(e)
        ndf = len(forces) // len(nodes)
        for j, n in enumerate(nodes):
            if n == node:
                f += forces[j * ndf + dof - 1]
    return f


def opensees_reference(ops: ModuleType, script: ModelScript, ground_acc_m_per_s2: np.ndarray, dt_s: float,
                       *, n_sub: int = 1, substeps: int = 4, tol_m: float = 1e-12) -> ReferenceSolution:
    """The complete structure (``build`` + ``specimen``) under the same input, solved offline in OpenSees.

    Newmark average acceleration (unconditionally stable, no numerical damping), Newton iterations
    (``NormDispIncr`` ``tol_m``) for nonlinear models, ``substeps`` steps per output interval
    ``dt_s/n_sub``; the input is linear between samples (the ``Path`` series), as for the native
    reference. The specimen force is :func:`_coupling_force` (what an ideal load cell reads).
    """
    attach, m_e, elements = _build(ops, script, with_specimen=True)
    acc = np.asarray(ground_acc_m_per_s2, float)
    h_out = dt_s / n_sub
    n_out = (acc.size - 1) * n_sub + 1
    _ground_pattern(ops, acc, dt_s, attach.dof)
    _analysis(ops, attach)
    ops.test("NormDispIncr", tol_m, 50)
    ops.algorithm("Newton")
    ops.integrator("Newmark", 0.5, 0.25)
    ops.analysis("Transient")
    floors = attach.floors
    disp = np.zeros((n_out, len(floors)))
    vel = np.zeros_like(disp)
    accel = np.zeros_like(disp)
    force = np.zeros(n_out)
    h = h_out / substeps
    for s in range(1, n_out):
        if ops.analyze(substeps, h) != 0:
            raise FloatingPointError(f"the OpenSees reference did not converge at t = {s * h_out:.4f} s")
        for j, (n, d) in enumerate(floors):
            disp[s, j] = ops.nodeDisp(n, d)
            vel[s, j] = ops.nodeVel(n, d)
            accel[s, j] = ops.nodeAccel(n, d)
        force[s] = _coupling_force(ops, elements, attach.node, attach.dof, m_e)
    ops.wipe()
    u = np.interp(np.arange(n_out) * h_out, np.arange(acc.size) * dt_s, acc)
    return ReferenceSolution(time_s=np.arange(n_out) * h_out, disp_m=disp, vel_m_per_s=vel,
                             acc_m_per_s2=accel, specimen_force_n=force, ground_acc_m_per_s2=u)
