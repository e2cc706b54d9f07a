"""Measurement models (paper §3.2), one file per sensor.

Each model file has two pure functions: ``*_observation`` turns a typed measurement into
the rows the filter fuses (:class:`~app.estimator.observation.Observation`), and
``*_model`` gives, from the state x (n,) and covariance P (n, n), the innovation y (m,),
its covariance S (m, m), H (m, n) and R (m, m) of the paper's dense form.
"""

from __future__ import annotations

from dataclasses import dataclass

from app.estimator.kalman import innovation
from app.estimator.observation import Observation, dense
from app.frames import FloatArray


@dataclass(frozen=True, slots=True)
class ModelOutput:
    """Innovation y (m,), its covariance S (m, m), H (m, n), R (m, m) and z (m,)."""

    y: FloatArray
    S: FloatArray
    H: FloatArray
    R: FloatArray
    z: FloatArray


def model_output(obs: Observation, x: FloatArray, P: FloatArray) -> ModelOutput:
    """The dense form of ``obs`` against x (n,), P (n, n): y = z - H x, S = H P H' + R."""
    z, R, H = dense(obs, x.shape[0])
    y, S = innovation(x, P, z, R, H)
    return ModelOutput(y, S, H, R, z)
