"""Camera intrinsics: pinhole (OpenCV radial-tangential) or fisheye (Kannala-Brandt).

Calibration files are OpenCV FileStorage documents (YAML or XML, chosen by extension),
as written by OpenCV's calibration sample or :func:`save_calibration`:

* ``camera_matrix``: 3x3 K
* ``distortion_coefficients``: pinhole k1 k2 p1 p2 [k3 ...]; fisheye k1 k2 k3 k4
* ``image_width``, ``image_height``: the resolution K belongs to
* ``distortion_model``: ``plumb_bob`` (pinhole) or ``equidistant`` (fisheye); ROS's and
  OpenCV's other names (``radtan``, ``pinhole``, ``fisheye``, ``kannala_brandt``) work too.

Pixel convention: OpenCV's, integer coordinates at pixel centres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import cv2
import numpy as np

from app.frames import FloatArray


class LensModel(StrEnum):
    """Projection model of a calibration."""

    PINHOLE = "plumb_bob"
    FISHEYE = "equidistant"


_MODEL_NAMES = {
    "plumb_bob": LensModel.PINHOLE,
    "radtan": LensModel.PINHOLE,
    "pinhole": LensModel.PINHOLE,
    "rational_polynomial": LensModel.PINHOLE,
    "equidistant": LensModel.FISHEYE,
    "fisheye": LensModel.FISHEYE,
    "kannala_brandt": LensModel.FISHEYE,
}


class CalibrationError(ValueError):
    """A calibration file is missing, unreadable or inconsistent."""


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of one camera. ``K`` is 3x3, ``D`` the distortion vector of ``model``."""

    model: LensModel
    K: FloatArray
    D: FloatArray
    width: int
    height: int

    def __post_init__(self) -> None:
        if self.K.shape != (3, 3):
            raise CalibrationError(f"camera_matrix must be 3x3, got {self.K.shape}")
        if self.model is LensModel.FISHEYE and self.D.size != 4:
            raise CalibrationError(f"fisheye needs 4 coefficients k1..k4, got {self.D.size}")
        if self.model is LensModel.PINHOLE and self.D.size not in (0, 4, 5, 8, 12, 14):
            raise CalibrationError(f"pinhole distortion has {self.D.size} coefficients")

    @property
    def focal_px(self) -> float:
        """Mean focal length [px]."""
        return 0.5 * float(self.K[0, 0] + self.K[1, 1])

    def undistort_points(self, px: FloatArray) -> FloatArray:
        """(N, 2) pixels to (N, 2) normalised image coordinates (x/z, y/z)."""
        pts = np.asarray(px, dtype=np.float64).reshape(-1, 1, 2)
        if self.model is LensModel.FISHEYE:
            out = cv2.fisheye.undistortPoints(
                pts,
                self.K,
                self.D.reshape(4, 1),
                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10),
            )
        else:
            out = cv2.undistortPointsIter(
                pts,
                self.K,
                self.D,
                np.eye(3),
                np.eye(3),
                (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10),
            )
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def project(self, p_cam_m: FloatArray) -> FloatArray:
        """(N, 3) points in the camera frame to (N, 2) pixels (points must have z > 0)."""
        pts = np.asarray(p_cam_m, dtype=np.float64).reshape(-1, 1, 3)
        zero = np.zeros((3, 1))
        if self.model is LensModel.FISHEYE:
            out, _ = cv2.fisheye.projectPoints(pts, zero, zero, self.K, self.D.reshape(4, 1))
        else:
            out, _ = cv2.projectPoints(pts, zero, zero, self.K, self.D)
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def angular_px_rad(self, px: FloatArray) -> FloatArray:
        """Approximate angle subtended by one pixel at each (N, 2) pixel [rad/px]."""
        pts = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        d = np.stack([pts + [0.5, 0.0], pts - [0.5, 0.0], pts + [0.0, 0.5], pts - [0.0, 0.5]])
        rays = [_unit(self.undistort_points(q)) for q in d]
        ax = np.arccos(np.clip(np.sum(rays[0] * rays[1], axis=1), -1.0, 1.0))
        ay = np.arccos(np.clip(np.sum(rays[2] * rays[3], axis=1), -1.0, 1.0))
        return np.asarray(np.sqrt(ax * ay))

    def scaled(self, width: int, height: int) -> CameraModel:
        """The same lens at another resolution (same field of view)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1] *= sy
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        K[0, 1] *= sx
        return CameraModel(self.model, K, self.D.copy(), width, height)

    def diagonal_fov_rad(self) -> float:
        """Field of view across the image diagonal [rad]."""
        corners = np.array([[0.0, 0.0], [self.width - 1.0, self.height - 1.0]])
        rays = _unit(self.undistort_points(corners))
        return float(math.acos(float(np.clip(np.dot(rays[0], rays[1]), -1.0, 1.0))))


def _unit(xy: FloatArray) -> FloatArray:
    v = np.column_stack([xy, np.ones(len(xy))])
    return np.asarray(v / np.linalg.norm(v, axis=1, keepdims=True))


def load_calibration(path: str | Path) -> CameraModel:
    """Read a calibration file (YAML or XML through cv2.FileStorage)."""
    p = Path(path)
    if not p.exists():
        raise CalibrationError(f"calibration file not found: {p}")
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise CalibrationError(f"cannot read calibration file {p}")
        K = fs.getNode("camera_matrix").mat()
        D = fs.getNode("distortion_coefficients").mat()
        w = fs.getNode("image_width")
        h = fs.getNode("image_height")
        name_node = fs.getNode("distortion_model")
        name = name_node.string() if not name_node.empty() else "plumb_bob"
        if K is None or w.empty() or h.empty():
            raise CalibrationError(f"{p} needs camera_matrix, image_width and image_height")
        if name not in _MODEL_NAMES:
            raise CalibrationError(
                f"{p}: unknown distortion_model {name!r}; use one of {sorted(_MODEL_NAMES)}"
            )
        D_arr = np.zeros(0) if D is None else np.asarray(D, dtype=np.float64).ravel()
        return CameraModel(
            _MODEL_NAMES[name],
            np.asarray(K, dtype=np.float64),
            D_arr,
            int(w.real()),
            int(h.real()),
        )
    finally:
        fs.release()


def save_calibration(model: CameraModel, path: str | Path, comment: str = "") -> None:
    """Write ``model`` in the format :func:`load_calibration` reads (.yaml/.yml/.xml)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        if comment:
            fs.writeComment(comment)
        fs.write("image_width", model.width)
        fs.write("image_height", model.height)
        fs.write("distortion_model", model.model.value)
        fs.write("camera_matrix", model.K)
        fs.write("distortion_coefficients", model.D.reshape(1, -1))
    finally:
        fs.release()
