"""Nonlinear MPC on roll, pitch and thrust with parametric obstacle spheres (pure computation).

    from planner import Planner, PlannerConfig
    planner = Planner(PlannerConfig())            # builds, compiles, first solves
    plan = planner.solve(x, u_prev, x_ref, obs_pos_m, clearance_m, active)
    plan.u0                                       # (T m/s^2, phi_ref rad, theta_ref rad)

Baselines with the same call shape (planner.baselines): build_planner(variant, cfg) for
"nmpc", "nmpc-static", "apf" or "hover".

Frames: NWU (z up), R = Ry(theta) Rx(phi). Benchmark: `python -m planner.bench --json`.
"""

from planner.backends import available_backends
from planner.baselines import (
    VARIANTS,
    ApfConfig,
    ApfPlanner,
    NoAvoidancePlanner,
    StaticObstaclePlanner,
    build_planner,
)
from planner.config import PlannerConfig
from planner.planner import Plan, Planner

__all__ = ["VARIANTS", "ApfConfig", "ApfPlanner", "NoAvoidancePlanner", "Plan", "Planner",
           "PlannerConfig", "StaticObstaclePlanner", "available_backends", "build_planner"]
