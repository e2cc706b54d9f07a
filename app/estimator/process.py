"""Process model: constant acceleration with white jerk, ZOH-discretised (paper §3.1).

The paper's 18-state model is F = diag(F_m, F_a), F_m = F_a = F3 (x) I3 and
Q = diag(q_w_m, q_w_a) (x) Q0 (x) I3. Because every block is a Kronecker product with I3,
the three NED axes never mix: per axis the state is the k-vector
[p_m, v_m, a_m, p_a, v_a, a_a(, b(, c))] with k = 6 (paper), 7 (with the GPS bias b, a
random walk) or 8 (and the phone IMU's bias c, a random walk). The full state index of
block ``j`` on axis ``i`` is ``3 j + i``, which is exactly the layout of
:mod:`app.estimator.state` (P_M = 0:3, V_M = 3:6, ...).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from app.frames import FloatArray

# Per-axis block indices (block j of the state lives at full indices 3j .. 3j+2).
BLK_P_M, BLK_V_M, BLK_A_M, BLK_P_A, BLK_V_A, BLK_A_A, BLK_B, BLK_C = range(8)
K_PAPER = 6
K_WITH_BIAS = 7
K_WITH_IMU_BIAS = 8


def F3(dt_s: float) -> FloatArray:
    """One vehicle, one axis: [[1, T, T^2/2], [0, 1, T], [0, 0, 1]] (3, 3)."""
    T = dt_s
    return np.array([[1.0, T, 0.5 * T * T], [0.0, 1.0, T], [0.0, 0.0, 1.0]])


def Q0(dt_s: float) -> FloatArray:
    """ZOH jerk-noise covariance per unit PSD (3, 3), paper §3.1."""
    T = dt_s
    T2, T3, T4, T5 = T * T, T**3, T**4, T**5
    return np.array(
        [
            [T5 / 20.0, T4 / 8.0, T3 / 6.0],
            [T4 / 8.0, T3 / 3.0, T2 / 2.0],
            [T3 / 6.0, T2 / 2.0, T],
        ]
    )


def F_axis(dt_s: float, k: int) -> FloatArray:
    """Per-axis transition (k, k): diag(F3, F3) and 1 for each bias random walk (k > 6)."""
    F = np.eye(k)
    f3 = F3(dt_s)
    F[0:3, 0:3] = f3
    F[3:6, 3:6] = f3
    return F


def Q_axis(
    dt_s: float, q_w_m: float, q_w_a: float, q_b: float, k: int, q_c: float = 0.0
) -> FloatArray:
    """Per-axis process noise (k, k): diag(q_w_m Q0, q_w_a Q0), q_b T for the GPS bias and
    q_c T for the IMU bias."""
    Q = np.zeros((k, k))
    q0 = Q0(dt_s)
    Q[0:3, 0:3] = q_w_m * q0
    Q[3:6, 3:6] = q_w_a * q0
    if k > BLK_B:
        Q[BLK_B, BLK_B] = q_b * dt_s
    if k > BLK_C:
        Q[BLK_C, BLK_C] = q_c * dt_s
    return Q


def F_paper(dt_s: float) -> FloatArray:
    """The paper's 18x18 F = diag(F_m, F_a), F_m = F_a = F3 (x) I3."""
    Fm = np.kron(F3(dt_s), np.eye(3))
    F = np.zeros((18, 18))
    F[0:9, 0:9] = Fm
    F[9:18, 9:18] = Fm
    return F


def Q_paper(dt_s: float, q_w_m: float, q_w_a: float) -> FloatArray:
    """The paper's 18x18 Q = diag(q_w_m, q_w_a) (x) Q0 (x) I3."""
    return np.kron(np.diag([q_w_m, q_w_a]), np.kron(Q0(dt_s), np.eye(3)))


def full_index(k: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Index arrays mapping per-axis (axis, block) to the full state index 3 block + axis.

    Returns ``(rows, cols)`` of shape (3 k k,) ordered as (axis, block_i, block_j), so that
    ``P_full[rows, cols] = P_axes.ravel()`` scatters a (3, k, k) stack into (3k, 3k).
    """
    a, bi, bj = np.meshgrid(np.arange(3), np.arange(k), np.arange(k), indexing="ij")
    return (3 * bi + a).ravel().astype(np.intp), (3 * bj + a).ravel().astype(np.intp)


def axes_to_full(x_axes: FloatArray, P_axes: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Per-axis x (3, k), P (3, k, k) to the full x (3k,), P (3k, 3k) of the paper's layout."""
    k = x_axes.shape[1]
    x = np.asarray(x_axes).T.reshape(3 * k).copy()
    rows, cols = full_index(k)
    P = np.zeros((3 * k, 3 * k))
    P[rows, cols] = P_axes.ravel()
    return x, P


def full_to_axes(x: FloatArray, P: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Full x (3k,), P (3k, 3k) to per-axis x (3, k), P (3, k, k); cross-axis terms dropped."""
    k = x.shape[0] // 3
    rows, cols = full_index(k)
    return x.reshape(k, 3).T.copy(), P[rows, cols].reshape(3, k, k)
