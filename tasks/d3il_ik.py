"""D3IL's Cartesian IK controller for the Panda (spec sections 5.1-5.2, E1-E13), compiled with numba.

The IK reads neither the simulated joints nor the TCP: from its own joint vector `q_ik` and
an env step's setpoint it gives the joint targets of all 35 physics steps of that step, so
it runs once per env step for a whole batch, before any physics. Each episode's row is
computed by the same scalar code on its own, so a row's result does not depend on the batch
it is in nor on the thread count (`prange` splits rows across threads). No fastmath.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

# numba's default OpenMP layer leaves spinning threads behind that slow torch's own OpenMP
# pool 30x when the policy runs right after the IK (measured: 0.09 s -> 2.7 s per 480-row
# call); the workqueue layer has no spinning workers.
numba.config.THREADING_LAYER = "workqueue"

# The URDF chain of D3IL's IK model: joint placement translation t_i, roll of the placement
# rotation (its pitch and yaw are 0), then Rz(q_i); after joint 6 the tool frame.
_HALF_PI_URDF = 1.57079632679  # the URDF's literal, not pi/2
JOINT_T = np.array([[0, 0, 0.333], [0, 0, 0], [0, -0.316, 0], [0.0825, 0, 0], [-0.0825, 0.384, 0], [0, 0, 0],
                    [0.088, 0, 0]], dtype=np.float64)
JOINT_ROLL = np.array([0.0, -_HALF_PI_URDF, _HALF_PI_URDF, _HALF_PI_URDF, -_HALF_PI_URDF, _HALF_PI_URDF,
                       _HALF_PI_URDF])
TOOL_T = np.array([0.0, 0.0, 0.212])  # flange 0.107 + grasp target 0.105
TOOL_YAW = -0.785398163397


def _rx(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


JOINT_R = np.stack([_rx(a) for a in JOINT_ROLL])
TOOL_R = np.array([[np.cos(TOOL_YAW), -np.sin(TOOL_YAW), 0.0], [np.sin(TOOL_YAW), np.cos(TOOL_YAW), 0.0],
                   [0.0, 0.0, 1.0]])

K_X = np.array([200.0, 200.0, 800.0, 30.0, 30.0, 30.0])
CLIP_POS, CLIP_ROT = 0.01, 0.1
IK_DAMPING = 1e-12  # lambda of E10
SV_MIN, SV_MAX = 0.01, 100.0
K_NULL = 40.0
Q_REST = np.array([0.0, 0.174, 0.0, -0.872, 0.0, 1.222, 0.785])
CLIP_NULL = 0.2
QDOT_MAX = 3.0
IK_RATE = 0.001  # eta
IK_ITERATIONS = 3
Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX = np.array([2.8973, 1.7628, 2.0, -0.0698, 2.8973, 3.7525, 2.8973])


@njit(cache=True, nogil=True)
def _fk(q, joint_t, joint_r, tool_t, tool_r, origins, axes, p, rot):
    """E1-E3 for one joint vector: fills joint origins/axes (7,3), tool position p (3), rotation rot (3,3)."""
    r = np.eye(3)
    pos = np.zeros(3)
    m = np.empty((3, 3))
    for i in range(7):
        for a in range(3):
            pos[a] += r[a, 0] * joint_t[i, 0] + r[a, 1] * joint_t[i, 1] + r[a, 2] * joint_t[i, 2]
        for a in range(3):
            for b in range(3):
                m[a, b] = r[a, 0] * joint_r[i, 0, b] + r[a, 1] * joint_r[i, 1, b] + r[a, 2] * joint_r[i, 2, b]
        c, s = np.cos(q[i]), np.sin(q[i])
        for a in range(3):
            r[a, 0] = m[a, 0] * c + m[a, 1] * s
            r[a, 1] = -m[a, 0] * s + m[a, 1] * c
            r[a, 2] = m[a, 2]
        for a in range(3):
            origins[i, a] = pos[a]
            axes[i, a] = r[a, 2]
    for a in range(3):
        p[a] = pos[a] + r[a, 0] * tool_t[0] + r[a, 1] * tool_t[1] + r[a, 2] * tool_t[2]
        for b in range(3):
            rot[a, b] = r[a, 0] * tool_r[0, b] + r[a, 1] * tool_r[1, b] + r[a, 2] * tool_r[2, b]


@njit(cache=True, nogil=True)
def _quaternion(r, out):
    """E4 (Eigen's branches): out = [w, x, y, z] of rotation r."""
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        w = np.sqrt(trace + 1.0) / 2.0
        out[0] = w
        out[1] = (r[2, 1] - r[1, 2]) / (4 * w)
        out[2] = (r[0, 2] - r[2, 0]) / (4 * w)
        out[3] = (r[1, 0] - r[0, 1]) / (4 * w)
        return
    i = 0
    if r[1, 1] > r[0, 0]:
        i = 1
    if r[2, 2] > r[i, i]:
        i = 2
    j = (i + 1) % 3
    k = (j + 1) % 3
    s = np.sqrt(r[i, i] - r[j, j] - r[k, k] + 1.0)
    out[0] = (r[k, j] - r[j, k]) / (2 * s)
    out[1 + i] = s / 2
    out[1 + j] = (r[j, i] + r[i, j]) / (2 * s)
    out[1 + k] = (r[k, i] + r[i, k]) / (2 * s)


@njit(cache=True, nogil=True)
def _cholesky(a, low):
    """low = lower Cholesky factor of the 6x6 a; False if a is not positive definite."""
    n = a.shape[0]
    for i in range(n):
        for j in range(i + 1):
            s = a[i, j]
            for k in range(j):
                s -= low[i, k] * low[j, k]
            if i == j:
                if s <= 0.0:
                    return False
                low[i, i] = np.sqrt(s)
            else:
                low[i, j] = s / low[j, j]
    return True


@njit(cache=True, nogil=True)
def _clipped_solve(a, rhs, out, low, shifted):
    """E10 then A^-1 rhs: singular values of the SPD a clipped to [SV_MIN, SV_MAX].

    An SPD matrix's singular values are its eigenvalues, so the SVD is needed only where one
    may lie outside the range: trace(a) > SV_MAX, or a - SV_MIN I not positive definite.
    Elsewhere a Cholesky solve gives the same inverse.
    """
    n = a.shape[0]
    trace = 0.0
    for i in range(n):
        trace += a[i, i]
    for i in range(n):
        for j in range(n):
            shifted[i, j] = a[i, j] - (SV_MIN if i == j else 0.0)
    if trace <= SV_MAX and _cholesky(shifted, low) and _cholesky(a, low):
        y = np.empty(n)
        for i in range(n):
            s = rhs[i]
            for k in range(i):
                s -= low[i, k] * y[k]
            y[i] = s / low[i, i]
        for i in range(n - 1, -1, -1):
            s = y[i]
            for k in range(i + 1, n):
                s -= low[k, i] * out[k]
            out[i] = s / low[i, i]
        return
    u, sv, vt = np.linalg.svd(a)
    # a = U S V^T, so a^-1 rhs = V S^-1 U^T rhs
    tmp = np.empty(n)
    for k in range(n):
        s = 0.0
        for i in range(n):
            s += u[i, k] * rhs[i]
        tmp[k] = s / min(max(sv[k], SV_MIN), SV_MAX)
    for i in range(n):
        s = 0.0
        for k in range(n):
            s += vt[k, i] * tmp[k]
        out[i] = s


@njit(cache=True, nogil=True)
def _ik_iterations(q, target, quat, joint_t, joint_r, tool_t, tool_r, k_x, q_rest, q_min, q_max):
    """E6-E12: three IK iterations on q (7,) in place toward target (3,) and unit quat (4,)."""
    origins = np.empty((7, 3))
    axes = np.empty((7, 3))
    p = np.empty(3)
    rot = np.empty((3, 3))
    rho = np.empty(4)
    d = quat.copy()
    jac = np.empty((6, 7))
    xdot = np.empty(6)
    a = np.empty((6, 6))
    low = np.zeros((6, 6))
    shifted = np.empty((6, 6))
    sol = np.empty(6)
    resid = np.empty(6)
    qd0 = np.empty(7)
    qd = np.empty(7)
    for _ in range(IK_ITERATIONS):
        _fk(q, joint_t, joint_r, tool_t, tool_r, origins, axes, p, rot)
        _quaternion(rot, rho)
        for i in range(7):
            dx, dy, dz = p[0] - origins[i, 0], p[1] - origins[i, 1], p[2] - origins[i, 2]
            ax, ay, az = axes[i, 0], axes[i, 1], axes[i, 2]
            jac[0, i] = ay * dz - az * dy
            jac[1, i] = az * dx - ax * dz
            jac[2, i] = ax * dy - ay * dx
            jac[3, i], jac[4, i], jac[5, i] = ax, ay, az
        minus, plus = 0.0, 0.0
        for c in range(4):
            minus += (rho[c] - d[c]) ** 2
            plus += (rho[c] + d[c]) ** 2
        if np.sqrt(minus) > np.sqrt(plus):  # E7: the sign flip persists for the step's later iterations
            for c in range(4):
                d[c] = -d[c]
        rw, rx, ry, rz = rho[0], rho[1], rho[2], rho[3]
        dw, dx, dy, dz = d[0], d[1], d[2], d[3]
        e_r0 = rw * dx - dw * rx - rz * dy + ry * dz
        e_r1 = rw * dy - dw * ry + rz * dx - rx * dz
        e_r2 = rw * dz - dw * rz - ry * dx + rx * dy
        for c in range(3):
            xdot[c] = k_x[c] * min(max(target[c] - p[c], -CLIP_POS), CLIP_POS)
        xdot[3] = k_x[3] * min(max(e_r0, -CLIP_ROT), CLIP_ROT)
        xdot[4] = k_x[4] * min(max(e_r1, -CLIP_ROT), CLIP_ROT)
        xdot[5] = k_x[5] * min(max(e_r2, -CLIP_ROT), CLIP_ROT)
        for r in range(6):
            for c in range(6):
                s = 0.0
                for k in range(7):
                    s += jac[r, k] * jac[c, k]
                a[r, c] = s + (IK_DAMPING if r == c else 0.0)
        for k in range(7):
            qd0[k] = K_NULL * min(max(q_rest[k] - q[k], -CLIP_NULL), CLIP_NULL)
        for r in range(6):
            s = 0.0
            for k in range(7):
                s += jac[r, k] * qd0[k]
            resid[r] = xdot[r] - s
        _clipped_solve(a, resid, sol, low, shifted)
        norm = 0.0
        for k in range(7):
            s = 0.0
            for r in range(6):
                s += jac[r, k] * sol[r]
            qd[k] = s + qd0[k]
            norm += qd[k] * qd[k]
        norm = np.sqrt(norm)
        if norm > QDOT_MAX:
            for k in range(7):
                qd[k] = qd[k] * QDOT_MAX / norm
        for k in range(7):
            q[k] = min(max(q[k] + IK_RATE * qd[k], q_min[k]), q_max[k])


@njit(cache=True, nogil=True, parallel=True)
def _joint_targets(q_ik, target, quat, nsub, dt, joint_t, joint_r, tool_t, tool_r, k_x, q_rest, q_min, q_max,
                   q_des, qd_des):
    n = q_ik.shape[0]
    for e in prange(n):
        q = q_ik[e].copy()
        for j in range(nsub):
            prev = q.copy()
            _ik_iterations(q, target[e], quat[e], joint_t, joint_r, tool_t, tool_r, k_x, q_rest, q_min, q_max)
            for k in range(7):
                q_des[j, e, k] = q[k]
                qd_des[j, e, k] = (q[k] - prev[k]) / dt  # E13
        q_ik[e] = q


def joint_targets(q_ik: np.ndarray, target: np.ndarray, quat: np.ndarray, nsub: int, dt: float):
    """The (nsub, n, 7) joint targets and velocities of one env step (E13), and the new q_ik (n, 7)."""
    q = np.ascontiguousarray(q_ik, dtype=np.float64).copy()
    n = q.shape[0]
    q_des, qd_des = np.empty((nsub, n, 7)), np.empty((nsub, n, 7))
    _joint_targets(q, np.ascontiguousarray(target, dtype=np.float64), np.ascontiguousarray(quat, dtype=np.float64),
                   nsub, dt, JOINT_T, JOINT_R, TOOL_T, TOOL_R, K_X, Q_REST, Q_MIN, Q_MAX, q_des, qd_des)
    return q_des, qd_des, q


@njit(cache=True)
def _tool_pose(q, joint_t, joint_r, tool_t, tool_r, p_out, rot_out):
    origins = np.empty((7, 3))
    axes = np.empty((7, 3))
    for e in range(q.shape[0]):
        _fk(q[e], joint_t, joint_r, tool_t, tool_r, origins, axes, p_out[e], rot_out[e])


def tool_pose(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics of the IK chain: tool positions (n, 3) and rotations (n, 3, 3)."""
    q = np.ascontiguousarray(np.atleast_2d(q), dtype=np.float64)
    p, rot = np.empty((len(q), 3)), np.empty((len(q), 3, 3))
    _tool_pose(q, JOINT_T, JOINT_R, TOOL_T, TOOL_R, p, rot)
    return p, rot
