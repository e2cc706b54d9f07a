"""Pad layout, printable SVG at true scale, calibration files, camera models."""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from app.camera.config import CameraSettings, PadLayout, PadTag
from app.camera.detector import PupilAprilTagBackend
from app.camera.model import (
    CalibrationError,
    CameraModel,
    LensModel,
    load_calibration,
    save_calibration,
)
from app.camera.pad import pad_raster, pad_svg, tag_bits, tag_corners_pad
from app.camera.pipeline import calibration_path
from app.cli import cli
from app.config import load_settings
from sim.render import pixel_rays


def _svg_raster(svg: str, mm_per_px: float) -> np.ndarray:
    """Rasterise the SVG's axis-aligned black rects (all the pad draws)."""
    root = ET.fromstring(svg)
    size_mm = float(root.attrib["width"].removesuffix("mm"))
    n = round(size_mm / mm_per_px)
    img = np.full((n, n), 255, np.uint8)
    for el in root.iter("{http://www.w3.org/2000/svg}rect"):
        if el.attrib.get("fill", "") == "#ffffff":
            continue
        x, y = float(el.attrib["x"]), float(el.attrib["y"])
        w, h = float(el.attrib["width"]), float(el.attrib["height"])
        c0, r0 = round(x / mm_per_px), round(y / mm_per_px)
        img[r0 : r0 + round(h / mm_per_px), c0 : c0 + round(w / mm_per_px)] = 0
    return img


def test_svg_is_true_scale_and_decodes_to_the_layout() -> None:
    cam = load_settings().camera
    svg = pad_svg(cam.pad)
    root = ET.fromstring(svg)
    assert root.attrib["width"] == f"{cam.pad.size_m * 1000:.3f}mm"
    img = _svg_raster(svg, 2.0)  # 2 mm per pixel
    tags = {t.tag_id: t for t in PupilAprilTagBackend(cam.detector).detect(img, 1.0)}
    assert set(tags) == {t.tag_id for t in cam.pad.tags}
    h = cam.pad.size_m / 2
    for tag in cam.pad.tags:
        # Expected corner pixels from the pad-frame geometry (row = forward edge down).
        c = tag_corners_pad(tag)
        expected = np.column_stack([(c[:, 1] + h) / 0.002 - 0.5, (h - c[:, 0]) / 0.002 - 0.5])
        assert np.allclose(tags[tag.tag_id].corners_px, expected, atol=0.6)


def test_raster_matches_svg() -> None:
    cam = load_settings().camera
    a = pad_raster(cam.pad, 0.002)
    b = _svg_raster(pad_svg(cam.pad), 2.0)
    assert a.shape == b.shape
    assert np.mean(a != b) < 0.002


def test_cli_pad_writes_file(tmp_path: Path) -> None:
    out = tmp_path / "pad.svg"
    res = CliRunner().invoke(cli, ["pad", "--out", str(out)])
    assert res.exit_code == 0, res.output
    text = out.read_text()
    assert text.startswith("<?xml") and "tag36h11-0" in text
    assert len(re.findall(r"<rect ", text)) > 40


def test_tag_bits_have_a_black_border() -> None:
    b = tag_bits(0)
    assert b.shape == (8, 8)
    assert b[0].sum() == b[-1].sum() == b[:, 0].sum() == b[:, -1].sum() == 0


def test_layout_is_validated() -> None:
    with pytest.raises(ValueError, match="unique"):
        PadLayout(tags=(PadTag(tag_id=1, size_m=0.1), PadTag(tag_id=1, size_m=0.05)))
    with pytest.raises(ValueError, match="off the pad"):
        PadLayout(size_m=0.3, tags=(PadTag(tag_id=0, size_m=0.30),))
    with pytest.raises(ValueError, match="tag_size_m"):
        CameraSettings(tag_size_m=0.25)


@pytest.mark.parametrize("ext", ["yaml", "xml"])
def test_calibration_round_trip(tmp_path: Path, ext: str) -> None:
    m = load_calibration(calibration_path("cameras/bottom.yaml"))
    p = tmp_path / f"cal.{ext}"
    save_calibration(m, p, "test")
    m2 = load_calibration(p)
    assert m2.model is m.model and (m2.width, m2.height) == (m.width, m.height)
    assert np.allclose(m2.K, m.K) and np.allclose(m2.D, m.D)


def test_bad_calibration_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "none.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("%YAML:1.0\n---\nimage_width: 640\ndistortion_model: weird\n")
    with pytest.raises(CalibrationError):
        load_calibration(p)


def test_shipped_calibrations() -> None:
    cam = load_settings().camera
    g = load_calibration(calibration_path(cam.gimbal.calibration_file))
    b = load_calibration(calibration_path(cam.bottom.calibration_file))
    assert (g.model, g.width, g.height) == (LensModel.PINHOLE, 640, 360)
    assert b.model is LensModel.FISHEYE
    assert math.degrees(b.diagonal_fov_rad()) == pytest.approx(176.0, abs=1.0)


@pytest.mark.parametrize("name", ["gimbal", "bottom"])
def test_rays_and_projection_agree(name: str) -> None:
    """The renderer's per-pixel rays project back onto their pixels with OpenCV's model."""
    m: CameraModel = load_calibration(calibration_path(f"cameras/{name}.yaml"))
    rays, _ = pixel_rays(m)
    rng = np.random.default_rng(1)
    v = rng.integers(0, m.height, 200)
    u = rng.integers(0, m.width, 200)
    px = m.project(rays[v, u].astype(np.float64))
    assert np.max(np.abs(px - np.column_stack([u, v]))) < 1e-3
    # And undistortion inverts projection.
    norm = m.undistort_points(px)
    r = rays[v, u].astype(np.float64)
    assert np.allclose(norm, r[:, :2] / r[:, 2:], rtol=1e-5, atol=1e-5)
