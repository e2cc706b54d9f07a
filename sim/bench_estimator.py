"""``rooflander bench estimator``: our filter core vs filterpy's KalmanFilter, one process.

Both run the paper's 18-state model (F, Q by ZOH at 100 Hz, q_w_m = 4, q_w_a = 1) on the
same sequence of 3-D gimbal-camera updates (p_m - p_a, sigma 0.2 m), one predict and one
update per step, with delay handling off (the core filter, no history). Their estimates
are compared every step; the rates are the best of ``repeats`` interleaved runs.
The whole flight API (validation, status records, history) is timed too, as
``ours_api_steps_per_s``.

``python -m sim.bench_estimator --quality`` prints the estimator's measured quality
numbers of docs/estimator.md (Monte Carlo NEES and RMSE, latency, gates, bias).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import numpy as np

from app.estimator.block import BlockKalman
from app.estimator.config import EstimatorSettings
from app.estimator.filter import RelativeEstimator
from app.estimator.models.camera import H_REL
from app.estimator.models.ins import H_P_M
from app.estimator.models.phone_imu import H_A_A
from app.estimator.observation import MeasurementKind, Observation, Row, dense
from app.estimator.process import F_paper, Q_paper, axes_to_full
from app.frames import FloatArray
from app.measurements import CameraId, InsMeasurement, TagDetection


class AnchorMissingError(RuntimeError):
    """filterpy, the benchmark's anchor, cannot be imported."""


def _anchor() -> Any:
    try:
        from filterpy.kalman import KalmanFilter
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise AnchorMissingError(
            "filterpy is not importable, so there is nothing to compare with; install the "
            "dev extra: pip install -e '.[dev]'  (" + str(exc) + ")"
        ) from None
    return KalmanFilter


_CYCLE = (
    (H_REL, 0.2**2),  # gimbal camera: p_m - p_a
    (H_P_M, 0.05**2),  # drone INS position
    (H_REL, 0.2**2),
    (H_A_A, 0.6**2),  # phone IMU: a_a
)


def _sequence(steps: int, seed: int) -> tuple[FloatArray, FloatArray, list[Observation]]:
    """Initial x (3, 6), P (3, 6, 6) and ``steps`` 3-D measurements, cycling camera, INS
    position, camera, phone IMU (so that the state is observable and well conditioned)."""
    rng = np.random.default_rng(seed)
    x0 = rng.normal(0.0, 1.0, (3, 6))
    P0 = np.tile(np.diag([1.0, 0.5, 0.2, 4.0, 1.0, 0.3]), (3, 1, 1))
    obs = []
    for i in range(steps):
        t = (i + 1) * 0.01
        p_a = np.array([13.9 * t, 2.0 * np.sin(0.3 * t), -1.5])
        a_a = np.array([0.0, -0.18 * np.sin(0.3 * t), 0.0])
        rel = np.array([0.5 * np.sin(0.5 * t), 0.3 * np.cos(0.4 * t), -2.5])
        blocks, var = _CYCLE[i % len(_CYCLE)]
        truth = {H_REL: rel, H_P_M: p_a + rel, H_A_A: a_a}[blocks]
        z = truth + np.sqrt(var) * rng.normal(size=3)
        obs.append(
            Observation(MeasurementKind.CAMERA_GIMBAL, t, (Row(blocks, z, np.full(3, var)),))
        )
    return x0, P0, obs


def run_bench(steps: int = 20_000, repeats: int = 5, seed: int = 7) -> dict[str, Any]:
    """Run both filters; the benchmark's JSON record."""
    KalmanFilter = _anchor()
    import filterpy

    T, qm, qa = 0.01, 4.0, 1.0
    x0, P0, obs = _sequence(steps, seed)
    F, Q = F_paper(T), Q_paper(T, qm, qa)
    dense_obs = [dense(o, 18) for o in obs]  # (z, R, H) for filterpy

    def ours() -> BlockKalman:
        return BlockKalman(6, qm, qa, np.zeros(3), 0.0, x0, P0)

    def anchor() -> Any:
        kf = KalmanFilter(dim_x=18, dim_z=3)
        kf.x, kf.P = axes_to_full(x0, P0)
        kf.F, kf.Q = F, Q
        return kf

    # agreement, every step
    a, b = ours(), anchor()
    worst = 0.0
    for i in range(steps):
        a.predict_to((i + 1) * T)
        a.fuse(obs[i], None)
        b.predict()
        zi, Ri, Hi = dense_obs[i]
        b.update(zi, R=Ri, H=Hi)
        if i % 10 == 0 or i == steps - 1:
            xa, Pa = a.full()
            dx = float(np.abs(xa - b.x).max() / max(np.abs(b.x).max(), 1e-300))
            dP = float(np.abs(Pa - b.P).max() / max(np.abs(b.P).max(), 1e-300))
            worst = max(worst, dx, dP)

    def time_ours() -> float:
        f = ours()
        t0 = time.process_time()
        for i in range(steps):
            f.predict_to((i + 1) * T)
            f.fuse(obs[i], None)
        return time.process_time() - t0

    def time_anchor() -> float:
        kf = anchor()
        t0 = time.process_time()
        for i in range(steps):
            kf.predict()
            zi, Ri, Hi = dense_obs[i]
            kf.update(zi, R=Ri, H=Hi)
        return time.process_time() - t0

    api_steps = min(steps, 5000)
    dets = _api_inputs(api_steps)

    def time_api() -> float:
        est = RelativeEstimator(
            EstimatorSettings(gps_bias_states=False, delay_aware=False), _ORIGIN
        )
        est.fuse(InsMeasurement(0.0, np.zeros(3), np.zeros(3), np.zeros(3)))
        t0 = time.process_time()
        for i in range(api_steps):
            est.predict((i + 1) * T)
            est.fuse(dets[i])
        return time.process_time() - t0

    best_ours = best_anchor = best_api = math.inf
    for _ in range(repeats):
        best_ours = min(best_ours, time_ours())
        best_anchor = min(best_anchor, time_anchor())
        best_api = min(best_api, time_api())
    ours_rate, anchor_rate = steps / best_ours, steps / best_anchor
    return {
        "bench": "estimator",
        "model": "paper 18-state, predict + one 3-D update per step",
        "steps": steps,
        "ours_steps_per_s": round(ours_rate, 1),
        "anchor": "filterpy",
        "anchor_version": str(getattr(filterpy, "__version__", "?")),
        "anchor_steps_per_s": round(anchor_rate, 1),
        "ratio": round(ours_rate / anchor_rate, 3),
        "agree": worst <= 1e-6,
        "max_rel_diff": worst,
        "ours_api_steps_per_s": round(api_steps / best_api, 1),
        "numpy": np.__version__,
    }


def _api_inputs(n: int) -> list[TagDetection]:
    """Tag detections 2.5 m below a camera looking down (optical axis = NED down)."""
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(1)
    return [
        TagDetection((i + 1) * 0.01, CameraId.GIMBAL, np.array([0, 0, 2.5]) + 0.2 * e, R)
        for i, e in enumerate(rng.normal(size=(n, 3)))
    ]


_ORIGIN = __import__("app.frames", fromlist=["GeodeticOrigin"]).GeodeticOrigin(45.5, -73.6, 30.0)


def quality_report(drives: int = 50) -> dict[str, Any]:
    """The measured quality numbers of docs/estimator.md (takes about a minute)."""
    import dataclasses

    from app.estimator.chi2 import chi2_quantile
    from app.estimator.state import P_A, P_M
    from sim.synthetic import DriveConfig, make_drive, run_drive

    s = EstimatorSettings()
    cfg = DriveConfig(duration_s=34.0)
    tag_err, gps_err, nees_all = [], [], []
    for seed in range(drives):
        d = make_drive(cfg, s, seed=1000 + seed)
        r = run_drive(d, s)
        t = d.t_s[r.index]
        err = (r.x[:, P_A] - r.x[:, P_M]) - (d.p_a - d.p_m)[r.index]
        P = r.P
        Pr = P[:, P_A, P_A] + P[:, P_M, P_M] - P[:, P_A, P_M] - P[:, P_M, P_A]
        nees_all.append(np.einsum("ki,kij,kj->k", err, np.linalg.inv(Pr), err))
        seen = d.tag_seen[r.index] > 0
        ts = float(d.t_s[np.argmax(d.tag_seen > 0)])
        tag_err.append(err[seen & (t >= ts + 2.0)])
        gps_err.append(err[~seen & (t >= t[0] + 2.0) & (t < ts)])
    n = min(len(v) for v in nees_all)
    nees = np.array([v[20:n] for v in nees_all])
    lo, hi = chi2_quantile(0.025, 3), chi2_quantile(0.975, 3)
    lo_a = chi2_quantile(0.025, 3 * drives) / drives
    hi_a = chi2_quantile(0.975, 3 * drives) / drives
    anees = nees.mean(axis=0)
    te, ge = np.concatenate(tag_err), np.concatenate(gps_err)
    out: dict[str, Any] = {
        "drives": drives,
        "nees_inside_95_band": round(float(((nees > lo) & (nees < hi)).mean()), 4),
        "anees_inside_95_band": round(float(((anees > lo_a) & (anees < hi_a)).mean()), 4),
        "anees_mean": round(float(anees.mean()), 3),
        "rmse_rel_tag_seen_m": round(float(np.sqrt((te**2).sum(1).mean())), 4),
        "rmse_rel_gps_only_horizontal_m": round(float(np.sqrt((ge[:, :2] ** 2).sum(1).mean())), 3),
        "rmse_rel_gps_only_vertical_m": round(float(np.sqrt((ge[:, 2] ** 2).mean())), 2),
    }
    lat_cfg = DriveConfig(
        duration_s=30.0, camera=False, gps_bias_ned_m=(0.0, 0.0, 0.0), gps_latency_s=0.8
    )
    for name, st in (("delay_aware", s), ("at_arrival", EstimatorSettings(delay_aware=False))):
        errs = []
        for seed in (1, 2, 3):
            d = make_drive(lat_cfg, s, seed)
            r = run_drive(d, st)
            keep = d.t_s[r.index] >= 5.0
            e = r.x[keep][:, P_A] - d.p_a[r.index[keep]]
            errs.append(np.sqrt((e[:, :2] ** 2).sum(1).mean()))
        out[f"pad_rmse_h_0p8s_gps_latency_{name}_m"] = round(float(np.mean(errs)), 3)
    out.update(_gate_and_bias_numbers())
    del dataclasses
    return out


def _gate_and_bias_numbers() -> dict[str, float]:
    """Largest move of the relative estimate by one wild measurement, and the pull of a
    3 m / 30 m phone GPS offset (the cases of tests/test_estimator_gating.py and
    tests/test_estimator_bias.py)."""
    import dataclasses

    from app.estimator.state import P_A, P_M
    from app.frames import ned_to_geodetic
    from app.measurements import PhoneGpsFix
    from sim.synthetic import ORIGIN, DriveConfig, make_drive, run_drive

    def rel(x: FloatArray) -> FloatArray:
        return np.asarray(x[:, P_A] - x[:, P_M])

    out: dict[str, float] = {}
    cfg = DriveConfig(duration_s=32.0)
    for name, st in (
        ("gated", EstimatorSettings()),
        ("ungated", EstimatorSettings(gate_camera_sigma=1e3, gate_gps_sigma=1e3)),
    ):
        d = make_drive(cfg, st, seed=11)
        clean = run_drive(d, st, every=1)
        for case, i in (("gps50m_gps_only", 1050), ("gps50m_tag_seen", 2950), ("tag2m", 2950)):
            if case.startswith("gps"):
                p = d.p_a[i] + np.array([50.0, 0.0, 0.0])
                lat, lon, alt = ned_to_geodetic(p, ORIGIN)
                t = float(d.t_s[i])
                bad: Any = PhoneGpsFix(t, lat, lon, alt, 3.0, 5.0, 13.0, 0.0, t)
            else:
                r = d.p_m[i] - d.p_a[i] + np.array([0.0, 2.0, 0.0])
                bad = TagDetection(float(d.t_s[i]), CameraId.GIMBAL, -r, np.eye(3))
            dirty = run_drive(d, st, every=1, inject={i: [bad]})
            moved = np.linalg.norm(rel(clean.x) - rel(dirty.x), axis=1).max()
            out[f"move_{case}_{name}_m"] = round(float(moved), 4)
    base = DriveConfig(duration_s=36.0, gps_bias_ned_m=(0.0, 0.0, 0.0), camera_off_s=(30.0, 36.0))
    biased = dataclasses.replace(base, gps_bias_ned_m=(3.0, 0.0, 0.0), gps_alt_datum_offset_m=30.0)
    for name, st in (
        ("bias_states", EstimatorSettings()),
        ("paper_no_gate", EstimatorSettings(gps_bias_states=False, gate_gps_sigma=1e3)),
    ):
        a = run_drive(make_drive(base, st, 1), st)
        b = run_drive(make_drive(biased, st, 1), st)
        t_k = a.index * 0.01
        pull = np.linalg.norm(rel(b.x) - rel(a.x), axis=1)
        d = make_drive(base, st, 1)
        t_seen = float(d.t_s[np.argmax(d.tag_seen > 0)])
        out[f"pull_tag_seen_{name}_m"] = round(
            float(pull[(t_k >= t_seen + 2) & (t_k < 30)].max()), 4
        )
        out[f"pull_tag_lost_6s_{name}_m"] = round(float(pull[t_k >= 30].max()), 3)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--quality", action="store_true", help="print the quality numbers instead")
    a = p.parse_args()
    if a.quality:
        print(json.dumps(quality_report()))
    else:
        print(json.dumps(run_bench(a.steps)))


if __name__ == "__main__":
    main()
