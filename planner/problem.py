"""The NMPC of eq. 8 as a stage-local multiple-shooting problem, shared by every back-end.

Stage k (k = 0..N-1) has the augmented state z_k = [x_k (8), u_{k-1} (3)] and the stage
input w_k = [u_k (3), s_k (1)], s_k >= 0 a slack shared by the obstacle constraints of the
stage. Carrying u_{k-1} in the state makes the smoothness cost and the rate limit (eq. 6)
stage-local. Under forward Euler p_{k+1} = p_k + Ts v_k, so the sphere constraint of
prediction step j = k+1 (eqs. 3-5) is a function of z_k alone:

    |p_k + Ts v_k - c_{i,k+1}| + s_k >= clearance_{i,k+1}     for every active slot i.

Cost (eq. 2): sum_k |x_k - x_ref|^2_Qx + |u_k - u_ref|^2_Qu + |u_k - u_{k-1}|^2_Qdu
+ w_lin s_k + w_quad s_k^2, plus |x_N - x_ref|^2_Qx.

Variable vector (what fatrop and HPIPM want): [z_0, w_0, z_1, w_1, ..., z_{N-1}, w_{N-1}, z_N].
Constraint vector per stage: dynamics (11 rows) then rate (2 rows) then obstacles (M rows).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from planner.cache import BUILD_LOCK, Bundle, default_cache
from planner.config import PlannerConfig
from planner.model import NTHETA, NU, NX, ModelParams, equilibrium, euler_ca

logger = logging.getLogger(__name__)

NZ = NX + NU  # augmented state
NW = NU + 1  # input + slack
DIST_EPS_M2 = 1e-8


def all_finite(a: np.ndarray) -> bool:
    """Every entry finite: a finite a.a proves it, else every entry is checked."""
    f = a.ravel()
    return math.isfinite(f.dot(f)) or bool(np.isfinite(f).all())


def sphere_distance(d: ca.SX) -> ca.SX:
    """|d|, smoothed by DIST_EPS_M2 so that its gradient exists at d = 0 (all back-ends)."""
    return ca.sqrt(ca.dot(d, d) + DIST_EPS_M2)


@dataclass(frozen=True, eq=False)
class InputLimits:
    """The input box of eq. 7 and the rate window of eq. 6 (thrust is not rate limited)."""

    u_min: np.ndarray
    u_max: np.ndarray
    rate_limit: np.ndarray  # |u_k - u_{k-1}| <= rate_limit per component
    u_ref: np.ndarray  # hover, what a non-finite input becomes

    @classmethod
    def from_config(cls, cfg: PlannerConfig) -> InputLimits:
        return cls(np.asarray(cfg.u_min, dtype=float), np.asarray(cfg.u_max, dtype=float),
                   np.array([np.inf, cfg.dphi_max_rad, cfg.dtheta_max_rad]),
                   np.asarray(cfg.u_ref, dtype=float))

    def project(self, u: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """u moved into the box and the rate window of u_prev; a NaN or inf entry becomes
        hover's. Never NaN."""
        if not all_finite(u):
            u = np.where(np.isfinite(u), u, self.u_ref)
        lo = np.maximum(self.u_min, u_prev - self.rate_limit)
        hi = np.minimum(self.u_max, u_prev + self.rate_limit)
        return np.minimum(np.maximum(u, lo), hi)

    def project_sym(self, u: ca.SX, u_prev: ca.SX) -> ca.SX:
        """Casadi twin of project for finite u."""
        lim = ca.DM(self.rate_limit)
        lo = ca.fmax(ca.DM(self.u_min), u_prev - lim)
        hi = ca.fmin(ca.DM(self.u_max), u_prev + lim)
        return ca.fmin(ca.fmax(u, lo), hi)


@dataclass(frozen=True)
class Layout:
    """Index bookkeeping of the stacked variable and constraint vectors."""

    n: int  # horizon
    m: int  # obstacle slots

    @property
    def n_var(self) -> int:
        return self.n * (NZ + NW) + NZ

    @property
    def ng_stage(self) -> int:
        return 2 + self.m

    @property
    def n_con(self) -> int:
        return self.n * (NZ + self.ng_stage)

    def z_idx(self, k: int) -> int:
        return k * (NZ + NW)

    def w_idx(self, k: int) -> int:
        return k * (NZ + NW) + NZ

    def split(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Stacked vector -> (z[N+1, 11], w[N, 4])."""
        v = np.asarray(v, dtype=float).ravel()
        body = v[: self.n * (NZ + NW)].reshape(self.n, NZ + NW)
        z = np.vstack([body[:, :NZ], v[-NZ:][None, :]])
        return z, body[:, NZ:]

    def stack(self, z: np.ndarray, w: np.ndarray) -> np.ndarray:
        """(z[N+1, 11], w[N, 4]) -> stacked vector."""
        body = np.hstack([z[:-1], w])
        return np.concatenate([body.ravel(), z[-1]])


@dataclass(frozen=True)
class ParamOffsets:
    """Where each block of the parameter vector p starts (c and r column-major, casadi)."""

    n: int  # horizon
    m: int  # obstacle slots

    x0: int = 0

    @property
    def u_prev(self) -> int:
        return NX

    @property
    def x_ref(self) -> int:
        return NX + NU

    @property
    def theta(self) -> int:
        return 2 * NX + NU

    @property
    def c(self) -> int:
        """Obstacle centres c[N, 3M]."""
        return 2 * NX + NU + NTHETA

    @property
    def r(self) -> int:
        """Clearances r[N, M]."""
        return self.c + 3 * self.n * self.m

    @property
    def active(self) -> int:
        """Active flags [M]."""
        return self.r + self.n * self.m

    @property
    def size(self) -> int:
        return self.active + self.m


# Built on first use (a Problem whose Functions come from the disk cache never builds them).
_SYMBOLIC = frozenset({"v", "p", "x0", "u_prev", "x_ref", "theta", "c", "r", "active", "zs",
                       "ws", "cost", "g", "lbg", "ubg", "lbx", "ubx", "_g_parts",
                       "_obstacle_rows"})


class Problem:
    """Symbolic NMPC: cost, constraints and their bounds as functions of runtime parameters.

    Parameters (all numeric at solve time): x0[8], u_prev[3], x_ref[8], the model
    parameters theta[9] (ModelParams.as_vector order, so identified values need no rebuild),
    centres c[N, 3M] and clearances r[N, M] for prediction steps j = 1..N, active[M] in {0, 1}.
    ``offsets`` names where each block starts. The symbolic expressions (v, p, cost, g, ...)
    are built on first access; evaluate_function() and bounds_function() come from the
    disk cache (planner.cache) when it holds them.
    """

    def __init__(self, cfg: PlannerConfig) -> None:
        self.cfg = cfg
        n, m = cfg.horizon_steps, cfg.max_obstacles
        self.layout = Layout(n, m)
        self.offsets = ParamOffsets(n, m)
        self._theta_default = ModelParams.from_config(cfg).as_vector()
        self.o_obstacles = self.offsets.c
        self.n_p = self.offsets.size
        self.equality = ([True] * NZ + [False] * self.layout.ng_stage) * n
        self._functions: dict[str, ca.Function] = {}
        self.limits = InputLimits.from_config(cfg)

    def __getattr__(self, name: str):
        if name in _SYMBOLIC and "_symbolic_built" not in self.__dict__:
            self._build_symbolic()
            return self.__dict__[name]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def _build_symbolic(self) -> None:
        with BUILD_LOCK:
            if "_symbolic_built" not in self.__dict__:
                self._build_symbolic_locked()
                self.__dict__["_symbolic_built"] = True

    def _build_symbolic_locked(self) -> None:
        cfg = self.cfg
        n, m = cfg.horizon_steps, cfg.max_obstacles
        lay, off = self.layout, self.offsets
        self.v = ca.SX.sym("v", lay.n_var)
        self.p = ca.SX.sym("p", self.n_p)
        self.x0 = self.p[off.x0: off.x0 + NX]
        self.u_prev = self.p[off.u_prev: off.u_prev + NU]
        self.x_ref = self.p[off.x_ref: off.x_ref + NX]
        self.theta = self.p[off.theta: off.theta + NTHETA]
        self.c = ca.reshape(self.p[off.c: off.r], n, 3 * m)
        self.r = ca.reshape(self.p[off.r: off.active], n, m)
        self.active = self.p[off.active: off.size]

        zs = [self.v[lay.z_idx(k): lay.z_idx(k) + NZ] for k in range(n + 1)]
        ws = [self.v[lay.w_idx(k): lay.w_idx(k) + NW] for k in range(n)]
        self.zs, self.ws = zs, ws

        cost = 0
        g_parts, lbg_parts, ubg_parts = [], [], []
        self._obstacle_rows: list[int] = []  # index in g_parts of every obstacle row
        dmax = ca.DM([cfg.dphi_max_rad, cfg.dtheta_max_rad])
        inf = ca.inf
        for k in range(n):
            x, up = zs[k][:NX], zs[k][NX:]
            u, s = ws[k][:NU], ws[k][NU]
            cost += self.stage_cost(x, u, up)
            cost += cfg.slack_weight_lin * s + cfg.slack_weight_quad * s * s
            # dynamics first (fatrop / HPIPM stage order): z_{k+1} - F(z_k, w_k) = 0
            x_next = euler_ca(x, u, cfg=cfg, theta_model=self.theta)
            g_parts.append(zs[k + 1] - ca.vertcat(x_next, u))
            lbg_parts.append(ca.DM.zeros(NZ))
            ubg_parts.append(ca.DM.zeros(NZ))
            # rate limit on phi_ref, theta_ref
            g_parts.append(u[1:3] - up[1:3])
            lbg_parts.append(-dmax)
            ubg_parts.append(dmax)
            if m:
                p_next = x[0:3] + cfg.ts_s * x[3:6]
                for i in range(m):
                    ci = self.c[k, 3 * i: 3 * i + 3].T
                    d = p_next - ci
                    self._obstacle_rows.append(len(g_parts))
                    g_parts.append(sphere_distance(d) + s)
                    lbg_parts.append(ca.if_else(self.active[i] > 0.5, self.r[k, i], -inf))
                    ubg_parts.append(inf)
        cost += self.terminal_cost(zs[n][:NX])
        self.cost = cost
        self._g_parts = g_parts
        self.g = ca.vertcat(*g_parts)
        self.lbg = ca.vertcat(*lbg_parts)
        self.ubg = ca.vertcat(*ubg_parts)

        # variable bounds: z_0 = [x0, u_prev]; u_k in the box; s_k >= 0; other states free
        lbx = [ca.vertcat(self.x0, self.u_prev)]
        ubx = [ca.vertcat(self.x0, self.u_prev)]
        u_lo = ca.DM([*list(cfg.u_min), 0.0])
        u_hi = ca.DM([*list(cfg.u_max), inf])
        for _ in range(n):
            lbx += [u_lo, -inf * ca.DM.ones(NZ)]
            ubx += [u_hi, inf * ca.DM.ones(NZ)]
        self.lbx = ca.vertcat(*lbx)
        self.ubx = ca.vertcat(*ubx)

    def halfspace_g(self, v_bar: ca.SX, inside_weight_z: float) -> ca.SX:
        """g with every sphere row replaced by the half-space n'(p_{k+1} - c) + s_k.

        n depends on the linearisation point v_bar only (treat it as constant). Outside
        the sphere n is the tangent normal (p_bar - c)/|p_bar - c|, which makes the row the
        first-order expansion of the distance. Inside, where the tangent normal says little,
        n is the offset from the obstacle's path (perpendicular to its velocity) with its
        vertical part weighted by inside_weight_z: thrust moves the vehicle vertically at
        once, while sideways motion must wait for the attitude. Any unit n gives a
        half-space outside the sphere, so the row stays conservative.
        """
        cfg, lay = self.cfg, self.layout
        n, m = lay.n, lay.m
        parts = list(self._g_parts)
        row = 0
        wz = ca.DM([1.0, 1.0, inside_weight_z])
        for k in range(n):
            zb = v_bar[lay.z_idx(k): lay.z_idx(k) + NZ]
            z = self.zs[k]
            s = self.ws[k][NU]
            pb_next = zb[0:3] + cfg.ts_s * zb[3:6]
            p_next = z[0:3] + cfg.ts_s * z[3:6]
            k0, k1 = max(k - 1, 0), min(k + 1, n - 1)
            for i in range(m):
                ci = self.c[k, 3 * i: 3 * i + 3].T
                vo = self.c[k1, 3 * i: 3 * i + 3].T - self.c[k0, 3 * i: 3 * i + 3].T
                o_hat = vo / ca.sqrt(ca.dot(vo, vo) + 1e-12)
                d = pb_next - ci
                dist = sphere_distance(d)
                n_out = d / dist
                d_perp = (d - ca.dot(d, o_hat) * o_hat) * wz + ca.DM([0.0, 0.0, 1e-4])
                n_in = d_perp / ca.norm_2(d_perp)
                nrm = ca.if_else(dist >= self.r[k, i], n_out, n_in)
                parts[self._obstacle_rows[row]] = ca.dot(nrm, p_next - ci) + s
                row += 1
        return ca.vertcat(*parts)

    def references(self) -> tuple[ca.SX, ca.SX]:
        """(x_ref, u_ref) of eq. 2 against the model's disturbance: the hover that holds
        against it (``planner.model.equilibrium``) replaces eq. 2's level hover [g, 0, 0] in
        u_ref and adds its tilt to x_ref's attitude, so a steady wind costs no offset. With
        no disturbance both are eq. 2's."""
        refs = self.__dict__.get("_refs")
        if refs is not None:
            return refs
        thrust, phi, theta, phi_ref, theta_ref = equilibrium(
            self.theta, self.cfg.gravity_m_s2, sqrt=ca.sqrt, atan2=ca.atan2, asin=ca.asin)
        x_ref = self.x_ref + ca.vertcat(ca.DM.zeros(NX - 2), phi, theta)
        refs = self.__dict__["_refs"] = (x_ref, ca.vertcat(thrust, phi_ref, theta_ref))
        return refs

    def stage_cost(self, x: ca.SX, u: ca.SX, u_prev: ca.SX) -> ca.SX:
        """The paper's eq. 2 stage cost (tracking, input and input-change terms; no slack)."""
        cfg = self.cfg
        x_ref, u_ref = self.references()
        ex, eu, du = x - x_ref, u - u_ref, u - u_prev
        q_x, q_u, q_du = (ca.diag(ca.DM(q)) for q in (cfg.q_x, cfg.q_u, cfg.q_du))
        return ca.bilin(q_x, ex, ex) + ca.bilin(q_u, eu, eu) + ca.bilin(q_du, du, du)

    def terminal_cost(self, x: ca.SX) -> ca.SX:
        """The terminal term of eq. 2."""
        ex = x - self.references()[0]
        return ca.bilin(ca.diag(ca.DM(self.cfg.q_x)), ex, ex)

    def _cached(self, name: str, build: Callable[[], ca.Function]) -> ca.Function:
        f = self._functions.get(name)
        if f is None:
            with BUILD_LOCK:  # checked again: another thread may have loaded it meanwhile
                f = self._functions.get(name)
                if f is None:
                    f = self._functions[name] = default_cache().get_or_build(
                        f"problem_{name}", self.cfg.build_material(),
                        lambda: Bundle({name: build()})).functions[name]
        return f

    def bounds_function(self) -> ca.Function:
        """(p) -> (lbx, ubx, lbg, ubg)."""
        return self._cached("bounds", self._bounds_function)

    def evaluate_function(self) -> ca.Function:
        """(v, p) -> (u_traj[N*3], x_roll[(N+1)*8], clearance violation, rate violation, cost).

        x_roll is the forward-Euler rollout of the plan's inputs from x0 (what the plan
        really predicts); violations are measured on it against the exact spheres.
        """
        return self._cached("evaluate", self._evaluate_function)

    def _bounds_function(self) -> ca.Function:
        return ca.Function("bounds", [self.p], [self.lbx, self.ubx, self.lbg, self.ubg],
                           ["p"], ["lbx", "ubx", "lbg", "ubg"])

    def _evaluate_function(self) -> ca.Function:
        cfg, lay = self.cfg, self.layout
        n, m = lay.n, lay.m
        us = [self.ws[k][:NU] for k in range(n)]
        x = self.x0
        xs = [x]
        viol = ca.SX(0)
        for k in range(n):
            x = euler_ca(x, us[k], cfg=cfg, theta_model=self.theta)
            xs.append(x)
            for i in range(m):
                dist = sphere_distance(x[0:3] - self.c[k, 3 * i: 3 * i + 3].T)
                viol = ca.fmax(viol, self.active[i] * (self.r[k, i] - dist))
        rate = ca.SX(0)
        up = self.u_prev
        dmax = ca.DM([cfg.dphi_max_rad, cfg.dtheta_max_rad])
        for k in range(n):
            rate = ca.fmax(rate, ca.mmax(ca.fabs(us[k][1:3] - up[1:3]) - dmax))
            up = us[k]
        return ca.Function(
            "evaluate", [self.v, self.p],
            [ca.vertcat(*us), ca.vertcat(*xs), viol, rate, self.cost],
            ["v", "p"], ["u", "x", "viol", "rate", "cost"])

    def pack(self, x0: np.ndarray, u_prev: np.ndarray, x_ref: np.ndarray, c: np.ndarray,
             r: np.ndarray, act: np.ndarray, model: ModelParams | None = None) -> np.ndarray:
        """Numeric parameter vector (casadi's column-major order for the matrices).

        ``model`` None: the config's parameters.
        """
        theta = self._theta_default if model is None else model.as_vector()
        return np.concatenate([x0, u_prev, x_ref, theta, c.ravel(order="F"),
                               r.ravel(order="F"), act])

    def pack_obstacles(self, obs_pos_m: np.ndarray, clearance_m: np.ndarray,
                       active: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Validated arrays (slots, N+1, ...) -> (c[N, 3M], r[N, M], active[M]) for j = 1..N.

        Inactive slots are replaced by harmless values, so their content never matters.
        """
        m = self.cfg.max_obstacles
        n = self.cfg.horizon_steps
        c = np.zeros((n, 3 * m))
        r = np.zeros((n, m))
        act = np.zeros(m)
        k = obs_pos_m.shape[0]
        for i in range(k):
            if active[i]:
                c[:, 3 * i: 3 * i + 3] = obs_pos_m[i, 1:, :]
                r[:, i] = clearance_m[i, 1:]
                act[i] = 1.0
        return c, r, act
