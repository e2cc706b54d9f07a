"""The landing pad: tag bits, geometry in the pad frame, a raster and a printable SVG.

Frames. Pad frame P: origin at the pad's centre (the landing target), x forward along the
car, y right, z down. Tag frame T (OpenCV's marker convention): origin at the tag's
centre, x to the printed right, y to the printed up, z out of the print (towards a camera
above it). A tag's printed "up" faces the car's forward direction, so
R^P_T = [[0, 1, 0], [1, 0, 0], [0, 0, -1]].

Corners are ordered as OpenCV's ArucoDetector gives them: printed top-left, top-right,
bottom-right, bottom-left, i.e. in T: (-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2),
which is the order ``cv2.SOLVEPNP_IPPE_SQUARE`` expects.
"""

from __future__ import annotations

from functools import cache

import cv2
import numpy as np
from numpy.typing import NDArray

from app.camera.config import PadLayout, PadTag
from app.frames import FloatArray

R_pad_from_tag: FloatArray = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""Tag frame T to pad frame P (see the module docstring)."""

TAG36H11_CELLS = 8
"""Cells across a tag36h11 black square (6 data + 2 border); the white border adds 1 each side."""


@cache
def tag_bits(tag_id: int) -> NDArray[np.uint8]:
    """The 8x8 cells (1 = white) of tag36h11 ``tag_id``, printed upright, from OpenCV's
    dictionary (the same codes the AprilTag libraries decode)."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    img = cv2.aruco.generateImageMarker(dictionary, tag_id, TAG36H11_CELLS, borderBits=1)
    bits = (np.asarray(img) > 127).astype(np.uint8)
    bits.setflags(write=False)
    return bits


def tag_corners_tag(size_m: float) -> FloatArray:
    """(4, 3) corners in the tag frame, OpenCV order (TL, TR, BR, BL as printed)."""
    h = size_m / 2
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def tag_centre_pad(tag: PadTag) -> FloatArray:
    """Tag centre in the pad frame [m]."""
    return np.array([tag.x_m, tag.y_m, 0.0])


def tag_corners_pad(tag: PadTag) -> FloatArray:
    """(4, 3) corners of ``tag`` in the pad frame [m], OpenCV order."""
    return tag_centre_pad(tag) + tag_corners_tag(tag.size_m) @ R_pad_from_tag.T


def find_tag(layout: PadLayout, tag_id: int) -> PadTag | None:
    """The pad's tag with ``tag_id``, or ``None``."""
    for t in layout.tags:
        if t.tag_id == tag_id:
            return t
    return None


def pad_raster(layout: PadLayout, m_per_px: float) -> NDArray[np.uint8]:
    """The pad as a grey image seen from above (row 0 = forward edge, column 0 = left edge).

    Pixel (r, c) covers pad x in [h - (r+1) m_per_px, h - r m_per_px] and y in
    [-h + c m_per_px, -h + (c+1) m_per_px], h = size/2. White 255, black 0.
    """
    n = round(layout.size_m / m_per_px)
    img = np.full((n, n), 255, dtype=np.uint8)
    h = layout.size_m / 2
    # Pixel centres in pad coordinates.
    xs = h - (np.arange(n) + 0.5) * m_per_px  # per row
    ys = -h + (np.arange(n) + 0.5) * m_per_px  # per column
    for tag in layout.tags:
        cell = tag.size_m / TAG36H11_CELLS
        # Printed right = pad y, printed up = pad x: row index counts down from the top.
        col = np.floor((ys - (tag.y_m - tag.size_m / 2)) / cell).astype(int)
        row = np.floor(((tag.x_m + tag.size_m / 2) - xs) / cell).astype(int)
        r_ok = (row >= 0) & (row < TAG36H11_CELLS)
        c_ok = (col >= 0) & (col < TAG36H11_CELLS)
        bits = tag_bits(tag.tag_id)
        rr, cc = np.nonzero(r_ok)[0], np.nonzero(c_ok)[0]
        if rr.size == 0 or cc.size == 0:
            continue
        block = bits[np.ix_(row[rr], col[cc])] * 255
        img[np.ix_(rr, cc)] = block.astype(np.uint8)
    return img


def pad_svg(layout: PadLayout, title: str = "rooflander landing pad") -> str:
    """A printable SVG of the pad at true scale (millimetres), forward edge at the top."""
    size_mm = layout.size_m * 1000.0
    h = layout.size_m / 2
    parts = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{size_mm:.3f}mm" '
        f'height="{size_mm:.3f}mm" viewBox="0 0 {size_mm:.3f} {size_mm:.3f}">',
        f"<title>{title}</title>",
        f'<rect x="0" y="0" width="{size_mm:.3f}" height="{size_mm:.3f}" fill="#ffffff" '
        'stroke="#bbbbbb" stroke-width="0.5"/>',
    ]
    for tag in layout.tags:
        cell_mm = tag.size_m / TAG36H11_CELLS * 1000.0
        left_mm = (tag.y_m - tag.size_m / 2 + h) * 1000.0
        top_mm = (h - (tag.x_m + tag.size_m / 2)) * 1000.0
        parts.append(f'<g id="tag36h11-{tag.tag_id}" fill="#000000" shape-rendering="crispEdges">')
        bits = tag_bits(tag.tag_id)
        for r in range(TAG36H11_CELLS):
            for c in range(TAG36H11_CELLS):
                if bits[r, c] == 0:
                    parts.append(
                        f'<rect x="{left_mm + c * cell_mm:.3f}" y="{top_mm + r * cell_mm:.3f}" '
                        f'width="{cell_mm:.3f}" height="{cell_mm:.3f}"/>'
                    )
        parts.append("</g>")
    parts.append(
        f'<text x="{size_mm / 2:.3f}" y="{size_mm * 0.03:.3f}" text-anchor="middle" '
        f'font-family="sans-serif" font-size="{size_mm * 0.02:.2f}" fill="#999999">'
        "FORWARD ^ (car's direction of travel)</text>"
    )
    listing = "; ".join(
        f"tag36h11 id {t.tag_id}: {t.size_m * 1000:.0f} mm at x {t.x_m * 1000:+.0f} mm, "
        f"y {t.y_m * 1000:+.0f} mm"
        for t in layout.tags
    )
    parts.append(
        f'<text x="{size_mm / 2:.3f}" y="{size_mm * 0.985:.3f}" text-anchor="middle" '
        f'font-family="sans-serif" font-size="{size_mm * 0.012:.2f}" fill="#999999">'
        f"{listing}; print at 100 %, check the largest square measures "
        f"{layout.tags[0].size_m * 1000:.0f} mm</text>"
    )
    parts.append("</svg>")
    return "\n".join(parts) + "\n"
