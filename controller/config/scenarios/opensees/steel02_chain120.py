"""A 120-DOF model for the multi-rate engine: a 120-storey shear chain of Steel02 springs.

Not a building anyone designs, but the size of the numerical substructures labs run in OpenSees
(tens to hundreds of DOF): its CentralDifference step costs ~0.13 ms at the median here but several
ms at p99 on a loaded machine (docs/benchmarks.md), more than a 1 ms control period. Floors of
1000 kg (the specimen's 29.13 kg part of floor 1), storey stiffness 8e6 N/m at the ground to 2e6 N/m
at the top, yield shears from 30 kN to 6 kN, 2 % hardening.

Damping: 5 % of the first mode (0.16 Hz) on the mass (``a0 M``; 1.9 % at the second mode, less
above). Stiffness-proportional damping would also shrink central difference's stability limit to
``(2/ω)(√(1+ξ²) − ξ)``; OpenSees' ``zeroLength`` elements take none unless built with ``-doRayleigh``
(a first version passed 1e-3 s and OpenSees ignored it). The default rig's vRTHS specimen at floor 1.
Contract: docs/opensees.md.
"""
import math

import numpy as np
import scipy.linalg

N = 120
FLOOR_MASS_KG = 1000.0
STOREY_K_N_PER_M = np.linspace(8.0e6, 2.0e6, N)
STOREY_FY_N = np.linspace(3.0e4, 0.6e4, N)
HARDENING, ZETA = 0.02, 0.05
SPECIMEN_MASS_KG, SPECIMEN_K_N_PER_M, SPECIMEN_ZETA = 29.13, 1.19e6, 0.0097
GROUND = 0


def _damping():
    """a0: 5 % of mode 1 on the mass (see the module notes)."""
    k = np.zeros((N, N))
    for i, ks in enumerate(STOREY_K_N_PER_M):
        k[i, i] += ks
        if i > 0:
            k[i - 1, i - 1] += ks
            k[i - 1, i] -= ks
            k[i, i - 1] -= ks
    k[0, 0] += SPECIMEN_K_N_PER_M
    w1 = math.sqrt(scipy.linalg.eigh(k, np.eye(N) * FLOOR_MASS_KG, eigvals_only=True, subset_by_index=[0, 0])[0])
    return 2 * ZETA * w1


def build(ops):
    ops.model("basic", "-ndm", 1, "-ndf", 1)
    ops.node(GROUND, 0.0)
    ops.fix(GROUND, 1)
    for i in range(1, N + 1):
        ops.node(i, 0.0, "-mass", FLOOR_MASS_KG - (SPECIMEN_MASS_KG if i == 1 else 0.0))
        ops.uniaxialMaterial("Steel02", i, float(STOREY_FY_N[i - 1]), float(STOREY_K_N_PER_M[i - 1]), HARDENING,
                             18.0, 0.925, 0.15)
        ops.element("zeroLength", i, i - 1, i, "-mat", i, "-dir", 1)
    ops.rayleigh(_damping(), 0.0, 0.0, 0.0)
    return {"node": 1, "dof": 1, "floors": [(1, 1), (2, 1), (3, 1), (N, 1)], "system": "BandGeneral"}


def specimen(ops, node, dof):
    c_e = 2 * SPECIMEN_ZETA * math.sqrt(SPECIMEN_K_N_PER_M * SPECIMEN_MASS_KG)
    ops.uniaxialMaterial("Elastic", 10000, SPECIMEN_K_N_PER_M, c_e)
    ops.element("zeroLength", 10000, GROUND, node, "-mat", 10000, "-dir", dof)
    ops.mass(node, ops.nodeMass(node, dof) + SPECIMEN_MASS_KG)
    return {"elements": [10000]}
