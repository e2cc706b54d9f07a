"""The simulator's phone: truth plus noise, in the link's wire format, through the real core."""

from __future__ import annotations

import numpy as np
import pytest

from app.frames import geodetic_to_ned
from app.measurements import PhoneGpsFix, PhoneImuSample
from app.phone_link.config import PhoneLinkSettings
from app.phone_link.core import PhoneLinkCore, PhoneMeasurement
from sim.phone import DEFAULT_ORIGIN, SimPhone, SimPhoneConfig, exchange
from sim.road import Car, CarState, Road, RoadSegment, SpeedProfile

VEHICLE_OFFSET_S = 500.0
"""Vehicle clock = simulation time + this (the phone's clocks have their own offsets)."""


def run_lockstep(
    config: SimPhoneConfig, duration_s: float = 40.0, dt_s: float = 0.01, seed: int = 7
) -> tuple[list[PhoneMeasurement], dict[int, CarState], PhoneLinkCore, SimPhone]:
    t = [VEHICLE_OFFSET_S]
    out: list[PhoneMeasurement] = []

    def sink(m: PhoneMeasurement) -> bool:
        out.append(m)
        return True

    core = PhoneLinkCore(PhoneLinkSettings(), sink, clock=lambda: t[0])
    phone = SimPhone(core.token, config=config, rng=np.random.default_rng(seed))
    road = Road(segments=(RoadSegment(300.0), RoadSegment(400.0, 1 / 150.0), RoadSegment(2000.0)))
    car = Car(road, SpeedProfile(target_speed_m_s=50 / 3.6))
    truth: dict[int, CarState] = {}
    for _ in range(int(duration_s / dt_s)):
        state = car.step(dt_s)
        t[0] = state.t_s + VEHICLE_OFFSET_S
        truth[round(state.t_s / dt_s)] = state
        exchange(phone, core, state)
    return out, truth, core, phone


def _truth_at(truth: dict[int, CarState], t_vehicle_s: float, dt_s: float = 0.01) -> CarState:
    return truth[round((t_vehicle_s - VEHICLE_OFFSET_S) / dt_s)]


@pytest.mark.parametrize("time_base", ["epoch", "mono"])
def test_noise_free_phone_delivers_the_truth_at_its_true_time(time_base: str) -> None:
    config = SimPhoneConfig(with_noise=False, time_base=time_base)  # type: ignore[arg-type]
    out, truth, core, phone = run_lockstep(config)
    assert core.stats.rejected_total == 0
    fixes = [m for m in out if isinstance(m, PhoneGpsFix)]
    imus = [m for m in out if isinstance(m, PhoneImuSample)]
    assert len(fixes) >= 38 and len(imus) >= 990
    for fix in fixes:
        state = _truth_at(truth, fix.t_s)  # a KeyError here would mean a wrongly mapped time
        p = geodetic_to_ned(fix.lat_deg, fix.lon_deg, fix.alt_m, DEFAULT_ORIGIN)
        np.testing.assert_allclose(p, state.p_ned_m, atol=1e-6)
        assert fix.t_arrival_s is not None
        assert fix.t_arrival_s - fix.t_s == pytest.approx(config.gps_latency_s[0], abs=0.011)
    for imu in imus:
        np.testing.assert_allclose(imu.a_ned_m_s2, _truth_at(truth, imu.t_s).a_ned_m_s2, atol=1e-9)
    # drift 20 ppm: the mapped times stay within a millisecond of the truth's
    for m in fixes + imus:
        k = (m.t_s - VEHICLE_OFFSET_S) / 0.01
        assert abs(k - round(k)) * 0.01 < 1e-3


def test_noisy_phone_errors_match_its_noise_model() -> None:
    config = SimPhoneConfig()
    out, truth, core, phone = run_lockstep(config, duration_s=120.0)
    assert core.stats.rejected_total == 0
    fixes = [m for m in out if isinstance(m, PhoneGpsFix)]
    imus = [m for m in out if isinstance(m, PhoneImuSample)]
    err_ne = np.array(
        [
            geodetic_to_ned(f.lat_deg, f.lon_deg, f.alt_m, DEFAULT_ORIGIN)[:2]
            - _truth_at(truth, f.t_s).p_ned_m[:2]
            for f in fixes
        ]
    )
    sigma = float(np.hypot(config.gps_bias_sigma_m, config.gps_white_sigma_m))
    rms = float(np.sqrt(np.mean(err_ne**2)))
    assert 0.3 * sigma < rms < 2.0 * sigma
    a_err = np.array([m.a_ned_m_s2 - _truth_at(truth, m.t_s).a_ned_m_s2 for m in imus])
    assert abs(float(a_err.mean())) < 0.05
    assert float(a_err.std()) == pytest.approx(config.imu_sigma_m_s2, rel=0.05)
    delays = [f.t_arrival_s - f.t_s for f in fixes if f.t_arrival_s is not None]
    lo, hi = config.gps_latency_s
    assert lo - 0.011 <= min(delays) and max(delays) <= hi + 0.011
