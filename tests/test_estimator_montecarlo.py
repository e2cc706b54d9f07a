"""Monte Carlo consistency over 50 seeded synthetic drives (DESIGN.md success criteria).

Each drive: a car accelerating to 50 km/h on a road with curves and an elevation profile,
a drone closing from 30 m behind to 2.5 m above the pad, INS 50 Hz, phone GPS 1 Hz (with
a bias and an unknown altitude datum drawn from the filter's priors, as is the pad's
altitude about the origin), phone IMU 25 Hz and
the gimbal camera at 30 Hz within 5 m, at the paper's noise. Estimates sampled at 10 Hz.
"""

from __future__ import annotations

import numpy as np
import pytest

from app.estimator.chi2 import chi2_quantile
from app.estimator.config import EstimatorSettings
from app.estimator.state import P_A, P_M
from sim.synthetic import DriveConfig, make_drive, run_drive

N_DRIVES = 50
CONVERGED_S = 2.0  # after the first fix, and after the tag is first seen


@pytest.fixture(scope="module")
def runs() -> list[dict[str, np.ndarray]]:
    s = EstimatorSettings()
    cfg = DriveConfig(duration_s=34.0)
    out = []
    for seed in range(N_DRIVES):
        d = make_drive(cfg, s, seed=1000 + seed)
        r = run_drive(d, s, every=10)
        t = d.t_s[r.index]
        err = (r.x[:, P_A] - r.x[:, P_M]) - (d.p_a - d.p_m)[r.index]
        P = r.P
        P_rel = P[:, P_A, P_A] + P[:, P_M, P_M] - P[:, P_A, P_M] - P[:, P_M, P_A]
        nees = np.einsum("ki,kij,kj->k", err, np.linalg.inv(P_rel), err)
        seen = d.tag_seen[r.index] > 0
        t_seen = float(d.t_s[np.argmax(d.tag_seen > 0)]) if seen.any() else np.inf
        out.append(
            {
                "t": t,
                "err": err,
                "nees": nees,
                "tag": seen & (t >= t_seen + CONVERGED_S),
                "gps": ~seen & (t >= t[0] + CONVERGED_S) & (t < t_seen),
            }
        )
    return out


@pytest.mark.slow
def test_relative_position_nees_is_consistent(runs: list[dict[str, np.ndarray]]) -> None:
    n = min(len(r["nees"]) for r in runs)
    start = int(CONVERGED_S * 10)
    nees = np.array([r["nees"][start:n] for r in runs])  # (drives, samples)
    # single-drive NEES inside the two-sided 95 % chi-square(3) band
    lo, hi = chi2_quantile(0.025, 3), chi2_quantile(0.975, 3)
    inside = float(((nees > lo) & (nees < hi)).mean())
    assert inside >= 0.90, inside
    # average NEES over the 50 drives inside its 95 % band, chi-square(150) / 50
    lo_a, hi_a = (
        chi2_quantile(0.025, 3 * N_DRIVES) / N_DRIVES,
        chi2_quantile(0.975, 3 * N_DRIVES) / N_DRIVES,
    )
    anees = nees.mean(axis=0)
    assert float(((anees > lo_a) & (anees < hi_a)).mean()) >= 0.90


@pytest.mark.slow
def test_relative_position_rmse(runs: list[dict[str, np.ndarray]]) -> None:
    tag = np.concatenate([r["err"][r["tag"]] for r in runs])
    gps = np.concatenate([r["err"][r["gps"]] for r in runs])
    assert len(tag) > 2000 and len(gps) > 2000
    rmse_tag = float(np.sqrt((tag**2).sum(axis=1).mean()))
    rmse_gps_h = float(np.sqrt((gps[:, :2] ** 2).sum(axis=1).mean()))
    assert rmse_tag <= 0.10, rmse_tag
    # On GPS alone the vertical is the pad's altitude prior (init_sigma_pad_down_m, 10 m):
    # the phone's datum (prior sigma 50 m, DESIGN.md "Altitudes") goes into the bias state.
    assert rmse_gps_h <= 3.0, rmse_gps_h
