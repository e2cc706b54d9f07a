"""The pad's vertical jerk PSD (estimator.q_w_pad_down) is separate from the horizontal."""

from __future__ import annotations

import numpy as np
import pytest

from app.estimator.block import BlockKalman
from app.estimator.process import Q_axis


def _grown(q_w_a: float, q_w_a_down: float | None) -> np.ndarray:
    k = 6
    kf = BlockKalman(
        k,
        4.0,
        q_w_a,
        np.zeros(3),
        0.0,
        np.zeros((3, k)),
        np.zeros((3, k, k)),
        q_w_a_down=q_w_a_down,
    )
    kf.predict_to(0.01)
    return kf.P_axes


def test_vertical_axis_uses_its_own_pad_psd() -> None:
    P = _grown(1.0, 0.05)
    dt = 0.01
    for axis, q_a in ((0, 1.0), (1, 1.0), (2, 0.05)):
        np.testing.assert_allclose(P[axis], Q_axis(dt, 4.0, q_a, 0.0, 6), rtol=1e-9, atol=1e-18)
    # the pad's acceleration variance grows 20x slower vertically
    assert P[2][5, 5] == pytest.approx(P[0][5, 5] * 0.05)
    # the drone's block is the same on every axis
    np.testing.assert_allclose(P[2][:3, :3], P[0][:3, :3])


def test_default_is_the_horizontal_psd() -> None:
    P = _grown(1.0, None)
    np.testing.assert_allclose(P[2], P[0])
