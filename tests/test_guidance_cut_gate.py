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
    c = GuidanceController(GS, AF)
    assert c.blind_floor_m(rel(sigma_z_m=0.0)) == pytest.approx(GS.blind_floor_height_m)
    # 3 m + 2 x 1.25 m = 5.5 m > the 4 m fixed floor
    assert c.blind_floor_m(rel(sigma_z_m=1.25)) == pytest.approx(
        GS.tracking_height_m + GS.blind_floor_sigma_k * 1.25, abs=1e-4
    )
    assert c.blind_floor_m(rel(sigma_z_m=50.0)) == pytest.approx(GS.blind_floor_max_m)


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
    assert not at_cut_height(_situation(tag_age_s=GS.cut_gate_tag_age_s + 0.1))
    assert not at_cut_height(_situation(tag_age_s=None))
    assert not at_cut_height(_situation(height_above_pad_m=GS.cut_height_m + 0.05))
