"""Hover-LQR feedback for the real-time iteration's plan rollout.

After a large step the open-loop rollout of the QP's inputs drifts from the linearised
prediction; the rollout with LQR feedback on the QP trajectory stays near it (and so near
the half-spaces it satisfies). The gain is that of the config's model about hover: the
feedback only has to keep the rollout near the QP's trajectory, not be optimal for the
identified model.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from planner.config import PlannerConfig
from planner.model import NU, NX, euler_ca
from planner.problem import NZ, Problem


def hover_lqr_gain(cfg: PlannerConfig) -> np.ndarray:
    """Infinite-horizon LQR gain K[3, 11] of the stage cost about hover, u = K (z - z_ref).

    Used to roll the plan out with feedback on the QP trajectory: after a large step the
    open-loop rollout drifts from the linearised prediction, the closed-loop one stays near
    it (and so near the half-spaces it satisfies).
    """
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    f = euler_ca(x, u, cfg=cfg)
    jac = ca.Function("hover_jacobians", [x, u], [ca.jacobian(f, x), ca.jacobian(f, u)])
    hover = np.zeros(NX)
    ax, bx = (np.array(m) for m in jac(hover, np.array(cfg.u_ref)))
    a = np.zeros((NZ, NZ))
    a[:NX, :NX] = ax
    b = np.zeros((NZ, NU))
    b[:NX] = bx
    b[NX:] = np.eye(NU)
    q = np.diag(np.concatenate([cfg.q_x, cfg.q_du]))
    r = np.diag(cfg.q_u) + np.diag(cfg.q_du)
    s = np.zeros((NU, NZ))
    s[:, NX:] = -np.diag(cfg.q_du)
    p = q.copy()
    k = np.zeros((NU, NZ))
    for _ in range(2000):
        g = r + b.T @ p @ b
        h = s + b.T @ p @ a
        k_new = -np.linalg.solve(g, h)
        p = q + a.T @ p @ a + h.T @ k_new
        if np.max(np.abs(k_new - k)) < 1e-12:
            break
        k = k_new
    return k_new


def feedback_rollout(cfg: PlannerConfig, problem: Problem, gain: np.ndarray) -> ca.Function:
    """(v, p) -> v_fb: inputs u_k + K (z_k - z_k^qp), clipped to the box and the rate window
    of u_{k-1}, states rolled out with the model from z_0; slacks kept. K is the LQR gain of
    the config's model (feedback only has to keep the rollout near the QP's trajectory)."""
    lay = problem.layout
    v = problem.v
    k_dm = ca.DM(gain)
    z = problem.zs[0]
    parts = []
    for k in range(lay.n):
        z_qp, w_qp = problem.zs[k], problem.ws[k]
        u = problem.limits.project_sym(w_qp[:NU] + ca.mtimes(k_dm, z - z_qp), z[NX:])
        parts += [z, u, w_qp[NU]]
        z = ca.vertcat(euler_ca(z[:NX], u, cfg=cfg, theta_model=problem.theta), u)
    parts.append(z)
    return ca.Function("rti_feedback", [v, problem.p], [ca.vertcat(*parts)])
