"""Rigid-body dynamics of a tree of revolute joints, allocation-free in numba: ABA, RNEA, CRBA.

The model comes from a URDF through pinocchio (plant_emulator.robots); this module holds its
numbers in one flat float64 vector so the plant's RK4 kernel and ctc's nominal model stay inside
numba with no call back into Python. The algorithms are Featherstone's, in pinocchio's
conventions (spatial vectors (linear, angular), each body's quantities in its joint frame), and
are checked against pinocchio's `aba`, `rnea` and `crba` in tests/test_robots.py.

Layout of the vector `p`: p[0] = n, p[1:4] = gravity (world frame, m/s²), p[4] = the offset of a
second such vector appended to it, the model the robot's own gravity compensation uses (0: none;
`with_gravity_comp`), then one block of `BLOCK` numbers per joint (rows `B_*`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

HEAD = 8
P_COMP = 4  # p[P_COMP]: offset of the gravity-compensation model in p (0: none)
BLOCK = 32
# a joint's block: parent joint (-1: the fixed base), unit axis in the joint frame, the placement
# in the parent's frame at q = 0 (rotation row-major, translation), the body's mass, centre of mass
# and rotational inertia about it (xx, xy, xz, yy, yz, zz), friction (Coulomb N·m, viscous
# N·m·s/rad) and the rotor's armature (kg·m²)
B_PARENT, B_AXIS, B_ROT, B_POS, B_MASS, B_COM, B_INERTIA, B_COULOMB, B_VISCOUS, B_ARMATURE = (
    0, 1, 4, 13, 16, 17, 20, 26, 27, 28)

# the scratch array Z[joint, slot] (shape (n, Z_ROWS)): the joint's transform to its parent now
# (R, t), its velocity v, bias acceleration c, articulated inertia IA, bias force pA, U = IA S, D, u,
# its acceleration a, the rotated 3×3 blocks of an inertia, a temporary, and a slot kept at zero
Z_R, Z_T, Z_V, Z_C, Z_IA, Z_PA, Z_U, Z_D, Z_UU, Z_A, Z_X, Z_TMP, Z_ZERO = (
    0, 9, 12, 18, 24, 60, 66, 72, 73, 74, 80, 116, 125)
Z_ROWS = 126


def pack(parents: list[int], axes: np.ndarray, rotations: np.ndarray, positions: np.ndarray,
         masses: np.ndarray, coms: np.ndarray, inertias: np.ndarray, gravity: np.ndarray,
         coulomb: np.ndarray, viscous: np.ndarray, armature: np.ndarray) -> np.ndarray:
    """The parameter vector of a tree of n revolute joints (shapes: n, n×3, n×3×3, n×3, n, n×3, n×3×3, 3, n, n, n)."""
    n = len(parents)
    p = np.zeros(HEAD + BLOCK * n)
    p[0] = n
    p[1:4] = gravity
    for j in range(n):
        if not -1 <= parents[j] < j:
            raise ValueError(f"joint {j}: parent {parents[j]} must come before it")
        b = HEAD + BLOCK * j
        p[b + B_PARENT] = parents[j]
        a = np.asarray(axes[j], float)
        p[b + B_AXIS:b + B_AXIS + 3] = a / np.linalg.norm(a)
        p[b + B_ROT:b + B_ROT + 9] = np.asarray(rotations[j], float).reshape(9)
        p[b + B_POS:b + B_POS + 3] = positions[j]
        p[b + B_MASS] = masses[j]
        p[b + B_COM:b + B_COM + 3] = coms[j]
        inertia = np.asarray(inertias[j], float)
        p[b + B_INERTIA:b + B_INERTIA + 6] = inertia[0, 0], inertia[0, 1], inertia[0, 2], inertia[1, 1], \
            inertia[1, 2], inertia[2, 2]
        p[b + B_COULOMB] = coulomb[j]
        p[b + B_VISCOUS] = viscous[j]
        p[b + B_ARMATURE] = armature[j]
    return p


@njit(cache=True, nogil=True, error_model="numpy")
def _placement(p: np.ndarray, j: int, qj: float, Z: np.ndarray) -> None:
    """Z's R, t of joint j: its frame in the parent's, M0 · Rot(axis, q_j) (Rodrigues)."""
    b = HEAD + BLOCK * j
    ax, ay, az = p[b + B_AXIS], p[b + B_AXIS + 1], p[b + B_AXIS + 2]
    c = math.cos(qj)
    s = math.sin(qj)
    v = 1.0 - c
    r00 = c + ax * ax * v
    r01 = ax * ay * v - az * s
    r02 = ax * az * v + ay * s
    r10 = ay * ax * v + az * s
    r11 = c + ay * ay * v
    r12 = ay * az * v - ax * s
    r20 = az * ax * v - ay * s
    r21 = az * ay * v + ax * s
    r22 = c + az * az * v
    for r in range(3):
        m0 = p[b + B_ROT + 3 * r]
        m1 = p[b + B_ROT + 3 * r + 1]
        m2 = p[b + B_ROT + 3 * r + 2]
        Z[j, Z_R + 3 * r] = m0 * r00 + m1 * r10 + m2 * r20
        Z[j, Z_R + 3 * r + 1] = m0 * r01 + m1 * r11 + m2 * r21
        Z[j, Z_R + 3 * r + 2] = m0 * r02 + m1 * r12 + m2 * r22
        Z[j, Z_T + r] = p[b + B_POS + r]


@njit(cache=True, nogil=True, error_model="numpy")
def _act_inv(Z: np.ndarray, j: int, src: np.ndarray, src_col: int, src_row: int, dst_row: int) -> None:
    """Z[j, dst_row: +6] = the motion src[src_col, src_row: +6] (parent frame) in joint j's frame.

    w' = Rᵀw, v' = Rᵀ(v − t × w).
    """
    vx, vy, vz = src[src_col, src_row], src[src_col, src_row + 1], src[src_col, src_row + 2]
    wx, wy, wz = src[src_col, src_row + 3], src[src_col, src_row + 4], src[src_col, src_row + 5]
    tx, ty, tz = Z[j, Z_T], Z[j, Z_T + 1], Z[j, Z_T + 2]
    ux = vx - (ty * wz - tz * wy)
    uy = vy - (tz * wx - tx * wz)
    uz = vz - (tx * wy - ty * wx)
    for r in range(3):
        Z[j, dst_row + r] = Z[j, Z_R + r] * ux + Z[j, Z_R + 3 + r] * uy + Z[j, Z_R + 6 + r] * uz
        Z[j, dst_row + 3 + r] = Z[j, Z_R + r] * wx + Z[j, Z_R + 3 + r] * wy + Z[j, Z_R + 6 + r] * wz


@njit(cache=True, nogil=True, error_model="numpy")
def _body_inertia(p: np.ndarray, j: int, Z: np.ndarray, row: int) -> None:
    """Z[j, row: +36] = joint j's 6×6 spatial inertia in its frame, (linear, angular) ordering, + armature on S."""
    b = HEAD + BLOCK * j
    m = p[b + B_MASS]
    cx, cy, cz = p[b + B_COM], p[b + B_COM + 1], p[b + B_COM + 2]
    ixx, ixy, ixz = p[b + B_INERTIA], p[b + B_INERTIA + 1], p[b + B_INERTIA + 2]
    iyy, iyz, izz = p[b + B_INERTIA + 3], p[b + B_INERTIA + 4], p[b + B_INERTIA + 5]
    for k in range(36):
        Z[j, row + k] = 0.0
    Z[j, row + 0] = m
    Z[j, row + 7] = m
    Z[j, row + 14] = m
    # upper right −m[c]×, lower left m[c]×
    Z[j, row + 4] = m * cz   # (0, 4): −m·(−cz)
    Z[j, row + 5] = -m * cy  # (0, 5)
    Z[j, row + 9] = -m * cz  # (1, 3)
    Z[j, row + 11] = m * cx  # (1, 5)
    Z[j, row + 15] = m * cy  # (2, 3)
    Z[j, row + 16] = -m * cx  # (2, 4)
    for r in range(3):
        for c in range(3):
            Z[j, row + 6 * (3 + r) + c] = Z[j, row + 6 * c + 3 + r]
    # lower right I_c − m[c]×[c]× = I_c + m(|c|²1 − c cᵀ)
    cc = cx * cx + cy * cy + cz * cz
    Z[j, row + 21] = ixx + m * (cc - cx * cx)
    Z[j, row + 22] = ixy - m * cx * cy
    Z[j, row + 23] = ixz - m * cx * cz
    Z[j, row + 27] = ixy - m * cy * cx
    Z[j, row + 28] = iyy + m * (cc - cy * cy)
    Z[j, row + 29] = iyz - m * cy * cz
    Z[j, row + 33] = ixz - m * cz * cx
    Z[j, row + 34] = iyz - m * cz * cy
    Z[j, row + 35] = izz + m * (cc - cz * cz)


@njit(cache=True, nogil=True, error_model="numpy")
def _inertia_to_parent(Z: np.ndarray, j: int, src: int, dst_col: int, dst: int) -> None:
    """Z[dst_col, dst: +36] += joint j's spatial inertia Z[j, src: +36] in the parent's frame.

    With blocks [[A, B], [Bᵀ, C]] rotated into the parent's axes (A' = RARᵀ, ...) and T = [t]×:
    [[A', B' − A'T], [(B' − A'T)ᵀ, C' − B'ᵀT + T(B' − A'T)]] (Xᵀ I X without forming X).
    """
    X = Z_X  # 3×3 blocks A', B', C', B'' (row-major, 9 each)
    for blk in range(3):
        r0, c0 = (0, 0) if blk == 0 else ((0, 3) if blk == 1 else (3, 3))
        # tmp = block · Rᵀ, then R · tmp
        for r in range(3):
            for c in range(3):
                acc = 0.0
                for k in range(3):
                    acc += Z[j, src + 6 * (r0 + r) + c0 + k] * Z[j, Z_R + 3 * c + k]
                Z[j, Z_TMP + 3 * r + c] = acc
        for r in range(3):
            for c in range(3):
                acc = 0.0
                for k in range(3):
                    acc += Z[j, Z_R + 3 * r + k] * Z[j, Z_TMP + 3 * k + c]
                Z[j, X + 9 * blk + 3 * r + c] = acc
    tx, ty, tz = Z[j, Z_T], Z[j, Z_T + 1], Z[j, Z_T + 2]
    A, B, C, B2 = X, X + 9, X + 18, X + 27
    for r in range(3):  # B'' = B' − A'T, (A'T)[r] = (a1 tz − a2 ty, a2 tx − a0 tz, a0 ty − a1 tx)
        a0, a1, a2 = Z[j, A + 3 * r], Z[j, A + 3 * r + 1], Z[j, A + 3 * r + 2]
        Z[j, B2 + 3 * r] = Z[j, B + 3 * r] - (a1 * tz - a2 * ty)
        Z[j, B2 + 3 * r + 1] = Z[j, B + 3 * r + 1] - (a2 * tx - a0 * tz)
        Z[j, B2 + 3 * r + 2] = Z[j, B + 3 * r + 2] - (a0 * ty - a1 * tx)
    for c in range(3):
        # column c of B'ᵀT is (row c of B')ᵀ·T ... (B'ᵀT)[r, c] = Σ_k B'[k, r] T[k, c]; T(B'')[r, c] = (t × B''[:, c])_r
        b0, b1, b2 = Z[j, B2 + c], Z[j, B2 + 3 + c], Z[j, B2 + 6 + c]
        tb0 = ty * b2 - tz * b1
        tb1 = tz * b0 - tx * b2
        tb2 = tx * b1 - ty * b0
        for r in range(3):
            bt = 0.0
            if c == 0:
                bt = Z[j, B + 3 + r] * tz - Z[j, B + 6 + r] * ty
            elif c == 1:
                bt = -Z[j, B + r] * tz + Z[j, B + 6 + r] * tx
            else:
                bt = Z[j, B + r] * ty - Z[j, B + 3 + r] * tx
            tbr = tb0 if r == 0 else (tb1 if r == 1 else tb2)
            Z[dst_col, dst + 6 * (3 + r) + 3 + c] += Z[j, C + 3 * r + c] - bt + tbr
    for r in range(3):
        for c in range(3):
            Z[dst_col, dst + 6 * r + c] += Z[j, A + 3 * r + c]
            Z[dst_col, dst + 6 * r + 3 + c] += Z[j, B2 + 3 * r + c]
            Z[dst_col, dst + 6 * (3 + c) + r] += Z[j, B2 + 3 * r + c]


@njit(cache=True, nogil=True, error_model="numpy")
def _force_to_parent(Z: np.ndarray, j: int, src: int, dst_col: int, dst: int) -> None:
    """Z[dst_col, dst: +6] += the force Z[j, src: +6] (joint j's frame) in the parent's (`_force_act`)."""
    fx, fy, fz, nx, ny, nz = _force_act(Z, j, Z[j, src], Z[j, src + 1], Z[j, src + 2], Z[j, src + 3],
                                        Z[j, src + 4], Z[j, src + 5])
    Z[dst_col, dst] += fx
    Z[dst_col, dst + 1] += fy
    Z[dst_col, dst + 2] += fz
    Z[dst_col, dst + 3] += nx
    Z[dst_col, dst + 4] += ny
    Z[dst_col, dst + 5] += nz


@njit(cache=True, nogil=True, error_model="numpy")
def _force_act(Z: np.ndarray, k: int, fx: float, fy: float, fz: float, nx: float, ny: float,
               nz: float) -> tuple[float, float, float, float, float, float]:
    """A force in joint k's frame, in its parent's frame."""
    gx = Z[k, Z_R] * fx + Z[k, Z_R + 1] * fy + Z[k, Z_R + 2] * fz
    gy = Z[k, Z_R + 3] * fx + Z[k, Z_R + 4] * fy + Z[k, Z_R + 5] * fz
    gz = Z[k, Z_R + 6] * fx + Z[k, Z_R + 7] * fy + Z[k, Z_R + 8] * fz
    mx = Z[k, Z_R] * nx + Z[k, Z_R + 1] * ny + Z[k, Z_R + 2] * nz
    my = Z[k, Z_R + 3] * nx + Z[k, Z_R + 4] * ny + Z[k, Z_R + 5] * nz
    mz = Z[k, Z_R + 6] * nx + Z[k, Z_R + 7] * ny + Z[k, Z_R + 8] * nz
    tx, ty, tz = Z[k, Z_T], Z[k, Z_T + 1], Z[k, Z_T + 2]
    return gx, gy, gz, mx + ty * gz - tz * gy, my + tz * gx - tx * gz, mz + tx * gy - ty * gx


@njit(cache=True, nogil=True, error_model="numpy")
def _forward(p: np.ndarray, q: np.ndarray, dq: np.ndarray, Z: np.ndarray, j: int) -> None:
    """Pass 1 for joint j: its placement, v_j = ᵢX_λ v_λ + S q̇_j and c_j = v_j × S q̇_j."""
    b = HEAD + BLOCK * j
    _placement(p, j, q[j], Z)
    par = int(p[b + B_PARENT])
    if par < 0:
        for r in range(6):
            Z[j, Z_V + r] = 0.0
    else:
        _act_inv(Z, j, Z, par, Z_V, Z_V)
    ax, ay, az = p[b + B_AXIS] * dq[j], p[b + B_AXIS + 1] * dq[j], p[b + B_AXIS + 2] * dq[j]
    Z[j, Z_V + 3] += ax
    Z[j, Z_V + 4] += ay
    Z[j, Z_V + 5] += az
    vx, vy, vz = Z[j, Z_V], Z[j, Z_V + 1], Z[j, Z_V + 2]
    wx, wy, wz = Z[j, Z_V + 3], Z[j, Z_V + 4], Z[j, Z_V + 5]
    # v × (0, m_w) = (v_l × m_w, w × m_w)
    Z[j, Z_C] = vy * az - vz * ay
    Z[j, Z_C + 1] = vz * ax - vx * az
    Z[j, Z_C + 2] = vx * ay - vy * ax
    Z[j, Z_C + 3] = wy * az - wz * ay
    Z[j, Z_C + 4] = wz * ax - wx * az
    Z[j, Z_C + 5] = wx * ay - wy * ax


@njit(cache=True, nogil=True, error_model="numpy")
def _inertia_times(Z: np.ndarray, j: int, I: int, src: int, dst: int) -> None:
    """Z[j, dst: +6] = Z[j, I: +36] · Z[j, src: +6]."""
    for r in range(6):
        acc = 0.0
        for k in range(6):
            acc += Z[j, I + 6 * r + k] * Z[j, src + k]
        Z[j, dst + r] = acc


@njit(cache=True, nogil=True, error_model="numpy")
def _bias_force(Z: np.ndarray, j: int, h: int, dst: int) -> None:
    """Z[j, dst: +6] += v_j ×* h with h = Z[j, h: +6]: (w × h_l, w × h_a + v_l × h_l)."""
    vx, vy, vz = Z[j, Z_V], Z[j, Z_V + 1], Z[j, Z_V + 2]
    wx, wy, wz = Z[j, Z_V + 3], Z[j, Z_V + 4], Z[j, Z_V + 5]
    hx, hy, hz = Z[j, h], Z[j, h + 1], Z[j, h + 2]
    ex, ey, ez = Z[j, h + 3], Z[j, h + 4], Z[j, h + 5]
    Z[j, dst] += wy * hz - wz * hy
    Z[j, dst + 1] += wz * hx - wx * hz
    Z[j, dst + 2] += wx * hy - wy * hx
    Z[j, dst + 3] += wy * ez - wz * ey + vy * hz - vz * hy
    Z[j, dst + 4] += wz * ex - wx * ez + vz * hx - vx * hz
    Z[j, dst + 5] += wx * ey - wy * ex + vx * hy - vy * hx


@njit(cache=True, nogil=True, error_model="numpy")
def _base_accel(p: np.ndarray, Z: np.ndarray, j: int, dst: int) -> None:
    """Z[j, dst: +6] = the fixed base's acceleration −g (gravity as a base acceleration), in the base's frame."""
    Z[j, dst] = -p[1]
    Z[j, dst + 1] = -p[2]
    Z[j, dst + 2] = -p[3]
    Z[j, dst + 3] = 0.0
    Z[j, dst + 4] = 0.0
    Z[j, dst + 5] = 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def _parent_accel(p: np.ndarray, Z: np.ndarray, j: int) -> None:
    """Z[j, Z_A: +6] = the parent's acceleration in joint j's frame (the fixed base's: −g)."""
    par = int(p[HEAD + BLOCK * j + B_PARENT])
    if par < 0:
        _base_accel(p, Z, j, Z_TMP)
        _act_inv(Z, j, Z, j, Z_TMP, Z_A)
    else:
        _act_inv(Z, j, Z, par, Z_A, Z_A)


@njit(cache=True, nogil=True, error_model="numpy")
def aba(p: np.ndarray, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, Z: np.ndarray, ddq: np.ndarray) -> None:
    """q̈ = M(q)⁻¹(τ − C(q, q̇)q̇ − G(q)) by the articulated-body algorithm (eq. (1) without friction)."""
    n = int(p[0])
    for j in range(n):
        _forward(p, q, dq, Z, j)
        _body_inertia(p, j, Z, Z_IA)
        _inertia_times(Z, j, Z_IA, Z_V, Z_TMP)  # I v
        for r in range(6):
            Z[j, Z_PA + r] = 0.0
        _bias_force(Z, j, Z_TMP, Z_PA)  # pA = v ×* I v
    for j in range(n - 1, -1, -1):
        b = HEAD + BLOCK * j
        ax, ay, az = p[b + B_AXIS], p[b + B_AXIS + 1], p[b + B_AXIS + 2]
        for r in range(6):  # U = IA S
            Z[j, Z_U + r] = Z[j, Z_IA + 6 * r + 3] * ax + Z[j, Z_IA + 6 * r + 4] * ay + Z[j, Z_IA + 6 * r + 5] * az
        D = ax * Z[j, Z_U + 3] + ay * Z[j, Z_U + 4] + az * Z[j, Z_U + 5] + p[b + B_ARMATURE]
        u = tau[j] - (ax * Z[j, Z_PA + 3] + ay * Z[j, Z_PA + 4] + az * Z[j, Z_PA + 5])
        Z[j, Z_D] = D
        Z[j, Z_UU] = u
        par = int(p[b + B_PARENT])
        if par >= 0:
            for r in range(6):  # Ia = IA − U Uᵀ/D
                for c in range(6):
                    Z[j, Z_IA + 6 * r + c] -= Z[j, Z_U + r] * Z[j, Z_U + c] / D
            _inertia_times(Z, j, Z_IA, Z_C, Z_TMP)  # pa = pA + Ia c + U u/D
            for r in range(6):
                Z[j, Z_PA + r] += Z[j, Z_TMP + r] + Z[j, Z_U + r] * u / D
            _inertia_to_parent(Z, j, Z_IA, par, Z_IA)
            _force_to_parent(Z, j, Z_PA, par, Z_PA)
    for j in range(n):
        b = HEAD + BLOCK * j
        _parent_accel(p, Z, j)
        for r in range(6):
            Z[j, Z_A + r] += Z[j, Z_C + r]
        ua = 0.0
        for r in range(6):
            ua += Z[j, Z_U + r] * Z[j, Z_A + r]
        qdd = (Z[j, Z_UU] - ua) / Z[j, Z_D]
        ddq[j] = qdd
        Z[j, Z_A + 3] += p[b + B_AXIS] * qdd
        Z[j, Z_A + 4] += p[b + B_AXIS + 1] * qdd
        Z[j, Z_A + 5] += p[b + B_AXIS + 2] * qdd


@njit(cache=True, nogil=True, error_model="numpy")
def rnea(p: np.ndarray, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray, Z: np.ndarray, tau: np.ndarray) -> None:
    """τ = M(q)q̈ + C(q, q̇)q̇ + G(q) by the recursive Newton–Euler algorithm (friction not included)."""
    n = int(p[0])
    for j in range(n):
        b = HEAD + BLOCK * j
        _forward(p, q, dq, Z, j)
        _parent_accel(p, Z, j)
        Z[j, Z_A + 3] += p[b + B_AXIS] * ddq[j]
        Z[j, Z_A + 4] += p[b + B_AXIS + 1] * ddq[j]
        Z[j, Z_A + 5] += p[b + B_AXIS + 2] * ddq[j]
        for r in range(6):
            Z[j, Z_A + r] += Z[j, Z_C + r]
        _body_inertia(p, j, Z, Z_IA)
        _inertia_times(Z, j, Z_IA, Z_A, Z_PA)  # f = I a + v ×* I v
        _inertia_times(Z, j, Z_IA, Z_V, Z_TMP)
        _bias_force(Z, j, Z_TMP, Z_PA)
    for j in range(n - 1, -1, -1):
        b = HEAD + BLOCK * j
        tau[j] = (p[b + B_AXIS] * Z[j, Z_PA + 3] + p[b + B_AXIS + 1] * Z[j, Z_PA + 4]
                  + p[b + B_AXIS + 2] * Z[j, Z_PA + 5] + p[b + B_ARMATURE] * ddq[j])
        par = int(p[b + B_PARENT])
        if par >= 0:
            _force_to_parent(Z, j, Z_PA, par, Z_PA)


@njit(cache=True, nogil=True, error_model="numpy")
def crba(p: np.ndarray, q: np.ndarray, Z: np.ndarray, M: np.ndarray) -> None:
    """M(q), symmetric, by the composite-rigid-body algorithm (armature on the diagonal)."""
    n = int(p[0])
    for i in range(n):  # a branched tree's entries of joints on different branches are 0
        for j in range(n):
            M[i, j] = 0.0
    for j in range(n):
        _placement(p, j, q[j], Z)
        _body_inertia(p, j, Z, Z_IA)
    for j in range(n - 1, -1, -1):
        par = int(p[HEAD + BLOCK * j + B_PARENT])
        if par >= 0:
            _inertia_to_parent(Z, j, Z_IA, par, Z_IA)
    for j in range(n):
        b = HEAD + BLOCK * j
        ax, ay, az = p[b + B_AXIS], p[b + B_AXIS + 1], p[b + B_AXIS + 2]
        fx = Z[j, Z_IA + 3] * ax + Z[j, Z_IA + 4] * ay + Z[j, Z_IA + 5] * az
        fy = Z[j, Z_IA + 9] * ax + Z[j, Z_IA + 10] * ay + Z[j, Z_IA + 11] * az
        fz = Z[j, Z_IA + 15] * ax + Z[j, Z_IA + 16] * ay + Z[j, Z_IA + 17] * az
        nx = Z[j, Z_IA + 21] * ax + Z[j, Z_IA + 22] * ay + Z[j, Z_IA + 23] * az
        ny = Z[j, Z_IA + 27] * ax + Z[j, Z_IA + 28] * ay + Z[j, Z_IA + 29] * az
        nz = Z[j, Z_IA + 33] * ax + Z[j, Z_IA + 34] * ay + Z[j, Z_IA + 35] * az
        M[j, j] = ax * nx + ay * ny + az * nz + p[b + B_ARMATURE]
        k = j
        par = int(p[b + B_PARENT])
        while par >= 0:
            fx, fy, fz, nx, ny, nz = _force_act(Z, k, fx, fy, fz, nx, ny, nz)
            k = par
            bk = HEAD + BLOCK * k
            m = p[bk + B_AXIS] * nx + p[bk + B_AXIS + 1] * ny + p[bk + B_AXIS + 2] * nz
            M[k, j] = m
            M[j, k] = m
            par = int(p[bk + B_PARENT])


@njit(cache=True, nogil=True, error_model="numpy")
def bias(p: np.ndarray, q: np.ndarray, dq: np.ndarray, Z: np.ndarray, h: np.ndarray) -> None:
    """h = C(q, q̇)q̇ + G(q) + F(q̇): RNEA at q̈ = 0 plus friction."""
    rnea(p, q, dq, Z[:, Z_ZERO], Z, h)
    for j in range(int(p[0])):
        h[j] += joint_friction(p, j, dq[j])


def with_gravity_comp(p: np.ndarray, nominal: np.ndarray) -> np.ndarray:
    """p with the robot's gravity compensation: its actuators add Ĝ(q) of `nominal` to every command
    (`add_gravity_comp`, held over the period like the command).

    This is the Franka Panda's torque interface (the commanded torque excludes gravity; the robot
    adds its own model's): with a payload the model does not know, Ĝ differs from the true G.
    """
    if p[0] != nominal[0]:
        raise ValueError("the compensation model has another joint count")
    out = np.concatenate([p, nominal])
    out[P_COMP] = p.shape[0]
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def forward(p: np.ndarray, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, Z: np.ndarray, tmp: np.ndarray,
            ddq: np.ndarray) -> None:
    """q̈ = M⁻¹(τ − C q̇ − G − F(q̇)): ABA with friction (tmp: a length-n scratch array)."""
    for j in range(int(p[0])):
        tmp[j] = tau[j] - joint_friction(p, j, dq[j])
    aba(p, q, dq, tmp, Z, ddq)


@njit(cache=True, nogil=True, error_model="numpy")
def add_gravity_comp(p: np.ndarray, q: np.ndarray, Z: np.ndarray, tmp: np.ndarray, tau: np.ndarray) -> None:
    """τ += Ĝ(q) of p's compensation model, if it has one (tmp: a length-n scratch array).

    The robot computes it once a control period, from the q at the period's start, and holds it
    with the command (its own 1 kHz loop), so it costs one RNEA a period.
    """
    off = int(p[P_COMP])
    if off > 0:
        zero = Z[:, Z_ZERO]
        rnea(p[off:], q, zero, zero, Z, tmp)
        for j in range(int(p[0])):
            tau[j] += tmp[j]


@njit(cache=True, nogil=True, error_model="numpy")
def joint_friction(p: np.ndarray, j: int, v: float) -> float:
    """F_j(q̇_j), joint j's Coulomb and viscous friction torque: F_c sign(q̇_j) + F_v q̇_j (N·m)."""
    b = HEAD + BLOCK * j
    return p[b + B_COULOMB] * np.sign(v) + p[b + B_VISCOUS] * v
