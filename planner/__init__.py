"""Nonlinear MPC on roll, pitch and thrust with parametric obstacle spheres (pure computation)."""
