"""The vRTHS benchmark partition (Silva et al. 2020, Case 1) as an OpenSees model script.

Three floors of 1000 kg, the benchmark's stiffness matrix, 5 % modal damping; the specimen
(29.13 kg, 1.19e6 N/m, 0.97 %) at floor 1 is the experimental part. The same structure as
``preset = "vrths_case1"`` (controller/substructure/models.py), written the way a lab writes an
OpenSees model: 1-D nodes, zero-length springs/dashpots. The condensed stiffness matrix is not
tridiagonal, so it is realised as springs between every pair of floors (``k_ij = −K_ij``) and from
each floor to the ground (``k_i0 = Σ_j K_ij``); some are negative, which is fine for a linear model.
The same for the damping matrix (``Elastic`` material's ``eta``). Contract: docs/opensees.md.
"""
import numpy as np
import scipy.linalg

FLOOR_MASS_KG = 1000.0
ZETA = 0.05
K_N_PER_M = 1e7 * np.array([[2.6055, -2.3134, 0.5937],
                            [-2.3134, 3.2561, -1.4420],
                            [0.5937, -1.4420, 0.9267]])
SPECIMEN_MASS_KG, SPECIMEN_K_N_PER_M, SPECIMEN_ZETA = 29.13, 1.19e6, 0.0097
GROUND, FLOORS = 10, (1, 2, 3)


def _modal_damping(m, k, zeta):
    w2, phi = scipy.linalg.eigh(k, m)          # mass-normalised modes
    c = m @ phi @ np.diag(2 * zeta * np.sqrt(w2)) @ phi.T @ m
    return 0.5 * (c + c.T)


def _pair_elements(ops, k, c, first_tag):
    """zeroLength elements whose assembled stiffness and damping are the matrices k and c."""
    n, tag = k.shape[0], first_tag
    for i in range(n):
        for j in range(i, n):
            kij, cij = (k[i].sum(), c[i].sum()) if i == j else (-k[i, j], -c[i, j])
            if kij == 0.0 and cij == 0.0:
                continue
            a = GROUND if i == j else FLOORS[i]
            ops.uniaxialMaterial("Elastic", tag, kij, cij)
            ops.element("zeroLength", tag, a, FLOORS[j], "-mat", tag, "-dir", 1)
            tag += 1


def build(ops):
    m = np.eye(3) * FLOOR_MASS_KG
    c = _modal_damping(m, K_N_PER_M, ZETA)
    c_e = 2 * SPECIMEN_ZETA * np.sqrt(SPECIMEN_K_N_PER_M * SPECIMEN_MASS_KG)
    k_num, c_num = K_N_PER_M.copy(), c.copy()
    k_num[0, 0] -= SPECIMEN_K_N_PER_M          # the numerical part: K - K_E, C - C_E, M - M_E
    c_num[0, 0] -= c_e
    ops.model("basic", "-ndm", 1, "-ndf", 1)
    ops.node(GROUND, 0.0)
    ops.fix(GROUND, 1)
    for i, n in enumerate(FLOORS):
        mass = FLOOR_MASS_KG - (SPECIMEN_MASS_KG if i == 0 else 0.0)
        ops.node(n, 0.0, "-mass", mass)
    _pair_elements(ops, k_num, c_num, 1)
    return {"node": 1, "dof": 1, "floors": [(n, 1) for n in FLOORS], "system": "FullGeneral"}


def specimen(ops, node, dof):
    c_e = 2 * SPECIMEN_ZETA * np.sqrt(SPECIMEN_K_N_PER_M * SPECIMEN_MASS_KG)
    ops.uniaxialMaterial("Elastic", 100, SPECIMEN_K_N_PER_M, c_e)
    ops.element("zeroLength", 100, GROUND, node, "-mat", 100, "-dir", dof)
    ops.mass(node, ops.nodeMass(node, dof) + SPECIMEN_MASS_KG)
    return {"elements": [100]}
