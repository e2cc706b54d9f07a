"""Rendered cameras in a simulation loop: a scripted descent over the moving pad with real
detection, the rendered source behind the capture interface, attitude interpolation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.camera.capture import CaptureThread
from app.camera.gimbal import pointing_command
from app.camera.pipeline import AttitudeBuffer, CameraPipeline
from app.config import load_settings
from app.frames import R_ned_from_body, R_ned_from_gimbal_cam
from app.measurements import CameraId
from sim.render import (
    CameraRenderer,
    CameraSimulator,
    PadPose,
    R_ned_from_pad,
    RenderedCameraSource,
    RenderOptions,
    Scene,
    WorldTruth,
    load_models,
)
from sim.road import Car, Road, SpeedProfile


def test_scripted_descent_detections_match_truth_within_sigma() -> None:
    cam = load_settings().camera
    sim = CameraSimulator(cam, seed=2)
    car = Car(Road(heading0_rad=0.4), SpeedProfile(target_speed_m_s=13.9, accel_m_s2=50.0))
    car.speed_m_s = 13.9
    dt, steps = 0.1, 60
    pitch_g, yaw_g = -0.5, 0.4
    start = np.array([-6.0, 0.8, -4.5])  # pad frame: behind, right, above
    end = np.array([0.0, 0.0, -0.2])
    errs: dict[CameraId, list[np.ndarray]] = {CameraId.GIMBAL: [], CameraId.BOTTOM: []}
    sigmas: dict[CameraId, list[float]] = {CameraId.GIMBAL: [], CameraId.BOTTOM: []}
    for k in range(steps):
        state = car.step(dt)
        s = k / (steps - 1)
        rel_pad = start + (end - start) * min(1.0, s * 1.15)
        R_np = R_ned_from_pad(state.heading_rad)
        p_body = state.p_ned_m + R_np @ rel_pad
        R_nb = R_ned_from_body(0.05 * math.sin(k * 0.7), -0.2 + 0.1 * s, state.heading_rad)
        # The gimbal follows the true line of sight (the filter's stand-in), rate limited.
        los = state.p_ned_m - p_body
        cmd = pointing_command(pitch_g, yaw_g, state.heading_rad, dt, cam.pointing, los_ned_m=los)
        pitch_g, yaw_g = cmd.pitch_rad, cmd.yaw_rad
        truth = WorldTruth(
            state.t_s,
            p_body,
            R_nb,
            (0.0, pitch_g, yaw_g),
            PadPose(state.p_ned_m, R_np, state.heading_rad),
        )
        for det in sim.observe(truth):
            assert det.sigma_m is not None and det.t_s == state.t_s
            assert det.lever_arm_body_m is not None
            lever = R_nb @ np.asarray(det.lever_arm_body_m)
            rel_meas = -det.R_ned_from_cam @ det.p_tag_cam_m - lever  # p_m - p_a (§3.2)
            errs[det.camera].append(rel_meas - (p_body - state.p_ned_m))
            sigmas[det.camera].append(det.sigma_m)
    assert len(errs[CameraId.GIMBAL]) >= 35
    assert len(errs[CameraId.BOTTOM]) >= 10
    for c in (CameraId.GIMBAL, CameraId.BOTTOM):
        e = np.abs(np.array(errs[c]))
        sig = np.array(sigmas[c])[:, None]
        z = e / sig
        assert np.mean(z < 3.0) >= 0.95, (c, np.max(z))
        assert float(np.sqrt(np.mean(z**2))) < 1.5
        assert float(np.max(e)) < 0.25


def test_rendered_source_behind_capture_thread_feeds_the_pipeline() -> None:
    cam = load_settings().camera
    gm, _ = load_models(cam)
    renderer = CameraRenderer(gm, Scene(cam.pad))
    t = {"now": 10.0}

    def clock() -> float:
        return t["now"]

    def truth(t_s: float) -> WorldTruth:
        pad = PadPose(np.array([13.9 * t_s, 0.0, -1.5]), R_ned_from_pad(0.0), 0.0)
        body = pad.p_ned_m + np.array([-3.0, 0.0, -2.5])
        return WorldTruth(t_s, body, np.eye(3), (0.0, -math.atan2(2.5, 3.0), 0.0), pad)

    src = RenderedCameraSource(CameraId.GIMBAL, renderer, cam, truth, clock, realtime=False)
    src.open()
    f1, f2 = src.read(), src.read()
    assert f1 is not None and f2 is not None
    assert f2.t_s - f1.t_s == pytest.approx(1.0 / cam.gimbal.rate_hz)
    cap = CaptureThread(src, "gimbal", clock=clock, stall_timeout_s=5.0)
    cap.start()
    try:
        frame = cap.wait_next(5.0)
    finally:
        cap.stop()
    assert frame is not None and frame.image.shape == (360, 640)
    pipe = CameraPipeline(CameraId.GIMBAL, gm, cam)
    R = R_ned_from_gimbal_cam(0.0, -math.atan2(2.5, 3.0), 0.0)
    res = pipe.process(frame, R)
    assert res.detection is not None
    w = truth(frame.t_s)
    p_cam = w.p_body_ned_m + np.asarray(cam.gimbal.lever_arm_body_m)
    expected = R.T @ (w.pad.p_ned_m - p_cam)
    assert res.detection.sigma_m is not None
    assert np.linalg.norm(res.detection.p_tag_cam_m - expected) < 3 * res.detection.sigma_m


def test_attitude_buffer_interpolates_on_so3() -> None:
    buf = AttitudeBuffer(max_gap_s=0.5)
    assert buf.at(1.0) is None
    buf.push(1.0, R_ned_from_body(0.0, 0.0, 0.0))
    buf.push(1.2, R_ned_from_body(0.0, 0.0, 0.4))
    R = buf.at(1.05)
    assert R is not None
    assert np.allclose(R, R_ned_from_body(0.0, 0.0, 0.1), atol=1e-9)
    assert buf.at(2.0) is None  # too far past the newest sample
    assert np.allclose(buf.at(1.3), R_ned_from_body(0.0, 0.0, 0.4))  # type: ignore[arg-type]


@pytest.mark.parametrize("camera", ["gimbal", "bottom"])
def test_fast_renderer_draws_the_tags_as_the_reference(camera: str) -> None:
    """The demo's real-time renderer gives the reference ray caster's image where the tags
    are (same texture filtering and light), and a close background (the road is drawn at
    half resolution)."""
    from sim.render import FastCameraRenderer, bottom_view, gimbal_view

    cam = load_settings().camera
    gm, bm = load_models(cam)
    scene = Scene(cam.pad, seed=3)
    if camera == "gimbal":
        model = gm
        views = [
            gimbal_view(r, e, a, h) for r, e, a, h in ((1.5, 0.9, 0.3, 1.0), (6, 0.5, -1, 2.5))
        ]
    else:
        model = bm
        views = [bottom_view(h, (0.1, -0.05), 0.05, -0.04, 0.5, -1.0) for h in (0.2, 1.5, 4.0)]
    ref, fast = CameraRenderer(model, scene), FastCameraRenderer(model, scene)
    opts = RenderOptions(read_noise=0.0, shot_noise=0.0)
    for c, p in views:
        a = ref.render(c, p, opts, np.random.default_rng(0)).astype(float)
        b = fast.render(c, p, opts, np.random.default_rng(0)).astype(float)
        corners = np.vstack(list(ref.true_corners(c, p).values()))
        (x0, y0), (x1, y1) = (
            np.floor(corners.min(0)).astype(int),
            np.ceil(corners.max(0)).astype(int),
        )
        tags = np.abs(a - b)[y0 : y1 + 1, x0 : x1 + 1]
        assert tags.mean() < 0.1 and tags.max() <= 8, (tags.mean(), tags.max())
        assert np.abs(a - b).mean() < 2.5
        assert b.std() > 5.0  # not a blank image


def test_fast_renderer_noise_has_the_reference_statistics() -> None:
    """Shot and read noise: the same sigma per grey level as the reference renderer."""
    from sim.render import FastCameraRenderer, gimbal_view

    cam = load_settings().camera
    gm, _ = load_models(cam)
    scene = Scene(cam.pad, seed=3)
    c, p = gimbal_view(3.0, 0.8, 0.4, 0.2)
    opts = RenderOptions(read_noise=3.0, shot_noise=0.3)
    clean = RenderOptions(read_noise=0.0, shot_noise=0.0)
    out = []
    for r in (CameraRenderer(gm, scene), FastCameraRenderer(gm, scene)):
        base = r.render(c, p, clean, np.random.default_rng(0)).astype(float)
        noisy = r.render(c, p, opts, np.random.default_rng(5)).astype(float)
        out.append(np.std(noisy - base))
    assert out[1] == pytest.approx(out[0], rel=0.05), out
