"""Pose of the pad from its detected tags, and the position's uncertainty.

Corners are first undistorted to normalised image coordinates with the camera's own
model (``cv2.undistortPoints`` for the pinhole gimbal camera, ``cv2.fisheye.
undistortPoints`` for the bottom camera), then the pose is solved with identity
intrinsics: IPPE-square (``cv2.SOLVEPNP_IPPE_SQUARE``) for one tag, planar IPPE on all
corners when several of the pad's tags are seen. Of IPPE's two solutions the one with
the smaller reprojection error is kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from app.camera.config import DetectorSettings, PadLayout
from app.camera.detector import RawTag
from app.camera.model import CameraModel
from app.camera.pad import (
    R_pad_from_tag,
    find_tag,
    tag_centre_pad,
    tag_corners_pad,
    tag_corners_tag,
)
from app.frames import FloatArray


@dataclass(frozen=True, slots=True)
class PadPoseEstimate:
    """The pad seen from a camera.

    ``p_pad_cam_m``: pad centre in the camera frame [m]; ``R_cam_from_pad``: pad frame to
    camera frame; ``reproj_rms_px``: RMS corner residual; ``sigma_m``: per-axis 1-sigma of
    the position (see :func:`position_sigma_m`).
    """

    p_pad_cam_m: FloatArray
    R_cam_from_pad: FloatArray
    tag_ids: tuple[int, ...]
    reproj_rms_px: float
    size_px: float
    size_m: float
    range_m: float
    cos_obliquity: float
    sigma_m: float


def _solve(
    obj: FloatArray, norm: FloatArray, flags: int
) -> tuple[FloatArray, FloatArray, float] | None:
    """solvePnP on normalised coordinates: (R_cam_from_obj, t, rms residual [normalised])."""
    n_sol, rvecs, tvecs, errs = cv2.solvePnPGeneric(
        obj.reshape(-1, 1, 3).astype(np.float64),
        norm.reshape(-1, 1, 2).astype(np.float64),
        np.eye(3),
        None,
        flags=flags,
    )
    if n_sol == 0:
        return None
    best = int(np.argmin(np.asarray(errs).ravel()))
    R, _ = cv2.Rodrigues(rvecs[best])
    t = np.asarray(tvecs[best], dtype=np.float64).reshape(3)
    if t[2] <= 0:
        return None
    return np.asarray(R), t, float(np.asarray(errs).ravel()[best])


def position_sigma_m(
    range_m: float,
    size_m: float,
    size_px: float,
    cos_obliquity: float,
    settings: DetectorSettings,
) -> float:
    """Per-axis 1-sigma of the tag position [m], growing with range and obliquity.

    With corner noise sigma_px on a tag of apparent size size_px, the bearing error is
    about s * sigma_px / size_px across the line of sight, and range-from-scale gives
    r * sigma_px / size_px along it, worse by 1/cos(obliquity) when seen at a slant.
    Replaces the paper's fixed 0.2 m (§3.2).
    """
    sp = settings.corner_sigma_px
    cos_o = max(cos_obliquity, settings.min_cos_obliquity)
    lateral = size_m * sp / max(size_px, 1.0)
    along = range_m * sp / max(size_px, 1.0) / cos_o
    return max(settings.sigma_floor_m, math.hypot(lateral, along))


def estimate_pad_pose(
    tags: list[RawTag],
    model: CameraModel,
    layout: PadLayout,
    settings: DetectorSettings,
) -> PadPoseEstimate | None:
    """The pad's pose from the tags of ``layout`` among ``tags``, or ``None``."""
    known = [(t, find_tag(layout, t.tag_id)) for t in tags]
    used = [(t, p) for t, p in known if p is not None]
    if not used:
        return None
    used.sort(key=lambda tp: -tp[1].size_m)
    corners = np.vstack([t.corners_px for t, _ in used])
    norm = model.undistort_points(corners)
    if len(used) == 1:
        raw, tag = used[0]
        assert tag is not None
        sol = _solve(tag_corners_tag(tag.size_m), norm, cv2.SOLVEPNP_IPPE_SQUARE)
        if sol is None:
            return None
        R_ct, t_ct, err = sol
        R_cp = R_ct @ R_pad_from_tag.T
        p_pad = t_ct - R_cp @ tag_centre_pad(tag)
    else:
        obj = np.vstack([tag_corners_pad(p) for _, p in used if p is not None])
        sol = _solve(obj, norm, cv2.SOLVEPNP_IPPE)
        if sol is None:
            return None
        R_cp, p_pad, err = sol
    largest_raw, largest = used[0]
    assert largest is not None
    size_px = largest_raw.size_px
    # Tag's own centre for range and obliquity.
    p_tag = p_pad + R_cp @ tag_centre_pad(largest)
    rng = float(np.linalg.norm(p_tag))
    normal = R_cp[:, 2]
    cos_o = abs(float(np.dot(normal, p_tag))) / max(rng, 1e-9)
    sigma = position_sigma_m(rng, largest.size_m, size_px, cos_o, settings)
    return PadPoseEstimate(
        p_pad_cam_m=p_pad,
        R_cam_from_pad=R_cp,
        tag_ids=tuple(t.tag_id for t, _ in used),
        reproj_rms_px=err * model.focal_px,
        size_px=size_px,
        size_m=largest.size_m,
        range_m=rng,
        cos_obliquity=cos_o,
        sigma_m=sigma,
    )
