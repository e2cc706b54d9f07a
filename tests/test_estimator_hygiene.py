"""Numerical hygiene: P stays symmetric positive definite over a 30-minute flight."""

from __future__ import annotations

import numpy as np
import pytest

from app.estimator.config import EstimatorSettings
from app.estimator.filter import RelativeEstimator
from app.frames import ned_to_geodetic
from app.measurements import (
    CameraId,
    FlightPhase,
    InsMeasurement,
    PhoneGpsFix,
    PhoneImuSample,
)
from sim.synthetic import ORIGIN, _look_at

W = 2 * np.pi / 60.0  # a gentle weave with a 60 s period
N_TICKS = 180_000


def _pad(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = np.array([13.9 * t, 20.0 * np.sin(W * t), -1.5 + 2.0 * np.sin(0.5 * W * t)])
    v = np.array([13.9, 20.0 * W * np.cos(W * t), W * np.cos(0.5 * W * t)])
    a = np.array([0.0, -20.0 * W * W * np.sin(W * t), -0.5 * W * W * np.sin(0.5 * W * t)])
    return p, v, a


@pytest.mark.slow
def test_thirty_minutes_keep_P_symmetric_positive_definite() -> None:
    s = EstimatorSettings()
    rng = np.random.default_rng(30)
    est = RelativeEstimator(s, ORIGIN)
    off = np.array([0.0, 0.0, -2.5])
    worst_asym, worst_eig, n_checks = 0.0, np.inf, 0
    from app.measurements import TagDetection

    for i in range(N_TICKS):  # 1800 s at 100 Hz
        t = i * 0.01
        p, v, a = _pad(t)
        if i == 90_000:
            est.set_phase(FlightPhase.LANDING)
        if i % 2 == 0:
            n9 = rng.normal(size=9)
            est.fuse(
                InsMeasurement(t, p + off + 0.05 * n9[:3], v + 0.1 * n9[3:6], a + 0.3 * n9[6:])
            )
        if i % 4 == 0:
            est.fuse(PhoneImuSample(t, a + 0.6 * rng.normal(size=3)))
        if i % 3 == 0 and (i // 6000) % 2 == 1:  # the tag seen one minute in two
            rel = off + 0.2 * rng.normal(size=3)
            R = _look_at(p + off, p)
            est.fuse(TagDetection(t, CameraId.GIMBAL, R.T @ (-rel), R))
        if i % 100 == 0:
            lat, lon, alt = ned_to_geodetic(p + rng.normal(size=3) * [2.0, 2.0, 5.0], ORIGIN)
            speed = float(np.hypot(v[0], v[1]))
            est.fuse(PhoneGpsFix(t, lat, lon, alt, 3.0, 5.0, speed, float(np.arctan2(v[1], v[0]))))
        est.predict(t)
        if i % 6000 == 5999:
            P = est.estimate().P
            assert np.isfinite(P).all()
            worst_asym = max(worst_asym, float(np.abs(P - P.T).max() / np.abs(P).max()))
            worst_eig = min(worst_eig, float(np.linalg.eigvalsh(P).min()))
            n_checks += 1
    assert n_checks == 30
    assert worst_asym <= 1e-15
    assert worst_eig > 0.0
    e = est.estimate()
    p, _, _ = _pad(e.t_s)
    assert np.linalg.norm(e.p_rel_ned_m - (-off)) < 3.0
    assert est.counters.rejected_total() < 0.01 * sum(est.counters.fused.values())
