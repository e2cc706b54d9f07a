"""``rooflander bench sim``: simulated seconds per wall second of one 60 s lockstep trial.

The trial is ``straight-50kmh`` with the descent held off (the stabilisation threshold set
unreachably small), so the whole 60 s is the heavy part of a mission: take-off, the chase,
then tracking over the pad with both cameras seeing the tag. The anchor is the same trial
with the quadrotor stepped by :meth:`sim.quadrotor.Quadrotor.step_reference` (the plain
numpy form of the same physics, the world as first written); the two must fly the same
trajectory.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from app.config import Settings, load_settings
from sim.lockstep import TrialResult, run_trial
from sim.scenario import Scenario, load_scenario

BENCH_SCENARIO = "straight-50kmh"
BENCH_SECONDS = 60.0
AGREE_M = 1e-6
"""Both runs' pad-relative trajectories must agree to this [m]."""


def bench_settings(profile: str | None = None) -> Settings:
    """Settings of the benchmark: the profile with the descent held off."""
    return load_settings(profile or "sim", overrides={"mission": {"descent_start_error_m": 1e-4}})


def _timed(
    scenario: Scenario, settings: Settings, seed: int, reference: bool
) -> tuple[TrialResult, float]:
    t0 = time.perf_counter()
    r = run_trial(
        scenario, settings, seed, record=True, duration_s=BENCH_SECONDS, reference_physics=reference
    )
    return r, time.perf_counter() - t0


def run_sim_bench(profile: str | None = None, seed: int = 1, repeats: int = 1) -> dict[str, Any]:
    """Run ours and the anchor ``repeats`` times each (best time kept); one report dict."""
    scenario = load_scenario(BENCH_SCENARIO)
    settings = bench_settings(profile)
    best_ours = best_ref = float("inf")
    ours: TrialResult | None = None
    ref: TrialResult | None = None
    for _ in range(repeats):
        ours, w = _timed(scenario, settings, seed, reference=False)
        best_ours = min(best_ours, w)
        ref, w = _timed(scenario, settings, seed, reference=True)
        best_ref = min(best_ref, w)
    assert ours is not None and ref is not None and ours.trace is not None
    assert ref.trace is not None
    n = min(len(ours.trace), len(ref.trace))
    diff = float(np.max(np.abs(ours.trace[:n, 1:4] - ref.trace[:n, 1:4]))) if n else 0.0
    agree = len(ours.trace) == len(ref.trace) and diff <= AGREE_M and ours.outcome == ref.outcome
    sim_s = ours.t_end_s
    rtf = sim_s / best_ours
    rtf_ref = ref.t_end_s / best_ref
    return {
        "bench": "sim",
        "scenario": BENCH_SCENARIO,
        "sim_s": round(sim_s, 3),
        "wall_s": round(best_ours, 4),
        "realtime_factor": round(rtf, 2),
        "anchor": "Quadrotor.step_reference (numpy physics)",
        "anchor_realtime_factor": round(rtf_ref, 2),
        "ratio": round(rtf / rtf_ref, 3),
        "agree": bool(agree),
        "max_trajectory_diff_m": diff,
        "physics_rate_hz": scenario.sim.physics_rate_hz,
        "estimator_rate_hz": settings.estimator.rate_hz,
        "final_state": ours.final_state,
    }
