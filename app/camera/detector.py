"""tag36h11 detection: library back ends and the tracking detector that makes it cheap.

Back ends return corners in OpenCV's convention (integer coordinates at pixel centres)
and OpenCV's order (printed top-left, top-right, bottom-right, bottom-left; see
app.camera.pad). The AprilTag 3 library reports corners +0.5 px from that convention
and in another order; :class:`PupilAprilTagBackend` corrects both.

Do not load two AprilTag libraries in one process (pupil-apriltags and apriltag-python
bundle clashing ``libapriltag.so.3`` builds); this module imports only pupil-apriltags,
and only when that back end is built.

:class:`TrackingDetector` searches a region of interest around the predicted tag at a
decimation matched to the tag's apparent size, falls back to a decimated full frame,
and to a full-resolution full frame when that fails too (docs/cameras.md).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from app.camera.config import DetectorLibrary, DetectorSettings
from app.frames import FloatArray

Image = NDArray[np.uint8]

_PUPIL_TO_OPENCV_ORDER = np.array([1, 0, 3, 2])
"""pupil-apriltags lists a tag's corners (TR, TL, BL, BR) of the printed tag."""


@dataclass(frozen=True, slots=True)
class RawTag:
    """One decoded tag: id, (4, 2) corners [px] in OpenCV's convention and order."""

    tag_id: int
    corners_px: FloatArray
    decision_margin: float
    hamming: int

    @property
    def centre_px(self) -> FloatArray:
        return np.asarray(self.corners_px.mean(axis=0))

    @property
    def size_px(self) -> float:
        """Apparent edge length: square root of the quad's area [px]."""
        return math.sqrt(max(quad_area_px(self.corners_px), 0.0))

    def shifted(self, dx_px: float, dy_px: float) -> RawTag:
        return RawTag(
            self.tag_id,
            self.corners_px + np.array([dx_px, dy_px]),
            self.decision_margin,
            self.hamming,
        )


def quad_area_px(corners_px: FloatArray) -> float:
    """Area of a quadrilateral (shoelace) [px^2]."""
    x, y = corners_px[:, 0], corners_px[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


class TagBackend(Protocol):
    """A tag36h11 detector library behind one call."""

    name: str

    def detect(self, gray: Image, decimate: float) -> list[RawTag]:
        """Tags in ``gray`` (C-contiguous uint8), quads searched at ``decimate``."""
        ...


class PupilAprilTagBackend:
    """pupil-apriltags (AprilTag 3), single thread, with the half-pixel correction and
    decision-margin / Hamming filters applied."""

    name = "pupil_apriltags"

    def __init__(self, settings: DetectorSettings, family: str = "tag36h11") -> None:
        import pupil_apriltags  # deferred: only this back end loads libapriltag

        self.settings = settings
        self._det: Any = pupil_apriltags.Detector(
            families=family,
            nthreads=1,
            quad_decimate=settings.full_frame_decimate,
            quad_sigma=settings.quad_sigma,
            refine_edges=1 if settings.refine_edges else 0,
            decode_sharpening=settings.decode_sharpening,
        )
        self._decimate = settings.full_frame_decimate
        # pupil-apriltags' own __del__ frees the tag family before the detector that still
        # points into it (an intermittent segfault); free them in the right order instead.
        weakref.finalize(self, destroy_pupil_detector, self._det)

    def detect(self, gray: Image, decimate: float) -> list[RawTag]:
        if decimate != 1.5 and (decimate != int(decimate) or decimate < 1.0):
            # libapriltag would scale quads by the float but decimate by int(): off-image.
            raise ValueError(f"AprilTag decimation must be 1.5 or a whole number >= 1: {decimate}")
        if decimate != self._decimate:
            # The C detector reads quad_decimate on every call; no need for a new detector.
            self._det.tag_detector_ptr.contents.quad_decimate = float(decimate)
            self._decimate = decimate
        img = np.ascontiguousarray(gray)
        out: list[RawTag] = []
        s = self.settings
        for d in self._det.detect(img):
            if d.hamming > s.max_hamming or d.decision_margin < s.min_decision_margin:
                continue
            corners = np.asarray(d.corners, dtype=np.float64)[_PUPIL_TO_OPENCV_ORDER]
            out.append(
                RawTag(
                    int(d.tag_id),
                    corners + s.corner_offset_px,
                    float(d.decision_margin),
                    int(d.hamming),
                )
            )
        return out


def destroy_pupil_detector(det: Any) -> None:
    """Destroy a pupil-apriltags Detector: the detector first, then its families."""
    ptr = det.tag_detector_ptr
    if ptr is None:
        return
    det.tag_detector_ptr = None  # the library's __del__ now does nothing
    det.libc.apriltag_detector_destroy.restype = None
    det.libc.apriltag_detector_destroy(ptr)
    for family, tf in det.tag_families.items():
        destroy = getattr(det.libc, f"{family}_destroy")
        destroy.restype = None
        destroy(tf)
    det.tag_families = {}


class OpenCvArucoBackend:
    """OpenCV's ArucoDetector with DICT_APRILTAG_36h11 and sub-pixel corner refinement.

    It has no decision margin; ``decimate`` > 1 shrinks the image before detection
    (corners are then refined on the full image)."""

    name = "opencv_aruco"

    def __init__(self, settings: DetectorSettings) -> None:
        self.settings = settings
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.maxErroneousBitsInBorderRate = 0.35
        params.errorCorrectionRate = 0.6
        self._det = cv2.aruco.ArucoDetector(
            cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), params
        )

    def detect(self, gray: Image, decimate: float) -> list[RawTag]:
        img = gray
        scale = 1.0
        if decimate > 1.0:
            scale = 1.0 / decimate
            img = np.asarray(
                cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA),
                dtype=np.uint8,
            )
        corners, ids, _ = self._det.detectMarkers(img)
        out: list[RawTag] = []
        if ids is None:
            return out
        for c, i in zip(corners, ids.ravel(), strict=True):
            px = np.asarray(c, dtype=np.float64).reshape(4, 2)
            if scale != 1.0:
                px = (px + 0.5) / scale - 0.5
                refined = cv2.cornerSubPix(
                    gray,
                    px.astype(np.float32).reshape(-1, 1, 2),
                    (3, 3),
                    (-1, -1),
                    (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
                )
                px = np.asarray(refined, dtype=np.float64).reshape(4, 2)
            out.append(RawTag(int(i), px, float("nan"), 0))
        return out


def make_backend(settings: DetectorSettings) -> TagBackend:
    """The back end named in settings."""
    if settings.library is DetectorLibrary.OPENCV_ARUCO:
        return OpenCvArucoBackend(settings)
    return PupilAprilTagBackend(settings)


@dataclass(frozen=True, slots=True)
class PixelPrediction:
    """Where the pad's tags are expected in the image: the centre of their bounding box
    and its larger side [px], and the expected image velocity [px/s] if known."""

    u_px: float
    v_px: float
    extent_px: float
    cell_px: float
    """Expected bit-cell size of the tag to keep detecting [px] (sets the decimation)."""
    vel_px_s: tuple[float, float] = (0.0, 0.0)
    uncertainty_px: float = 0.0
    """1-sigma of the predicted centre [px]; the window grows by three of these."""


class SearchStage(StrEnum):
    """Where the tracking detector found the tags this frame."""

    ROI = "roi"
    FULL_DECIMATED = "full_decimated"
    FULL_RES = "full_res"
    NONE = "none"


@dataclass(slots=True)
class DetectStats:
    """What one call of :meth:`TrackingDetector.detect` did."""

    stage: SearchStage = SearchStage.NONE
    calls: int = 0
    roi: tuple[int, int, int, int] | None = None
    roi_decimate: float = 1.0


@dataclass(slots=True)
class _Track:
    t_s: float
    centre_px: FloatArray
    extent_px: float
    cell_px: float
    vel_px_s: FloatArray = field(default_factory=lambda: np.zeros(2))


def tags_extent(tags: list[RawTag]) -> tuple[FloatArray, float]:
    """Centre and larger side of the bounding box of all tags' corners [px]."""
    pts = np.vstack([t.corners_px for t in tags])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return (lo + hi) / 2.0, float(np.max(hi - lo))


class TrackingDetector:
    """ROI-first tag search (docs/cameras.md, "Tracking").

    1. With a prediction (its own from the last detections while tracking, else the
       caller's, e.g. the filter's), search a window ``roi_scale`` times the predicted
       extent, grown by the predicted motion and uncertainty, at a decimation that keeps
       a bit cell about ``target_cell_px``.
    2. Else, or if that finds nothing, the full frame at ``full_frame_decimate`` (unless
       the predicted tag is too small to be found at that decimation).
    3. If that finds nothing, the full frame at full resolution (``full_res_fallback``).

    ``tag_ids`` restricts accepted ids (the pad's); ``track_small_tags`` keeps the
    decimation fine enough for the smallest tag already being detected.
    """

    def __init__(
        self,
        backend: TagBackend,
        settings: DetectorSettings,
        tag_ids: frozenset[int] | None = None,
        track_small_tags: bool = False,
    ) -> None:
        self.backend = backend
        self.settings = settings
        self.tag_ids = tag_ids
        self.track_small_tags = track_small_tags
        self._track: _Track | None = None
        self._lost_frames = 0

    def reset(self) -> None:
        """Forget the track."""
        self._track = None
        self._lost_frames = 0

    def _accept(self, tags: list[RawTag]) -> list[RawTag]:
        if self.tag_ids is None:
            return tags
        return [t for t in tags if t.tag_id in self.tag_ids]

    def own_prediction(self, t_s: float) -> PixelPrediction | None:
        """Constant-velocity prediction from the last detections, or ``None``."""
        tr = self._track
        if tr is None or t_s - tr.t_s > self.settings.track_timeout_s:
            return None
        dt = max(0.0, t_s - tr.t_s)
        c = tr.centre_px + tr.vel_px_s * dt
        return PixelPrediction(
            float(c[0]),
            float(c[1]),
            tr.extent_px,
            tr.cell_px,
            (float(tr.vel_px_s[0]), float(tr.vel_px_s[1])),
        )

    def roi_for(
        self, prediction: PixelPrediction, shape: tuple[int, int], frame_dt_s: float
    ) -> tuple[int, int, int, int] | None:
        """The search window (x0, y0, x1, y1) for a prediction, or ``None`` if off-image."""
        s = self.settings
        h, w = shape
        motion = math.hypot(*prediction.vel_px_s) * frame_dt_s * s.roi_motion_frames
        half = max(
            s.roi_min_px / 2.0,
            0.5 * s.roi_scale * prediction.extent_px + motion + 3.0 * prediction.uncertainty_px,
        )
        x0 = max(0, int(math.floor(prediction.u_px - half)))
        y0 = max(0, int(math.floor(prediction.v_px - half)))
        x1 = min(w, int(math.ceil(prediction.u_px + half)) + 1)
        y1 = min(h, int(math.ceil(prediction.v_px + half)) + 1)
        if x1 - x0 < 16 or y1 - y0 < 16:
            return None
        return x0, y0, x1, y1

    def roi_decimate(self, cell_px: float) -> float:
        """Decimation that keeps a bit cell near ``target_cell_px`` (1 = full resolution).

        Only 1.5 and whole numbers: the AprilTag library decimates by int(factor) for any
        other value while scaling quads by the float, which puts them off the image.
        """
        s = self.settings
        d = cell_px / s.target_cell_px
        if d < 1.5:
            return 1.0
        if d < 2.0:
            return 1.5
        return float(min(math.floor(s.max_roi_decimate), math.floor(d)))

    def detect(
        self,
        gray: Image,
        t_s: float,
        prediction: PixelPrediction | None = None,
        frame_dt_s: float = 1.0 / 30.0,
    ) -> tuple[list[RawTag], DetectStats]:
        """Detect the pad's tags in ``gray`` taken at ``t_s`` [s]."""
        s = self.settings
        stats = DetectStats()
        # While tracking, the last detection predicts better than the filter can; the
        # filter's prediction is what finds the tag again once the track is lost.
        own = self.own_prediction(t_s)
        pred = own if own is not None else prediction
        tags: list[RawTag] = []
        if pred is not None:
            roi = self.roi_for(pred, (gray.shape[0], gray.shape[1]), frame_dt_s)
            if roi is not None:
                x0, y0, x1, y1 = roi
                dec = self.roi_decimate(pred.cell_px)
                stats.roi, stats.roi_decimate = roi, dec
                crop = np.ascontiguousarray(gray[y0:y1, x0:x1])
                stats.calls += 1
                tags = [t.shifted(x0, y0) for t in self._accept(self.backend.detect(crop, dec))]
                if tags:
                    stats.stage = SearchStage.ROI
        too_small = (
            pred is not None
            and stats.roi is not None
            and pred.cell_px / s.full_frame_decimate < s.min_cell_px_decimated
        )
        if not tags and not too_small:
            stats.calls += 1
            tags = self._accept(self.backend.detect(gray, s.full_frame_decimate))
            if tags:
                stats.stage = SearchStage.FULL_DECIMATED
        # A full-resolution search of the whole frame, unless the window around a fresh
        # prediction was already searched at full resolution (the tag is not there).
        searched_full_res = stats.roi is not None and stats.roi_decimate == 1.0
        if (
            not tags
            and s.full_res_fallback
            and s.full_frame_decimate > 1.0
            and not searched_full_res
            and self._lost_frames % s.full_res_fallback_every == 0
        ):
            stats.calls += 1
            tags = self._accept(self.backend.detect(gray, 1.0))
            if tags:
                stats.stage = SearchStage.FULL_RES
        self._update_track(tags, t_s)
        return tags, stats

    def _update_track(self, tags: list[RawTag], t_s: float) -> None:
        if not tags:
            self._lost_frames += 1
            if self._track is not None and t_s - self._track.t_s > self.settings.track_timeout_s:
                self._track = None
            return
        self._lost_frames = 0
        centre, extent = tags_extent(tags)
        sizes = [t.size_px / 8.0 for t in tags]
        cell = min(sizes) if self.track_small_tags else max(sizes)
        old = self._track
        vel = np.zeros(2)
        if old is not None and t_s > old.t_s:
            raw = (centre - old.centre_px) / (t_s - old.t_s)
            # Light smoothing: the detector's centre is exact, the motion is not steady.
            vel = 0.5 * raw + 0.5 * old.vel_px_s
        self._track = _Track(t_s, centre, extent, cell, vel)
