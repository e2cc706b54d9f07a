"""Capture: latest-frame semantics, exposure timestamps, stall detection, OpenCV sources."""

from __future__ import annotations

import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.camera.capture import (
    CaptureError,
    CaptureThread,
    Frame,
    OpenCvSource,
    capture_target,
    open_source,
)
from app.camera.config import CameraSourceSettings, SourceKind


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            return self.t

    def advance(self, dt: float) -> None:
        with self._lock:
            self.t += dt


class ScriptedSource:
    """Delivers a frame each time the test releases one; can be made to stall."""

    def __init__(self, clock: FakeClock, latency_s: float = 0.03) -> None:
        self.clock = clock
        self.latency_s = latency_s
        self.sem = threading.Semaphore(0)
        self.closed = threading.Event()
        self.n = 0
        self.opens = 0

    def open(self) -> None:
        self.opens += 1

    def read(self) -> Frame | None:
        while not self.sem.acquire(timeout=0.05):
            if self.closed.is_set():
                return None
        if self.closed.is_set():
            return None
        self.n += 1
        img = np.full((4, 4), self.n % 256, np.uint8)
        return Frame(img, self.clock() - self.latency_s)

    def close(self) -> None:
        self.closed.set()


def _wait_for(pred, timeout_s: float = 5.0) -> bool:
    ev = threading.Event()
    for _ in range(int(timeout_s / 0.01)):
        if pred():
            return True
        ev.wait(0.01)
    return pred()


def test_latest_frame_semantics_and_timestamps() -> None:
    clock = FakeClock()
    src = ScriptedSource(clock)
    cap = CaptureThread(src, "test", clock=clock, stall_timeout_s=1.0)
    cap.start()
    try:
        for _ in range(5):  # five frames arrive while nobody reads
            clock.advance(0.033)
            src.sem.release()
        assert _wait_for(lambda: cap.status().frames == 5)
        f = cap.latest()
        assert f is not None
        assert int(f.image[0, 0]) == 5  # the newest, never a queued old one
        assert f.seq == 5
        assert f.t_s == pytest.approx(clock() - 0.03)  # exposure time on the vehicle clock
        assert cap.status().dropped == 4
        assert cap.wait_next(0.05) is None  # nothing newer yet
        src.sem.release()
        g = cap.wait_next(2.0)
        assert g is not None and g.seq == 6
    finally:
        cap.stop()


def test_stall_is_detected_and_recovery_reported() -> None:
    clock = FakeClock()
    src = ScriptedSource(clock)
    cap = CaptureThread(src, "stall", clock=clock, stall_timeout_s=0.5)
    events: list[bool] = []
    cap.on_stall(events.append)
    cap.start()
    try:
        src.sem.release()
        assert _wait_for(lambda: cap.status().frames == 1)
        assert not cap.status().stalled
        clock.advance(0.6)  # no frame for longer than the timeout
        assert _wait_for(lambda: cap.status().stalled)
        assert _wait_for(lambda: events == [True])  # callbacks run just after the flag
        assert cap.status().last_frame_age_s == pytest.approx(0.6)
        src.sem.release()
        assert _wait_for(lambda: not cap.status().stalled)
        assert _wait_for(lambda: events == [True, False])
    finally:
        cap.stop()


def test_capture_targets_per_source_kind() -> None:
    assert capture_target(SourceKind.V4L2, "0") == (0, cv2.CAP_V4L2)
    assert capture_target(SourceKind.V4L2, "/dev/video2") == ("/dev/video2", cv2.CAP_V4L2)
    pipe = "v4l2src ! videoconvert ! appsink"
    assert capture_target(SourceKind.GSTREAMER, pipe) == (pipe, cv2.CAP_GSTREAMER)
    url = "rtsp://192.168.1.10:8554/cam"
    assert capture_target(SourceKind.URL, url) == (url, cv2.CAP_FFMPEG)
    with pytest.raises(CaptureError, match="appsink"):
        capture_target(SourceKind.GSTREAMER, "v4l2src ! fakesink")
    with pytest.raises(CaptureError, match="not a stream URL"):
        capture_target(SourceKind.URL, "/dev/video0")


def test_sim_source_needs_the_simulator() -> None:
    s = CameraSourceSettings(calibration_file="cameras/gimbal.yaml", source=SourceKind.SIM)
    with pytest.raises(CaptureError, match="simulator"):
        open_source(s)


def test_missing_file_and_device_fail_clearly(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match="not found"):
        OpenCvSource(SourceKind.FILE, str(tmp_path / "none.avi")).open()


def test_video_file_source_through_capture_thread(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 50.0, (64, 48))
    assert writer.isOpened()
    for i in range(10):
        writer.write(np.full((48, 64, 3), 20 * i, np.uint8))
    writer.release()
    src = OpenCvSource(SourceKind.FILE, str(path), realtime=False)
    src.open()
    frames = []
    while (f := src.read()) is not None:
        frames.append(f)
    src.close()
    assert len(frames) == 10
    assert frames[0].image.shape == (48, 64)  # converted to mono
    dts = np.diff([f.t_s for f in frames])
    assert np.allclose(dts, 0.02, atol=1e-3)  # stamped from the file's own timing
    assert abs(int(frames[5].image.mean()) - 100) <= 3
