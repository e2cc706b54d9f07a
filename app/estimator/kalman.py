"""Pure Kalman filter steps on dense arrays (filterpy style): the reference implementation.

The flight filter runs the same equations in the block form of :mod:`app.estimator.block`;
tests check the two against each other and against filterpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.frames import FloatArray


@dataclass(frozen=True, slots=True)
class UpdateResult:
    """Posterior ``x`` (n,), ``P`` (n, n); innovation ``y`` (m,), its covariance ``S`` (m, m),
    gain ``K`` (n, m) and the normalised innovation squared ``nis`` = y' S^-1 y."""

    x: FloatArray
    P: FloatArray
    y: FloatArray
    S: FloatArray
    K: FloatArray
    nis: float


def predict(
    x: FloatArray, P: FloatArray, F: FloatArray, Q: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Prediction. x (n,), P (n, n), F (n, n), Q (n, n) -> (x, P)."""
    # x = F x
    x_new = F @ x
    # P = F P F' + Q
    P_new = F @ P @ F.T + Q
    return x_new, P_new


def innovation(
    x: FloatArray, P: FloatArray, z: FloatArray, R: FloatArray, H: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Innovation y (m,) and its covariance S (m, m) of z (m,) with H (m, n), R (m, m)."""
    # y = z - H x
    y = z - H @ x
    # S = H P H' + R
    S = H @ P @ H.T + R
    return y, S


def update(
    x: FloatArray, P: FloatArray, z: FloatArray, R: FloatArray, H: FloatArray
) -> UpdateResult:
    """Measurement update in Joseph form. x (n,), P (n, n), z (m,), R (m, m), H (m, n)."""
    y, S = innovation(x, P, z, R, H)
    S_inv = np.linalg.inv(S)
    # K = P H' S^-1
    K = P @ H.T @ S_inv
    # x = x + K y
    x_new = x + K @ y
    # P = (I - K H) P (I - K H)' + K R K'   (Joseph form: symmetric PSD for any K)
    I_KH = np.eye(x.shape[0]) - K @ H
    P_new = I_KH @ P @ I_KH.T + K @ R @ K.T
    return UpdateResult(x_new, P_new, y, S, K, float(y @ S_inv @ y))
