"""GNSS bias between phone and drone, and the ellipsoid/AMSL altitude offset.

The same seeded drive is run twice: with an unbiased phone GPS and with a phone that is
3 m north and 30 m high (its altitude above the ellipsoid against PX4's AMSL). The Kalman
filter is linear, so the difference of the two relative estimates is the filter's
response to the offsets alone: the "pull". The tag is seen from about 20 s and lost in
30 .. 36 s.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from app.estimator.config import EstimatorSettings
from app.estimator.observation import MeasurementKind
from app.estimator.state import P_A, P_M
from app.estimator.status import Reason
from sim.synthetic import DriveConfig, DriveRun, make_drive, run_drive

CFG = DriveConfig(duration_s=36.0, gps_bias_ned_m=(0.0, 0.0, 0.0), camera_off_s=(30.0, 36.0))
BIASED = dataclasses.replace(CFG, gps_bias_ned_m=(3.0, 0.0, 0.0), gps_alt_datum_offset_m=30.0)
OURS = EstimatorSettings()
PAPER_NO_GATE = EstimatorSettings(gps_bias_states=False, gate_gps_sigma=1e3)
PAPER_GATED = EstimatorSettings(gps_bias_states=False)


def _runs(s: EstimatorSettings, seed: int) -> tuple[np.ndarray, np.ndarray, DriveRun]:
    """(time (K,), pull (K,), the biased run)."""
    a = run_drive(make_drive(CFG, s, seed), s)
    b = run_drive(make_drive(BIASED, s, seed), s)
    assert np.array_equal(a.index, b.index)
    rel_a = a.x[:, P_A] - a.x[:, P_M]
    rel_b = b.x[:, P_A] - b.x[:, P_M]
    return a.index * 0.01, np.linalg.norm(rel_b - rel_a, axis=1), b


def _first_seen(seed: int) -> float:
    d = make_drive(CFG, OURS, seed)
    return float(d.t_s[np.argmax(d.tag_seen > 0)])


@pytest.mark.parametrize("seed", [1, 2])
def test_offsets_do_not_pull_the_relative_estimate_once_the_tag_is_seen(seed: int) -> None:
    t, pull, run = _runs(OURS, seed)
    t_seen = _first_seen(seed)
    assert 15.0 < t_seen < 25.0
    seen = (t >= t_seen + 2.0) & (t < 30.0)
    lost = t >= 30.0
    assert pull[seen].max() < 0.05
    assert pull[lost].max() < 0.3  # 6 s on GPS alone, on the learnt bias
    # every fix is fused, and the camera made the bias observable
    c = run.estimator.counters
    assert c.rejected_total(MeasurementKind.PHONE_GPS) == 0
    e = run.estimator.estimate()
    sigma = np.sqrt(np.diag(e.P)[18:21])
    assert np.all(np.abs(e.gps_bias_ned_m - [3.0, 0.0, -30.0]) <= 3.0 * sigma)  # NED: up is -D
    assert np.all(sigma < [1.0, 1.0, 2.0])


def test_the_paper_filter_is_pulled_or_refuses_the_gps() -> None:
    """Without the bias states the offsets pull the relative estimate by metres as soon as
    the tag is lost (the paper's filter has no gate); with our gates they are refused once
    the tag is seen, which the mission's inconsistency failsafe would count against it."""
    t, pull, _ = _runs(PAPER_NO_GATE, 1)
    assert pull[t >= 30.0].max() > 1.0
    t, pull, run = _runs(PAPER_GATED, 1)
    assert pull[t >= 30.0].max() > 1.0
    refused = run.estimator.counters.rejected[(MeasurementKind.PHONE_GPS, Reason.INNOVATION_GATE)]
    assert refused >= 5


@pytest.mark.parametrize("datum_m", [-32.0, 32.0])
def test_a_phone_altitude_datum_goes_into_the_bias_not_the_pad(datum_m: float) -> None:
    """A browser's ellipsoidal altitude is tens of metres off PX4's AMSL (-32 m near
    Montreal). On GPS alone that offset must go into the bias state, not into the pad's
    altitude: guidance flies its heights above the estimated pad, and a pad estimated
    30 m below the road takes the drone down 30 m before any tag is seen. The pull of the
    datum on the pad's altitude (same seed, with and without it) stays a small fraction of
    it; the pad's altitude error is the prior's (``init_sigma_pad_down_m``), and said."""
    base = dataclasses.replace(CFG, camera=False, gps_bias_ned_m=(0.0, 0.0, 0.0))
    off = dataclasses.replace(base, gps_alt_datum_offset_m=datum_m)
    a = run_drive(make_drive(base, OURS, 3), OURS)
    d = make_drive(off, OURS, 3)
    b = run_drive(d, OURS)
    pull = b.x[:, P_A][:, 2] - a.x[:, P_A][:, 2]
    assert np.abs(pull).max() < 0.1 * abs(datum_m), np.abs(pull).max()
    err_down = b.x[:, P_A][:, 2] - d.p_a[b.index, 2]
    sigma_down = np.sqrt(b.P[:, P_A, P_A][:, 2, 2])
    assert sigma_down[-1] <= 1.2 * OURS.init_sigma_pad_down_m
    assert np.all(np.abs(err_down) <= 3.0 * sigma_down)


def test_the_filter_learns_a_phone_imu_bias_on_gps_alone() -> None:
    """A phone accelerometer 0.15 m/s^2 off (per axis) on GPS alone: the IMU bias states
    (24 states) learn it within 3 sigma, and the pad's estimated velocity stays closer to
    the truth than the 21-state filter's, which takes the bias for the car accelerating."""
    cfg = dataclasses.replace(
        CFG, camera=False, gps_bias_ned_m=(0.0, 0.0, 0.0), imu_bias_ned_m_s2=(0.15, -0.15, 0.1)
    )
    without = EstimatorSettings(imu_bias_states=False)
    errors = {}
    for name, s in (("with", OURS), ("without", without)):
        d = make_drive(cfg, s, 3)
        run = run_drive(d, s)
        t = run.index * 0.01
        late = t >= 20.0
        v_true = d.v_a[run.index]
        errors[name] = float(np.sqrt(np.mean((run.x[late, 12:14] - v_true[late, :2]) ** 2)))
        if name == "with":
            e = run.estimator.estimate()
            assert e.x.shape == (24,)
            sigma = np.sqrt(np.diag(e.P)[21:24])
            assert np.all(np.abs(e.imu_bias_ned_m_s2 - [0.15, -0.15, 0.1]) <= 3.0 * sigma)
            assert np.all(sigma < 0.1)
        else:
            assert run.estimator.estimate().x.shape == (21,)
    assert errors["with"] < 0.8 * errors["without"]
