"""The planner object: validation, warm start, deadline, fallback chain and the final guard.

Plan.status values:
  "ok"                          primary back-end solved within the deadline
  "late"                        primary solved but past deadline_ms (plan is fresh and valid)
  "fallback:<backend>:<why>"    primary failed; the named fallback back-end solved it
  "fallback:shifted:<why>"      every back-end failed; the previous plan shifted by one step
Any status may end in "+u0_projected" when the final guard had to move u0 into the input
box or the rate window of u_prev. Only "ok" has plan.ok == True.
A fallback back-end runs only while half the deadline is left and is built with that half
as its own time cap, so a failing step returns within about one deadline. __init__ returns
once the primary can plan (its first slot variants loaded and exercised); the rest of the
primary and the fallbacks that the disk cache (planner.cache) holds load in a thread
(deserialising leaves the interpreter free), and a solve that needs a part not loaded yet
waits for it: a slot variant always; a fallback (needed once the primary failed) only
when ``deterministic`` is set, as lockstep runs set it, so that no plan depends on how
far the loading got. wait_ready() waits for everything (the companion calls it before
OFFBOARD on the wall clock).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from dataclasses import dataclass, replace

import numpy as np

from planner.backends import BACKEND_CLASSES, DEFAULT_BACKEND, Backend, BackendResult
from planner.cache import default_cache
from planner.config import PlannerConfig
from planner.model import NU, NX, ModelParams, euler_np
from planner.problem import NW, NZ, Problem, all_finite

logger = logging.getLogger(__name__)

PROJECTION_TOL = 1e-7
FALLBACK_SHARE = 0.5  # share of the deadline a fallback back-end needs and may use
# a start on an empty disk cache, by primary back-end (s; `python -m planner.bench`, "build"
# cold, on a 2-core machine with the C compiler): said once, as nothing else shows meanwhile
COLD_BUILD_S = {"sqp_rti_hpipm": 20.0}
ESCAPE_SHARE = 0.5  # share of the deadline the first solve and its escape starts may use
# the escape starts, in order: the warm start moved up (+1), down (-1), and hover at the
# state (0); their count sets the first solve's part of the escape share
ESCAPE_SIGNS: tuple[float, ...] = (1.0, -1.0, 0.0)


@dataclass(frozen=True)
class Plan:
    """One NMPC solution in the planner frame (NWU)."""

    u0: np.ndarray  # [3] = (T m/s^2, phi_ref rad, theta_ref rad)
    u_traj: np.ndarray  # [N, 3]
    x_traj: np.ndarray  # [N+1, 8], forward-Euler prediction of u_traj from x
    ok: bool
    status: str
    solve_ms: float
    iterations: int
    cost: float
    max_clearance_violation_m: float
    max_rate_violation_rad: float
    backend: str


def _as_array(value: object, name: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric array ({exc})") from None
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    return a


# How long before a solve its pre-warm (Planner.prewarm) should run on the wall clock:
# one cold linearisation, Riccati solve and evaluation (0.3-0.6 ms here) fit in it
PREWARM_LEAD_S = 0.002


class Planner:
    """NMPC of Lindqvist et al. (2020); built (or loaded from the disk cache) and
    exercised in __init__.

    backends: optional ready-made back-ends (sharing one Problem), tried in order; by
    default config.backend followed by config.fallback_backends.
    """

    def __init__(self, config: PlannerConfig | None = None, *,
                 backends: list[Backend] | None = None) -> None:
        self.cfg = cfg = config or PlannerConfig()
        self.problem = backends[0].problem if backends else Problem(cfg)
        self.layout = self.problem.layout
        pending: list[str] = []
        if backends is None:
            primary = DEFAULT_BACKEND if cfg.backend == "auto" else cfg.backend
            names = [primary] + [b for b in cfg.fallback_backends if b != primary]
            for b in names:
                if b not in BACKEND_CLASSES:
                    raise ValueError(f"backend: {b!r} is not installed (alpaqa_panoc needs the "
                                     "optional extra: pip install 'dynobs-nmpc[alpaqa]')")
            # fallbacks the disk cache holds are loaded in the background (deserialising
            # leaves the interpreter free); building one anew would hold it, so it is done now
            half = replace(cfg, deadline_ms=FALLBACK_SHARE * cfg.deadline_ms)
            if primary in COLD_BUILD_S and not BACKEND_CLASSES[primary].is_cached(cfg):
                # the one slow start a user sees without a word otherwise
                logger.warning("%s is not in the disk cache for this configuration; "
                               "building it (about %.0f s on 2 cores, once; later starts "
                               "load it from %s)", primary, COLD_BUILD_S[primary],
                               default_cache().directory)
            pending = [b for b in names[1:] if BACKEND_CLASSES[b].is_cached(half)]
            backends = [BACKEND_CLASSES[b](cfg if i == 0 else half, self.problem)
                        for i, b in enumerate(names) if i == 0 or b not in pending]
        if not backends:
            raise ValueError("backends: need at least one back-end")
        self.backends = backends
        self.backend_name = backends[0].name
        self.stats: Counter[str] = Counter()
        # a solve whose primary failed waits for the fallbacks still loading (lockstep:
        # the same plans on any machine); False: it goes on with those loaded (wall clock)
        self.deterministic = False
        self.limits = self.problem.limits
        self._v_prev: np.ndarray | None = None
        # the last plan could not keep its clearance: this one shares its time with the starts
        self._escaping = False
        self._model: ModelParams | None = None
        # the fallbacks the cache holds load in one thread from now on, the primary's other
        # slot variants in another once its first ones have been exercised
        self._loaders = [threading.Thread(target=self._load_fallbacks, args=(pending,),
                                          name="planner-fallbacks", daemon=True)]
        self._loaders[0].start()
        self._warm_up(self.backends[:1])
        self._loaders.append(threading.Thread(target=self._complete_primary,
                                              name="planner-variants", daemon=True))
        self._loaders[1].start()
        self.stats.clear()

    # ------------------------------------------------------------------ public
    @property
    def ready(self) -> bool:
        """Everything loaded: no solve will wait for a part of the planner."""
        return not any(t.is_alive() for t in self._loaders)

    def wait_ready(self, timeout_s: float | None = None) -> bool:
        """Wait until everything is loaded (``ready``); False if timeout_s passed first."""
        end = None if timeout_s is None else time.monotonic() + timeout_s
        for t in self._loaders:
            t.join(None if end is None else max(0.0, end - time.monotonic()))
        return self.ready

    def solve(self, x: np.ndarray, u_prev: np.ndarray, x_ref: np.ndarray,
              obs_pos_m: np.ndarray, clearance_m: np.ndarray, active: np.ndarray, *,
              model: ModelParams | None = None, deadline_ms: float | None = None) -> Plan:
        """One control step. Raises ValueError (naming the field) on bad input only.

        ``model``: identified model parameters (None: the config's). They are clipped into
        the stable box of planner.model before use, so no estimate can destabilise the
        prediction; the plan's x_traj is predicted with them. ``deadline_ms`` overrides the
        config's for this call (a lockstep simulation, where the plant waits, passes a long
        one so that no result depends on how busy the machine is).
        """
        t0 = time.perf_counter()
        x, u_prev, x_ref, obs, clr, act = self._validate(x, u_prev, x_ref, obs_pos_m,
                                                         clearance_m, active)
        x, u_prev = self._sanitise(x, u_prev)
        if model is not None and not model.is_bounded():
            self.stats["model_clipped"] += 1
            model = model.bounded()
        self._model = model
        c, r, a = self.problem.pack_obstacles(obs, clr, act)
        p = self.problem.pack(x, u_prev, x_ref, c, r, a, model)
        guess = self._guess(x, u_prev)
        deadline = self.cfg.deadline_ms if deadline_ms is None else deadline_ms
        res: BackendResult | None = None
        status = ""
        used = self.backends[0].name
        reason = ""
        iterate: np.ndarray | None = None  # primary's unfinished iterate, to warm start from
        for i, be in enumerate(self.backends):
            left = deadline - (time.perf_counter() - t0) * 1e3
            if i > 0 and left < FALLBACK_SHARE * deadline:
                break
            escape = i == 0 and self.cfg.escape_offset_m > 0.0
            budget = left
            if escape and self._escaping:  # leave the starts their share of the time
                budget = min(left, ESCAPE_SHARE * deadline / (1 + len(ESCAPE_SIGNS)))
            r_i = self._run(be, guess, p, budget)
            if escape:
                self._escaping = r_i.ok \
                    and r_i.max_clearance_violation_m > self.cfg.escape_trigger_m
                if self._escaping:
                    r_i = self._escape_starts(be, guess, p, r_i, t0, deadline)
            if r_i.ok:
                res, used = r_i, be.name
                late = (time.perf_counter() - t0) * 1e3 > deadline
                status = ("late" if late else "ok") if i == 0 else f"fallback:{be.name}:{reason}"
                break
            reason = reason or f"{be.name}_{r_i.reason}"
            if i == 0 and r_i.iterations > 0 and np.isfinite(r_i.v).all():
                iterate = r_i.v  # the back-end keeps its own duals of that iterate
            else:
                be.reset()
            if i == 0 and self.deterministic:
                self._loaders[0].join()  # every fallback in the list before the next one
        if res is None:
            res = self._shifted(guess, p)
            used = "shifted"
            status = f"fallback:shifted:{reason or 'deadline'}"
        u0 = res.u_traj[0].copy()
        u0_safe = self._guard(u0, u_prev)
        if max(map(abs, (u0_safe - u0).tolist())) > PROJECTION_TOL:
            status += "+u0_projected"
            self.stats["u0_projected"] += 1
            logger.warning("u0 projected into limits (%s): %s -> %s", status, u0, u0_safe)
        res.u_traj[0] = u0_safe
        if used == "shifted" and iterate is not None:
            self._v_prev = iterate.copy()  # an interrupted solve is the better next guess
        else:
            self._v_prev = res.v.copy()
            self._v_prev[self.layout.w_idx(0): self.layout.w_idx(0) + NU] = u0_safe
        ok = status == "ok"
        self.stats["solves"] += 1
        self.stats[status.split(":")[0].split("+")[0]] += 1
        if not ok:
            logger.info("plan not ok: %s", status)
        solve_ms = (time.perf_counter() - t0) * 1e3
        return self._plan(res, u0_safe, ok, status, solve_ms, used)

    def prewarm(self) -> None:
        """Bring the next solve's code and data into the caches (the primary back-end's
        Backend.prewarm); changes no plan. A failure is logged, never raised."""
        try:
            self.backends[0].prewarm()
        except Exception:  # a pre-warm must never stop the loop
            logger.exception("pre-warm of %s failed", self.backend_name)

    def reset(self) -> None:
        """Forget the warm start (e.g. after the companion re-engages)."""
        self._v_prev = None
        self._escaping = False
        for be in self.backends:
            be.reset()

    # ----------------------------------------------------------------- helpers
    def _complete_primary(self) -> None:
        try:
            self.backends[0].complete()
        except Exception:  # a solve that needs the part loads it again, and says why
            logger.exception("loading the rest of %s failed", self.backend_name)

    def _load_fallbacks(self, names: list[str]) -> None:
        """Build, exercise and append the fallbacks, each capped to FALLBACK_SHARE of the
        deadline (runs in a thread; the list append is atomic)."""
        half = replace(self.cfg, deadline_ms=FALLBACK_SHARE * self.cfg.deadline_ms)
        for name in names:  # after the ones built at once: the fallback order may change
            try:
                be = BACKEND_CLASSES[name](half, self.problem)
                self._warm_up([be])
            except Exception:  # the primary plans on; a missing fallback shifts the plan
                logger.exception("fallback back-end %s not built", name)
                continue
            self.backends.append(be)

    def _escape_starts(self, be: Backend, guess: np.ndarray, p: np.ndarray,
                       best: BackendResult, t0: float, deadline_ms: float) -> BackendResult:
        """The plan cannot keep its clearance: solve again from the warm start moved up and
        down (ramped to escape_offset_m at the horizon's end) and from hover at the current
        state, and keep the plan with the smallest predicted violation, then the cheapest.

        The linearisation picks the side an obstacle is passed on from the guess. The warm
        start carries the side the last plans chose, on a ball's first predictions (0.19 m
        median error at the pass, 50 ms after release, for the mismatched campaign's
        throws); from a guess on one side the iteration keeps to it. The start from hover
        linearises about the state itself, so the newest prediction picks the side again;
        the moved starts try each side. The starts share ESCAPE_SHARE of the deadline
        with the first solve (a late plan counts as not ok): while plans keep failing their
        clearance, the first solve is given 1 / (1 + number of starts) of it (it then stops
        after fewer SQP iterations), and each start an equal part of what is left, if that
        part holds one SQP iteration of the first solve (it runs at least one). The first
        plan to fail (an obstacle just appeared) had the whole deadline, so its starts
        seldom fit.
        """
        lay = self.layout
        rows = np.array([lay.z_idx(k) + 2 for k in range(1, lay.n + 1)])  # height (NWU z)
        ramp = self.cfg.escape_offset_m * np.arange(1, lay.n + 1) / lay.n
        first_ms = (time.perf_counter() - t0) * 1e3
        iteration_ms = first_ms / max(1, best.sqp_iterations)
        for k, sign in enumerate(ESCAPE_SIGNS):
            if sign == 0.0:
                start = self._hover_guess(guess[:NX], guess[NX:NZ])
            else:
                start = guess.copy()
                start[rows] += sign * ramp
            # measured after the start is built, so the start's budget ends within the share
            left = ESCAPE_SHARE * deadline_ms - (time.perf_counter() - t0) * 1e3
            share = left / (len(ESCAPE_SIGNS) - k)
            if share < iteration_ms:
                break
            r = self._run(be, start, p, share, shift_duals=False)
            self.stats["escape_starts"] += 1
            if r.ok and (r.max_clearance_violation_m, r.cost) \
                    < (best.max_clearance_violation_m, best.cost):
                best = r
                self.stats["escape_taken"] += 1
        return best

    def _run(self, be: Backend, guess: np.ndarray, p: np.ndarray, left_ms: float, *,
             shift_duals: bool | None = None) -> BackendResult:
        shift = self._v_prev is not None if shift_duals is None else shift_duals
        try:
            return be.solve(guess, p, max(left_ms, 0.0), shift_duals=shift)
        except Exception as exc:  # numerical trouble must never escape solve()
            logger.exception("back-end %s raised", be.name)
            self.stats["exceptions"] += 1
            n = self.layout.n
            return BackendResult(v=guess.copy(), u_traj=np.zeros((n, NU)),
                                 x_traj=np.zeros((n + 1, NX)), ok=False,
                                 reason=f"exception:{type(exc).__name__}", iterations=0,
                                 cost=float("nan"), max_clearance_violation_m=float("nan"),
                                 max_rate_violation_rad=float("nan"))

    def _validate(self, x, u_prev, x_ref, obs_pos_m, clearance_m, active):
        cfg = self.cfg
        n1 = cfg.horizon_steps + 1
        x = _as_array(x, "x", (NX,))
        u_prev = _as_array(u_prev, "u_prev", (NU,))
        x_ref = _as_array(x_ref, "x_ref", (NX,))
        for name, a in (("x", x), ("u_prev", u_prev), ("x_ref", x_ref)):
            if not all_finite(a):
                raise ValueError(f"{name}: contains NaN or inf")
        obs = np.asarray(obs_pos_m, dtype=float)
        if obs.ndim != 3 or obs.shape[1:] != (n1, 3):
            raise ValueError(f"obs_pos_m: expected shape (slots, {n1}, 3), got {obs.shape}")
        k = obs.shape[0]
        if k > cfg.max_obstacles:
            raise ValueError(f"obs_pos_m: {k} obstacle slots, more than max_obstacles="
                             f"{cfg.max_obstacles}")
        clr = _as_array(clearance_m, "clearance_m", (k, n1))
        act_raw = np.asarray(active)
        if act_raw.shape != (k,):
            raise ValueError(f"active: expected shape ({k},), got {act_raw.shape}")
        if act_raw.dtype != bool and not np.all(np.isin(act_raw, (0, 1))):
            raise ValueError("active: must be booleans (or 0/1)")
        act = act_raw.astype(bool)
        if True in act.tolist():
            if not all_finite(obs[act]):
                raise ValueError("obs_pos_m: NaN or inf in an active slot")
            clr_act = clr[act, 1:]
            if not all_finite(clr_act):
                raise ValueError("clearance_m: NaN or inf in an active slot")
            if clr_act.min() < 0.0:
                raise ValueError("clearance_m: negative clearance in an active slot")
        return x, u_prev, x_ref, obs, clr, act

    def _sanitise(self, x: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clip a measured state the model cannot use and a u_prev outside the box."""
        cfg = self.cfg
        x = x.copy()
        lim = cfg.max_abs_angle_rad
        if abs(x[6]) > lim or abs(x[7]) > lim:
            self.stats["state_clipped"] += 1
            x[6:8] = np.clip(x[6:8], -lim, lim)
        speed = math.sqrt(float(x[3] * x[3] + x[4] * x[4] + x[5] * x[5]))
        if speed > cfg.max_speed_m_s:
            self.stats["state_clipped"] += 1
            x[3:6] *= cfg.max_speed_m_s / speed
        u_c = np.minimum(np.maximum(u_prev, self.limits.u_min), self.limits.u_max)
        if u_c.tolist() != u_prev.tolist():
            self.stats["u_prev_clipped"] += 1
        return x, u_c

    def _guess(self, x: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Previous solution shifted by one stage, or hover; z_0 = [x, u_prev]."""
        lay = self.layout
        blk = NZ + NW
        old = self._v_prev
        if old is None or not all_finite(old):
            return self._hover_guess(x, u_prev)
        v = np.empty_like(old)
        v[: lay.n_var - blk] = old[blk:]  # z_k <- z_{k+1}, w_k <- w_{k+1}
        iw, iz = lay.w_idx(lay.n - 1), lay.z_idx(lay.n)
        v[iw: iw + NW] = old[iw: iw + NW]  # last input and last state repeated
        v[iz: iz + NZ] = old[iz: iz + NZ]
        v[:NX] = x
        v[NX:NZ] = u_prev
        return v

    def _hover_guess(self, x: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """The state held over the horizon under the hover input."""
        lay = self.layout
        z = np.tile(np.concatenate([x, u_prev]), (lay.n + 1, 1))
        w = np.tile(np.concatenate([self.cfg.u_ref, [0.0]]), (lay.n, 1))
        return lay.stack(z, w)

    def _shifted(self, guess: np.ndarray, p: np.ndarray) -> BackendResult:
        """The shifted previous plan, projected onto box and rate limits from u_prev."""
        lay = self.layout
        z, w = lay.split(guess)
        u_prev = z[0, NX:]
        u = w[:, :NU].copy()
        prev = u_prev
        for k in range(lay.n):
            u[k] = self._guard(u[k], prev)
            prev = u[k]
        w = np.hstack([u, np.zeros((lay.n, 1))])
        zz = np.empty((lay.n + 1, NZ))
        zz[0] = z[0]
        for k in range(lay.n):
            zz[k + 1, :NX] = euler_np(zz[k, :NX], u[k], cfg=self.cfg, model=self._model)
            zz[k + 1, NX:] = u[k]
        v = lay.stack(zz, w)
        res = self.backends[0].result(v, p, True, "shifted", 0)
        if not np.isfinite(res.u_traj).all():
            hover = np.tile(self.cfg.u_ref, (lay.n, 1))
            res.u_traj[:] = hover
        return res

    def _guard(self, u: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Project an input into the box and the rate window of u_prev (never NaN)."""
        return self.limits.project(u, u_prev)

    def _plan(self, res: BackendResult, u0: np.ndarray, ok: bool, status: str,
              solve_ms: float, backend: str) -> Plan:
        arrays = []
        for a in (u0, res.u_traj, res.x_traj):
            b = np.array(a, dtype=float)
            b.setflags(write=False)
            arrays.append(b)
        return Plan(u0=arrays[0], u_traj=arrays[1], x_traj=arrays[2], ok=ok, status=status,
                    solve_ms=solve_ms, iterations=int(res.iterations), cost=float(res.cost),
                    max_clearance_violation_m=float(res.max_clearance_violation_m),
                    max_rate_violation_rad=float(res.max_rate_violation_rad),
                    backend=backend)

    def _warm_up(self, backends: list[Backend]) -> None:
        """First solves (hover, then an obstacle) on each back-end, from hover guesses."""
        cfg, lay = self.cfg, self.layout
        n1 = cfg.horizon_steps + 1
        x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        u = np.asarray(cfg.u_ref, dtype=float)
        obs = np.zeros((cfg.max_obstacles, n1, 3))
        obs[0] = [2.0, 0.0, 1.0]
        clr = np.full((cfg.max_obstacles, n1), 0.5)
        act = np.zeros(cfg.max_obstacles, dtype=bool)
        p_free = self.problem.pack(x, u, x, *self.problem.pack_obstacles(obs, clr, act))
        act[0] = True
        p_obs = self.problem.pack(x, u, x, *self.problem.pack_obstacles(obs, clr, act))
        guess = lay.stack(np.tile(np.concatenate([x, u]), (lay.n + 1, 1)),
                          np.tile(np.concatenate([u, [0.0]]), (lay.n, 1)))
        for be in backends:
            for p in (p_free, p_obs):
                try:
                    r = be.solve(guess.copy(), p, 1e3, shift_duals=False)
                except Exception:
                    logger.exception("warm-up solve of %s raised", be.name)
                    continue
                if not r.ok:
                    logger.warning("warm-up solve of %s: %s", be.name, r.reason)
            be.reset()
