"""The cut gate, the sigma-based blind floor and the vertical speed limits (issue #3)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.airframe import AirframeSettings
from app.estimator.state import N_PAPER_STATES, P_A, P_M, Estimate
from app.guidance.config import GuidanceSettings, MissionSettings
from app.guidance.controller import GuidanceController, GuidanceMode
from app.mission import MissionContext, MissionInputs, MissionState, Situation, at_cut_height

DT = 0.02
AF = AirframeSettings()
GS = GuidanceSettings()
PAD_DOWN = -1.5


def rel(
    u_h: tuple[float, float] = (0.0, 0.0),
    h: float = 3.0,
    sigma_z_m: float = 0.0,
    u_dot_h: tuple[float, float] = (0.0, 0.0),
    v_pad_down: float = 0.0,
    v_pad_h: tuple[float, float] = (0.0, 0.0),
) -> Estimate:
    """Drone h above a pad at the origin; the relative height's 1-sigma is sigma_z_m."""
    x = np.zeros(N_PAPER_STATES)
    p_a = np.array([0.0, 0.0, PAD_DOWN])
    x[P_A] = p_a
    x[P_M] = p_a - np.array([u_h[0], u_h[1], h])
    x[12:15] = (v_pad_h[0], v_pad_h[1], v_pad_down)
    x[3:6] = np.array([v_pad_h[0] - u_dot_h[0], v_pad_h[1] - u_dot_h[1], v_pad_down])
    P = np.eye(N_PAPER_STATES) * 1e-6
    P[P_A.start + 2, P_A.start + 2] = sigma_z_m**2
    return Estimate(0.0, x, P)


def test_blind_floor_grows_with_the_height_sigma_and_is_capped() -> None:
    # The altitude floor off (0 m above the origin, below this pad): the sigma rule alone.
    c = GuidanceController(GS.model_copy(update={"blind_floor_altitude_m": 0.0}), AF)
    assert c.blind_floor_m(rel(sigma_z_m=0.0)) == pytest.approx(GS.blind_floor_height_m)
    # 3 m + 2 x 1.25 m = 5.5 m > the 4 m fixed floor
    assert c.blind_floor_m(rel(sigma_z_m=1.25)) == pytest.approx(
        GS.tracking_height_m + GS.blind_floor_sigma_k * 1.25, abs=1e-4
    )
    assert c.blind_floor_m(rel(sigma_z_m=50.0)) == pytest.approx(GS.blind_floor_max_m)


def _pad_at(e: Estimate, pad_down_m: float) -> Estimate:
    """The same relative state with the pad (and the drone with it) moved to pad_down_m."""
    x = e.x.copy()
    dz = pad_down_m - float(x[P_A][2])
    x[P_A.start + 2] += dz
    x[P_M.start + 2] += dz
    return Estimate(e.t_s, x, e.P)


def test_blind_floor_keeps_the_drone_above_the_origin_whatever_the_pads_estimate() -> None:
    """Blind, the floor is also blind_floor_altitude_m above the NED origin: a pad estimated
    metres too low (phone GPS) cannot take the drone down to the car."""
    c = GuidanceController(GS, AF)
    A = GS.blind_floor_altitude_m
    sigma_floor = GS.blind_floor_max_m  # sigma 50 m: the capped sigma rule
    # Pad 1.5 m above the origin: A - 1.5 above it, if that beats the sigma rule.
    assert c.blind_floor_m(rel(sigma_z_m=50.0)) == pytest.approx(max(sigma_floor, A - 1.5))
    # Pad estimated 6 m below the origin: A + 6 above it (the drone A above the origin).
    low = _pad_at(rel(sigma_z_m=50.0), 6.0)
    assert c.blind_floor_m(low) == pytest.approx(A + 6.0)
    # Pad estimated 10 m above the origin: the altitude floor is below it, the sigma rule holds.
    high = _pad_at(rel(sigma_z_m=50.0), -10.0)
    assert c.blind_floor_m(high) == pytest.approx(sigma_floor)
    # NaN pad height: never a NaN floor.
    x = low.x.copy()
    x[P_A.start + 2] = math.nan
    assert c.blind_floor_m(Estimate(0.0, x, low.P)) == pytest.approx(sigma_floor)


def test_blind_track_holds_the_altitude_floor_and_a_tag_fix_releases_it() -> None:
    """TRACK over a pad estimated 5 m below the origin (truth: 1.5 m above it): blind, the
    drone settles blind_floor_altitude_m above the origin; with a tag fix it tracks."""
    c = GuidanceController(GS, AF)
    pad_down = 5.0
    h = GS.approach_altitude_m + pad_down  # the drone 10 m above the origin
    for k in range(2500):
        e = _pad_at(rel(h=h, sigma_z_m=50.0), pad_down)
        out = c.update(k * DT, e, GuidanceMode.TRACK, tag_age_s=None)
        h = out.height_ref_m
        assert pad_down - h <= -GS.blind_floor_altitude_m + 1e-9  # never below A
    assert pad_down - h == pytest.approx(-GS.blind_floor_altitude_m, abs=1e-3)
    for k in range(2500, 4000):
        e = _pad_at(rel(h=h, sigma_z_m=0.05), pad_down)
        out = c.update(k * DT, e, GuidanceMode.TRACK, tag_age_s=0.05)
        h = out.height_ref_m
    assert h == pytest.approx(GS.tracking_height_m)


def test_a_tag_fix_that_raises_the_pads_estimate_never_lifts_the_drone() -> None:
    """Blind over a pad estimated 9 m too low the reference sits at the altitude floor,
    9 + 7 m above that estimate; the first tag fix moves the pad up by 9 m. The reference
    restarts from the drone's height (straight-50kmh seed 34 climbed 10 m, lost the tag
    and hovered blind for 35 s before this)."""
    c = GuidanceController(GS, AF)
    pad_true_down, wrong_down = -1.5, 7.5
    z_m = -GS.blind_floor_altitude_m  # the drone at the floor, 5.5 m above the true pad
    k = 0
    for k in range(200):
        e = _pad_at(rel(h=wrong_down - z_m, sigma_z_m=10.0), wrong_down)
        c.update(k * DT, e, GuidanceMode.TRACK, tag_age_s=None)
    for k in range(200, 400):
        e = _pad_at(rel(h=pad_true_down - z_m, sigma_z_m=0.05), pad_true_down)
        out = c.update(k * DT, e, GuidanceMode.TRACK, tag_age_s=0.03)
        z_ref = pad_true_down - out.height_ref_m
        assert z_ref >= z_m - 1e-9  # never above the drone: no climb
        z_m = z_ref  # the drone follows its reference
    assert out.height_ref_m < pad_true_down + GS.blind_floor_altitude_m


def test_a_jump_of_the_pads_estimate_never_takes_the_drone_below_the_altitude_floor() -> None:
    """A first GPS altitude moves the pad's estimate 15 m down in one tick (rendezvous seed
    94): the reference's altitude stays at or above blind_floor_altitude_m at once, where
    slewing up from below at 1 m/s took the drone to 2.3 m over the roof."""
    c = GuidanceController(GS, AF)
    pad_down, z_m = -1.5, -11.5
    for k in range(600):
        if k == 100:
            pad_down += 15.0
        e = _pad_at(rel(u_h=(30.0, 0.0), h=pad_down - z_m, sigma_z_m=20.0), pad_down)
        out = c.update(k * DT, e, GuidanceMode.APPROACH, tag_age_s=None)
        z_ref = pad_down - out.height_ref_m
        assert z_ref <= -GS.blind_floor_altitude_m + 1e-9
        z_m = z_ref


def test_blind_approach_holds_the_altitude_floor() -> None:
    """The approach flies approach_altitude_m above a pad known from GPS alone: over a pad
    estimated 8 m too low it keeps the drone blind_floor_altitude_m above the origin
    (gps-rendezvous-30m seed 54 flew 0.7 m under the roof's height before this)."""
    c = GuidanceController(GS, AF)
    pad_down = 6.5  # estimate; the pad is in truth 1.5 m above the origin
    h = 11.5 + pad_down  # starting 11.5 m above the origin
    for k in range(2500):
        e = _pad_at(rel(u_h=(30.0, 0.0), h=h, sigma_z_m=20.0), pad_down)
        out = c.update(k * DT, e, GuidanceMode.APPROACH, tag_age_s=None)
        h = out.height_ref_m
        assert pad_down - h <= -GS.blind_floor_altitude_m + 1e-9
    assert pad_down - h == pytest.approx(-GS.blind_floor_altitude_m, abs=1e-3)
    # Over a well-estimated pad the approach height rules.
    c = GuidanceController(GS, AF)
    h = GS.approach_altitude_m
    for k in range(500):
        out = c.update(k * DT, rel(u_h=(30.0, 0.0), h=h), GuidanceMode.APPROACH, tag_age_s=None)
        h = out.height_ref_m
    assert h == pytest.approx(GS.approach_altitude_m)


def _descend(c: GuidanceController, h0: float, n: int, **kw: object) -> list[float]:
    h, hs = h0, []
    for k in range(n):
        e = rel(h=h, **kw)  # type: ignore[arg-type]
        out = c.update(k * DT, e, GuidanceMode.DESCEND, tag_age_s=0.05)
        h = out.height_ref_m
        hs.append(h)
    return hs


def test_cut_gate_pauses_the_descent_below_the_gate_height_when_off_centre() -> None:
    c = GuidanceController(GS, AF)
    hs = _descend(c, 1.0, 400, u_h=(GS.cut_gate_error_m + 0.05, 0.0))
    # Stops within the easing distance v^2 / 2a below the gate height, never reaches the cut.
    ease = GS.descent_rate_m_s**2 / (2.0 * GS.height_ref_accel_m_s2)
    assert min(hs) >= GS.cut_gate_height_m - ease - 1e-9
    assert min(hs) > GS.cut_height_m
    assert hs[-1] == pytest.approx(hs[-2])
    out = c.update(400 * DT, rel(h=hs[-1], u_h=(0.15, 0.0)), GuidanceMode.DESCEND, 0.05)
    assert out.descent_paused and not out.cut_gate_open and not out.at_cut_height


def test_cut_gate_open_when_centred_slow_and_tag_recent() -> None:
    c = GuidanceController(GS, AF)
    hs = _descend(c, 1.0, 400, u_h=(0.02, 0.0))
    assert min(hs) <= GS.cut_height_m
    e = rel(h=0.1, u_h=(0.02, 0.0))
    assert c.cut_gate_open(e, 0.05, 0.01)
    assert not c.cut_gate_open(e, GS.cut_gate_tag_age_s + 0.01, 0.01)  # tag too old
    assert not c.cut_gate_open(e, None, 0.01)  # never seen
    assert not c.cut_gate_open(rel(h=0.1, u_dot_h=(0.5, 0.0)), 0.05, 0.01)  # too fast
    # Slow: up to cut_gate_tilt_min_deg passes (gusts need a few degrees).
    assert c.cut_gate_open(e, 0.05, math.radians(GS.cut_gate_tilt_min_deg) - 0.001)
    assert not c.cut_gate_open(e, 0.05, math.radians(GS.cut_gate_tilt_min_deg) + 0.001)
    # At 50 km/h the drag needs atan(k_d v^2 / m g) of tilt: the margin is on top of it.
    v = 50.0 / 3.6
    drag = math.atan2(AF.drag_kd_kg_per_m * v * v, AF.mass_kg * 9.80665)
    fast = rel(h=0.1, u_h=(0.02, 0.0), v_pad_h=(v, 0.0))
    margin = math.radians(GS.cut_gate_tilt_margin_deg)
    assert c.cut_gate_open(fast, 0.05, drag + margin - 0.001)
    assert not c.cut_gate_open(fast, 0.05, drag + margin + 0.001)


def test_a_jump_of_the_pad_height_never_commands_a_dive() -> None:
    """The reference 5 m below the drone (a first tag fix corrects the pad's height): the
    descent speed asked for is limited to max_descent_correction_m_s."""
    c = GuidanceController(GS, AF)
    out = c.update(0.0, rel(h=3.0), GuidanceMode.TRACK, tag_age_s=0.0)
    out = c.update(DT, rel(h=8.0), GuidanceMode.TRACK, tag_age_s=0.0)
    # Hovering (vz = 0): a_z = K_d * v_max (down), not K_p * 5 m.
    assert out.a_cmd_ned_m_s2[2] == pytest.approx(GS.vz_kd_1_s * GS.max_descent_correction_m_s)
    assert out.a_cmd_ned_m_s2[2] < GS.vz_kp_1_s2 * 5.0


def test_blind_track_does_not_follow_the_pads_vertical_velocity() -> None:
    """Blind, a pad 'rising' at 2 m/s (phone GPS only) moves the drone at most
    blind_max_vz_m_s; with a recent tag fix the pad's velocity is followed."""
    c = GuidanceController(GS, AF)
    e = rel(h=GS.blind_floor_max_m, v_pad_down=-2.0)
    c.update(0.0, e, GuidanceMode.TRACK, tag_age_s=None)
    out = c.update(DT, e, GuidanceMode.TRACK, tag_age_s=None)
    # the drone moves with the pad (v_m = v_a): a_z = K_d (vz_cmd - vz), |vz_cmd| <= limit
    vz_cmd = out.a_cmd_ned_m_s2[2] / GS.vz_kd_1_s + (-2.0)
    assert abs(vz_cmd) <= GS.blind_max_vz_m_s + 1e-9


def _situation(**kw: object) -> Situation:
    base: dict[str, object] = dict(
        t_s=10.0,
        armed=True,
        in_air=True,
        height_above_pad_m=GS.cut_height_m - 0.01,
        horizontal_error_m=0.05,
        rel_speed_m_s=0.1,
        tag_age_s=0.05,
        cut_gate_open=True,
    )
    base.update(kw)
    return Situation(
        MissionInputs(**base),  # type: ignore[arg-type]
        MissionContext(state=MissionState.DESCENT),
        MissionSettings(),
        GS,
    )


def test_mission_cuts_at_cut_height_with_a_recent_tag_and_a_bounded_error() -> None:
    """At the cut height the gear is centimetres over the pad: within cut_max_error_m the
    mission cuts even when guidance's stricter gate (which pauses the descent above) is shut."""
    assert at_cut_height(_situation())
    assert at_cut_height(_situation(cut_gate_open=False))
    assert not at_cut_height(
        _situation(horizontal_error_m=MissionSettings().cut_max_error_m + 0.01)
    )
    assert not at_cut_height(_situation(tag_age_s=MissionSettings().cut_max_tag_age_s + 0.1))
    assert at_cut_height(_situation(tag_age_s=GS.cut_gate_tag_age_s + 0.1))  # gate is stricter
    assert not at_cut_height(_situation(tag_age_s=None))
    assert not at_cut_height(_situation(height_above_pad_m=GS.cut_height_m + 0.05))


def test_the_measured_tilt_closes_the_cut_gate() -> None:
    """The attitude freezes when the motors stop: the vehicle's reported tilt must be at most
    cut_max_tilt_deg, whatever the commanded tilt (the attitude loop lags the command)."""
    c = GuidanceController(GS, AF)
    e = rel(h=0.1, u_h=(0.02, 0.0))
    limit = math.radians(GS.cut_max_tilt_deg)
    assert c.cut_gate_open(e, 0.05, 0.01, measured_tilt_rad=None)
    assert c.cut_gate_open(e, 0.05, 0.01, measured_tilt_rad=limit - 0.001)
    assert not c.cut_gate_open(e, 0.05, 0.01, measured_tilt_rad=limit + 0.001)


def test_a_pause_for_the_gate_holds_above_the_pause_height_then_the_cut_comes() -> None:
    """Below cut_pause_height_m with the gate shut (tilted), the reference climbs back to
    cut_pause_height_m and holds; once the tilt is back under the limit it reaches the cut."""
    c = GuidanceController(GS, AF)
    tilted = math.radians(GS.cut_max_tilt_deg) + 0.02
    h, hs = GS.cut_height_m + 0.03, []
    for k in range(300):
        out = c.update(k * DT, rel(h=h, u_h=(0.02, 0.0)), GuidanceMode.DESCEND, 0.05, None, tilted)
        h = out.height_ref_m
        hs.append(h)
        assert not out.cut_gate_open and out.descent_paused
    assert min(hs) > GS.cut_height_m
    assert hs[-1] == pytest.approx(GS.cut_pause_height_m, abs=1e-3)
    for k in range(300, 600):
        out = c.update(k * DT, rel(h=h, u_h=(0.02, 0.0)), GuidanceMode.DESCEND, 0.05, None, 0.1)
        h = out.height_ref_m
    assert h <= GS.cut_height_m


def test_mission_never_cuts_while_the_vehicle_is_too_tilted_until_the_gear_touches() -> None:
    ms = MissionSettings()
    limit = math.radians(GS.cut_max_tilt_deg)
    above = ms.touch_height_m + 0.005  # at the cut height, the gear not yet on the pad
    assert at_cut_height(_situation(height_above_pad_m=above, tilt_rad=limit - 0.001))
    assert at_cut_height(_situation(height_above_pad_m=above, tilt_rad=None))  # not reported
    assert not at_cut_height(_situation(height_above_pad_m=above, tilt_rad=limit + 0.001))
    # The gear on the pad: the contact has happened, running motors are worse than any tilt.
    on_pad = ms.touch_height_m - 0.005
    assert at_cut_height(_situation(height_above_pad_m=on_pad, tilt_rad=limit + 0.1))
    assert not at_cut_height(
        _situation(height_above_pad_m=on_pad, tilt_rad=limit + 0.1, horizontal_error_m=0.3)
    )


def test_the_kill_is_sent_a_little_before_the_cut_height() -> None:
    """cut_lead_s of the final descent early: the tick and the kill's latency."""
    ms = MissionSettings()
    lead_m = GS.final_descent_rate_m_s * ms.cut_lead_s
    assert lead_m > 0.01
    assert at_cut_height(_situation(height_above_pad_m=GS.cut_height_m + lead_m - 0.001))
    assert not at_cut_height(_situation(height_above_pad_m=GS.cut_height_m + lead_m + 0.001))
