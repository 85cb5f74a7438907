"""Plans equal to the recorded ones: fixed problems, several closed-loop steps, every back-end.

The recording (tests/data/planner_plans.npz) holds the inputs of every step (state, u_prev,
obstacle centres and clearances) and the plan each back-end returned. Replaying the inputs
into a fresh planner reproduces the warm-start chain, so the plans must match the
recorded ones within PLAN_TOL. Regenerate (only when a plan change is intended and
explained in the commit):

    python -m tests.unit.test_planner_recorded --write
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from planner import Planner, PlannerConfig
from planner.backends import available_backends
from planner.bench import OBSTACLES, R_OBS_M, obstacle_positions
from planner.model import rk4_np

DATA = Path(__file__).resolve().parents[1] / "data" / "planner_plans.npz"
BACKENDS = ("sqp_rti_hpipm", "ipopt", "fatrop")
# (name, obstacle count, time offset of the run s, steps): free flight, a far and a near
# projectile, two and four crossing obstacles; the long runs reach the steady solves
# after the appearance (where the real-time iteration's fast paths work).
CASES = (("free", 0, 0.0, 6), ("far1", 1, 0.0, 6), ("near1", 1, 0.45, 6), ("two", 2, 0.3, 6),
         ("four", 4, 0.3, 6), ("long1", 1, 0.0, 24), ("long2", 2, 0.0, 24),
         ("long4", 4, 0.0, 24))
PLANT_DT_S = 0.005
# Tolerance on every input of the plan (thrust m/s^2, angles rad). The interior-point
# back-ends converge to nlp_tol = 1e-6. The real-time iteration solves a QP either with
# HPIPM (interior point, to its tolerance) or exactly on a guessed active set (LDL); the
# two agree to about 1e-5, so a plan may move by that much where the recording used the
# other one.
PLAN_TOL = {"sqp_rti_hpipm": 2e-5, "ipopt": 1e-5, "fatrop": 1e-5}
LONG_DEADLINE_MS = 1e4  # no result may depend on the machine's load


def _config(backend: str) -> PlannerConfig:
    # one start per solve: the recording pins each back-end's solution from the warm start;
    # the escape starts (a choice between such solutions) are tested on their own
    return replace(PlannerConfig(), backend=backend, fallback_backends=(),
                   deadline_ms=LONG_DEADLINE_MS, escape_offset_m=0.0)


def _case_inputs(cfg: PlannerConfig, count: int, t0_s: float, k: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    n, m = cfg.horizon_steps, cfg.max_obstacles
    j = np.arange(n + 1)
    obs = np.zeros((m, n + 1, 3))
    clr = np.zeros((m, n + 1))
    act = np.zeros(m, dtype=bool)
    if count:
        t = t0_s + (k + j) * cfg.ts_s
        obs[:count] = obstacle_positions(t, count, cfg.gravity_m_s2)
        clr[:count] = R_OBS_M + cfg.safety_radius_max_m * j / n
        act[:count] = True
    x_ref = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    return obs, clr, act, x_ref


def record(backend: str) -> dict[str, np.ndarray]:
    """Fly every case closed loop (RK4 plant) and keep the inputs and plans."""
    cfg = _config(backend)
    planner = Planner(cfg)
    out: dict[str, np.ndarray] = {}
    for name, count, t0_s, steps in CASES:
        planner.reset()
        x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        u_prev = np.asarray(cfg.u_ref, dtype=float)
        xs, ups, us = [], [], []
        for k in range(steps):
            obs, clr, act, x_ref = _case_inputs(cfg, count, t0_s, k)
            plan = planner.solve(x, u_prev, x_ref, obs, clr, act)
            xs.append(x.copy())
            ups.append(u_prev.copy())
            us.append(np.array(plan.u_traj))
            for _ in range(round(cfg.ts_s / PLANT_DT_S)):
                x = rk4_np(x, plan.u0, PLANT_DT_S, cfg=cfg)
            u_prev = np.array(plan.u0)
        out[f"{backend}/{name}/x"] = np.array(xs)
        out[f"{backend}/{name}/u_prev"] = np.array(ups)
        out[f"{backend}/{name}/u_traj"] = np.array(us)
    return out


def _recording() -> dict[str, np.ndarray]:
    with np.load(DATA, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


@pytest.fixture(scope="module")
def recording() -> dict[str, np.ndarray]:
    return _recording()


def test_recording_covers_cases(recording):
    assert len(OBSTACLES) >= max(c for _, c, _, _ in CASES)
    for backend in BACKENDS:
        for name, _, _, steps in CASES:
            assert recording[f"{backend}/{name}/u_traj"].shape[0] == steps


@pytest.mark.parametrize("backend", BACKENDS)
def test_plans_equal_recorded(recording, backend):
    if backend not in available_backends():
        pytest.skip(f"{backend} is not installed")
    cfg = _config(backend)
    planner = Planner(cfg)
    worst = 0.0
    for name, count, t0_s, steps in CASES:
        planner.reset()
        xs = recording[f"{backend}/{name}/x"]
        ups = recording[f"{backend}/{name}/u_prev"]
        want = recording[f"{backend}/{name}/u_traj"]
        for k in range(steps):
            obs, clr, act, x_ref = _case_inputs(cfg, count, t0_s, k)
            plan = planner.solve(xs[k], ups[k], x_ref, obs, clr, act)
            err = float(np.max(np.abs(plan.u_traj - want[k])))
            worst = max(worst, err)
            assert err <= PLAN_TOL[backend], f"{backend} {name} step {k}: plan moved by {err:.2e}"
    assert np.isfinite(worst)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="record the plans of tests/data/planner_plans.npz")
    ap.add_argument("--write", action="store_true", help="overwrite the recording")
    args = ap.parse_args(argv)
    data: dict[str, np.ndarray] = {}
    for backend in BACKENDS:
        if backend not in available_backends():
            raise SystemExit(f"{backend} is not installed: the recording needs every back-end")
        data.update(record(backend))
    if args.write:
        np.savez_compressed(DATA, **data)
    else:
        old = _recording()
        moved = {k: float(np.max(np.abs(v - old[k]))) for k, v in data.items()
                 if k.endswith("u_traj")}
        for k, e in sorted(moved.items()):
            print(f"{k}: {e:.3e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
