"""A 3-storey shear frame whose storeys yield (Steel02 springs), with the vRTHS specimen at floor 1.

Floors of 1000 kg (970.87 kg numerical + the 29.13 kg specimen at floor 1); storeys 1-3 are Steel02
springs (bilinear with Menegotto-Pinto transitions: initial stiffness ``STOREY_K``, yield shear
``STOREY_FY``, 2 % hardening); mass-proportional damping ``a0 M`` (3.6 % at the first mode, 4.5 Hz,
1.4 % at the second; ``a0`` is the mass term of 5 % Rayleigh damping on modes 1 and 2). Only the mass
term: OpenSees' ``zeroLength`` elements take no stiffness-proportional Rayleigh damping unless built
with ``-doRayleigh`` (a first version of this script passed one and OpenSees ignored it). Under 100 % El Centro
the storeys yield: in the OpenSees reference (the complete structure) the peak storey drifts are
6.0, 1.8 and 1.06 times the yield drifts, floor 1 peaks at 7.6 mm and the specimen at 8.9 kN, and
the frame ends with a permanent set (0.1 / 0.46 / 0.52 mm). The specimen in parallel with storey 1
is the default rig's (the vRTHS one: 29.13 kg, 1.19e6 N/m, 0.97 %), linear. Contract: docs/opensees.md.
"""
import math

import numpy as np
import scipy.linalg

FLOOR_MASS_KG = 1000.0
STOREY_K_N_PER_M = (4.0e6, 3.5e6, 2.5e6)
STOREY_FY_N = (5.0e3, 9.0e3, 6.0e3)
HARDENING = 0.02
ZETA = 0.05
SPECIMEN_MASS_KG, SPECIMEN_K_N_PER_M, SPECIMEN_ZETA = 29.13, 1.19e6, 0.0097
GROUND, FLOORS = 10, (1, 2, 3)


def _rayleigh(m, k, zeta):
    w = np.sqrt(scipy.linalg.eigh(k, m, eigvals_only=True))[:2]
    a1 = 2 * zeta / (w[0] + w[1])
    return zeta * 2 * w[0] * w[1] / (w[0] + w[1]), a1   # a0 (mass), a1 (initial stiffness)


def _initial_k():
    """Elastic stiffness of the complete structure (storeys + specimen), for the damping."""
    k = np.zeros((3, 3))
    for i, ks in enumerate(STOREY_K_N_PER_M):
        k[i, i] += ks
        if i > 0:
            k[i - 1, i - 1] += ks
            k[i - 1, i] -= ks
            k[i, i - 1] -= ks
    k[0, 0] += SPECIMEN_K_N_PER_M
    return k


def build(ops):
    ops.model("basic", "-ndm", 1, "-ndf", 1)
    ops.node(GROUND, 0.0)
    ops.fix(GROUND, 1)
    for i, n in enumerate(FLOORS):
        ops.node(n, 0.0, "-mass", FLOOR_MASS_KG - (SPECIMEN_MASS_KG if i == 0 else 0.0))
    below = (GROUND,) + FLOORS[:-1]
    for i, (a, b) in enumerate(zip(below, FLOORS)):
        ops.uniaxialMaterial("Steel02", i + 1, STOREY_FY_N[i], STOREY_K_N_PER_M[i], HARDENING, 18.0, 0.925, 0.15)
        ops.element("zeroLength", i + 1, a, b, "-mat", i + 1, "-dir", 1)
    # the mass term of 5 % Rayleigh damping on modes 1-2 of the complete structure (module notes)
    a0, _ = _rayleigh(np.eye(3) * FLOOR_MASS_KG, _initial_k(), ZETA)
    ops.rayleigh(a0, 0.0, 0.0, 0.0)
    return {"node": 1, "dof": 1, "floors": [(n, 1) for n in FLOORS], "system": "BandGeneral"}


def specimen(ops, node, dof):
    c_e = 2 * SPECIMEN_ZETA * math.sqrt(SPECIMEN_K_N_PER_M * SPECIMEN_MASS_KG)
    ops.uniaxialMaterial("Elastic", 100, SPECIMEN_K_N_PER_M, c_e)
    ops.element("zeroLength", 100, GROUND, node, "-mat", 100, "-dir", dof)
    ops.mass(node, ops.nodeMass(node, dof) + SPECIMEN_MASS_KG)
    return {"elements": [100]}
