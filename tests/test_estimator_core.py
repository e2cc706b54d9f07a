"""Estimator core: the paper's F and Q, the block filter against the dense reference and
filterpy, the chi-square gates."""

from __future__ import annotations

import numpy as np
import pytest

from app.estimator import kalman
from app.estimator.block import BlockKalman
from app.estimator.chi2 import chi2_quantile, chi2_sf, gate_nis
from app.estimator.observation import MeasurementKind, Observation, Row, dense
from app.estimator.process import (
    BLK_A_A,
    BLK_A_M,
    BLK_B,
    BLK_C,
    BLK_P_A,
    BLK_P_M,
    BLK_V_A,
    BLK_V_M,
    F3,
    Q0,
    F_axis,
    F_paper,
    Q_axis,
    Q_paper,
    axes_to_full,
    full_to_axes,
)


def test_paper_F_and_Q_at_100_hz() -> None:
    T = 0.01
    F = F_paper(T)
    assert F.shape == (18, 18)
    # p_m,x += T v_m,x + T^2/2 a_m,x ; the pad block is the same, nothing couples them
    assert F[0, 3] == pytest.approx(T) and F[0, 6] == pytest.approx(T * T / 2)
    assert F[9, 12] == pytest.approx(T) and F[12, 15] == pytest.approx(T)
    assert np.all(F[0:9, 9:18] == 0) and np.all(F[9:18, 0:9] == 0)
    assert np.allclose(F3(T), np.array([[1, T, T * T / 2], [0, 1, T], [0, 0, 1]]), atol=0)
    q = Q0(T)
    assert q[0, 0] == pytest.approx(T**5 / 20) and q[0, 1] == pytest.approx(T**4 / 8)
    assert q[0, 2] == pytest.approx(T**3 / 6) and q[1, 1] == pytest.approx(T**3 / 3)
    assert q[1, 2] == pytest.approx(T**2 / 2) and q[2, 2] == pytest.approx(T)
    Q = Q_paper(T, 4.0, 1.0)
    assert Q[0, 0] == pytest.approx(4.0 * T**5 / 20) and Q[9, 9] == pytest.approx(T**5 / 20)
    assert np.allclose(Q, Q.T) and np.linalg.eigvalsh(Q).min() > 0
    # the per-axis blocks are the same model
    Fx, Px = full_to_axes(np.zeros(18), F)
    Qx = full_to_axes(np.zeros(18), Q)[1]
    for i in range(3):
        assert np.array_equal(Px[i], F_axis(T, 6))
        assert np.allclose(Qx[i], Q_axis(T, 4.0, 1.0, 0.0, 6), rtol=1e-15, atol=0)


def test_zoh_steps_compose_exactly() -> None:
    """The white-jerk ZOH is exact: one step of 2T equals two steps of T."""
    T = 0.013
    F1, Q1 = F_axis(T, 7), Q_axis(T, 4.0, 1.0, 0.01, 7)
    F2, Q2 = F_axis(2 * T, 7), Q_axis(2 * T, 4.0, 1.0, 0.01, 7)
    assert np.allclose(F1 @ F1, F2, rtol=1e-14, atol=1e-16)
    assert np.allclose(F1 @ Q1 @ F1.T + Q1, Q2, rtol=1e-12, atol=1e-20)


def test_axes_round_trip() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 7))
    A = rng.normal(size=(3, 7, 7))
    P = A @ A.transpose(0, 2, 1)
    xf, Pf = axes_to_full(x, P)
    assert xf[3 * BLK_V_A + 1] == x[1, BLK_V_A]
    assert Pf[3 * BLK_P_M + 2, 3 * BLK_P_A + 2] == P[2, BLK_P_M, BLK_P_A]
    assert Pf[0, 1] == 0.0  # no cross-axis terms
    x2, P2 = full_to_axes(xf, Pf)
    assert np.array_equal(x2, x) and np.array_equal(P2, P)


ROWS = {
    "ins": (((BLK_P_M, 1.0),), ((BLK_V_M, 1.0),), ((BLK_A_M, 1.0),)),
    "gps": (((BLK_P_A, 1.0), (BLK_B, 1.0)), ((BLK_V_A, 1.0),)),
    "gps_pos": (((BLK_P_A, 1.0), (BLK_B, 1.0)),),
    "cam": (((BLK_P_M, 1.0), (BLK_P_A, -1.0)),),
    "imu": (((BLK_A_A, 1.0), (BLK_C, 1.0)),),
}


def _random_obs(rng: np.random.Generator, t: float) -> Observation:
    name = list(ROWS)[int(rng.integers(len(ROWS)))]
    rows = []
    for j, blocks in enumerate(ROWS[name]):
        var = rng.uniform(0.01, 2.0, 3)
        if name == "gps" and j == 1:
            var[2] = np.inf  # no vertical velocity from the phone
        rows.append(Row(blocks, rng.normal(size=3), var))
    return Observation(MeasurementKind.INS, t, tuple(rows))


@pytest.mark.parametrize("k", [6, 7, 8])
def test_block_filter_equals_dense_joseph_reference(k: int) -> None:
    """Two independent implementations: block (per axis, rank-1) vs dense Joseph form.
    k = 6: the paper; 7: with the GPS bias; 8: and the IMU bias (the rows drop the bias
    columns a smaller k does not have)."""
    rng = np.random.default_rng(k)
    A = rng.normal(size=(3, k, k))
    P0 = A @ A.transpose(0, 2, 1) + np.eye(k)
    x0 = rng.normal(size=(3, k))
    q_b = np.array([0.01, 0.01, 0.05])
    q_c = np.array([0.002, 0.003, 0.001])
    bk = BlockKalman(k, 4.0, 1.0, q_b, 0.0, x0, P0, q_c_axes=q_c)
    x, P = axes_to_full(x0, P0)
    t = 0.0
    for _ in range(300):
        dt = float(rng.choice([0.01, 0.0033, 0.02, 0.0071]))
        t += dt
        bk.predict_to(t)
        _, Fa = axes_to_full(np.zeros((3, k)), np.stack([F_axis(dt, k)] * 3))
        _, Qa = axes_to_full(
            np.zeros((3, k)),
            np.stack([Q_axis(dt, 4.0, 1.0, q_b[a], k, q_c[a]) for a in range(3)]),
        )
        x, P = kalman.predict(x, P, Fa, Qa)
        obs = _random_obs(rng, t)
        res = bk.fuse(obs, None)
        z, R, H = dense(obs, 3 * k)
        ref = kalman.update(x, P, z, R, H)
        assert res.applied
        assert res.nis == pytest.approx(ref.nis, rel=1e-9)
        assert np.allclose(res.y, ref.y, rtol=1e-9, atol=1e-12)
        assert np.allclose(res.s, np.diag(ref.S), rtol=1e-9, atol=1e-12)
        x, P = ref.x, ref.P
    xb, Pb = bk.full()
    assert np.allclose(xb, x, rtol=1e-9, atol=1e-9)
    assert np.allclose(Pb, P, rtol=1e-9, atol=1e-12)
    assert np.array_equal(Pb, Pb.T), "block P is exactly symmetric"


def test_block_filter_equals_filterpy_on_the_paper_model() -> None:
    import filterpy.kalman as filterpy  # a dev dependency: fail, never skip, without it

    rng = np.random.default_rng(3)
    k, T = 6, 0.01
    P0 = np.tile(np.diag([1.0, 0.5, 0.2, 4.0, 1.0, 0.3]), (3, 1, 1))
    x0 = rng.normal(size=(3, k))
    bk = BlockKalman(k, 4.0, 1.0, np.zeros(3), 0.0, x0, P0)
    kf = filterpy.KalmanFilter(dim_x=18, dim_z=3)
    kf.x, kf.P = axes_to_full(x0, P0)
    kf.F, kf.Q = F_paper(T), Q_paper(T, 4.0, 1.0)
    for step in range(500):
        bk.predict_to((step + 1) * T)
        kf.predict()
        obs = Observation(
            MeasurementKind.CAMERA_GIMBAL,
            (step + 1) * T,
            (Row(ROWS["cam"][0], rng.normal(size=3), np.full(3, 0.04)),),
        )
        bk.fuse(obs, None)
        z, R, H = dense(obs, 18)
        kf.update(z, R=R, H=H)
    xb, Pb = bk.full()
    # unobserved absolute positions random-walk, so compare relative to the largest entry
    assert np.abs(xb - kf.x).max() <= 1e-11 * np.abs(kf.x).max()
    assert np.abs(Pb - kf.P).max() <= 1e-11 * np.abs(kf.P).max()


def test_gate_refuses_without_changing_the_state() -> None:
    k = 6
    bk = BlockKalman(k, 4.0, 1.0, np.zeros(3), 0.0, np.zeros((3, k)), np.tile(np.eye(k), (3, 1, 1)))
    before = bk.snapshot()[1]
    obs = Observation(
        MeasurementKind.CAMERA_GIMBAL, 0.0, (Row(ROWS["cam"][0], np.full(3, 50.0), np.ones(3)),)
    )
    res = bk.fuse(obs, gate_nis(5.0, 3))
    assert not res.applied and res.nis == pytest.approx(3 * 50.0**2 / 3.0)
    assert np.array_equal(bk.snapshot()[1], before)


def test_chi2_against_scipy() -> None:
    import scipy.stats as stats  # a dev dependency: fail, never skip, without it

    for dof in (1, 2, 3, 5, 9, 150):
        for p in (0.025, 0.5, 0.95, 0.975, 0.9973, 1 - 5.7e-7):
            assert chi2_quantile(p, dof) == pytest.approx(stats.chi2.ppf(p, dof), rel=1e-8)
        for x in (0.1, 1.0, 7.8, 40.0):
            assert chi2_sf(x, dof) == pytest.approx(stats.chi2.sf(x, dof), rel=1e-9, abs=1e-300)
    assert gate_nis(3.0, 1) == pytest.approx(9.0, rel=1e-9)


@pytest.mark.parametrize("k", [6, 7, 8])
def test_a_replay_fusion_decides_and_updates_bit_for_bit_as_the_first(k: int) -> None:
    """``fuse(..., innovations=False)`` (a replay) skips the record's innovations and, for
    rows that each read one state (the INS), the prior-variance check: the decision, the
    NIS and the state are the same bit for bit, also for covariances that are not positive
    definite (where a prior variance h P h' + r can be <= 0)."""
    rng = np.random.default_rng(20 + k)
    q_b, q_c = np.full(3, 0.01), np.full(3, 0.002)
    seen = {"ins": 0, "gps": 0, "applied": 0, "refused": 0}
    for trial in range(300):
        A = rng.normal(size=(3, k, k))
        P0 = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(k)
        if trial % 3 == 0:
            P0[int(rng.integers(3))] -= rng.uniform(0.0, 30.0) * np.eye(k)
        x0 = rng.normal(size=(3, k))
        obs = _random_obs(rng, 0.0)
        first = BlockKalman(k, 4.0, 1.0, q_b, 0.0, x0, P0, q_c_axes=q_c)
        replay = BlockKalman(k, 4.0, 1.0, q_b, 0.0, x0, P0, q_c_axes=q_c)
        gate = gate_nis(5.0, obs.dof)
        a, b = first.fuse(obs, gate), replay.fuse(obs, gate, innovations=False)
        assert a.applied == b.applied and a.dof == b.dof == obs.dof
        assert np.array_equal([a.nis], [b.nis], equal_nan=True)
        assert np.array_equal(first.snapshot()[1], replay.snapshot()[1])
        if len(obs.rows) > 1:
            seen["ins" if obs.rows[0].blocks == ROWS["ins"][0] else "gps"] += 1
        seen["applied" if a.applied else "refused"] += 1
    assert min(seen.values()) > 10, seen


def test_full_state_scatters_the_axes_into_the_papers_layout() -> None:
    rng = np.random.default_rng(5)
    for k in (6, 7, 8):
        A = rng.normal(size=(3, k, k))
        P0 = A @ A.transpose(0, 2, 1)
        x0 = rng.normal(size=(3, k))
        bk = BlockKalman(k, 4.0, 1.0, np.zeros(3), 0.0, x0, P0)
        x, P = bk.full()
        x_ref, P_ref = axes_to_full(x0, P0)
        assert np.array_equal(x, x_ref) and np.array_equal(P, P_ref)
        assert x.flags.c_contiguous and P.flags.c_contiguous and P.flags.writeable
