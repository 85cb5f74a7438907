"""Nonlinear MPC on roll, pitch and thrust with parametric obstacle spheres (pure computation)."""

from planner.backends import available_backends
from planner.config import PlannerConfig
from planner.planner import Plan, Planner

__all__ = ["Plan", "Planner", "PlannerConfig", "available_backends"]
