"""One obstacle track: Kalman filtering, gating, class selection, prediction.

Two hypothesis filters on [x, y, z, vx, vy, vz] (NWU, z up), both fed every accepted sample
(as six per-axis filters, ``perception.axiskf``):

* constant velocity (CV): the reference of the static and linear hypotheses;
* projectile: exact linear-drag transition with gravity as control input and the floor
  bounce in its prediction (a CV filter lags gravity and biases e_traj toward "linear").

Every update uses the real interval since the last accepted sample. A sample outside the
gate of both filters is refused ("gated"); ``reinit_after`` consecutive, mutually
consistent gated samples re-initialise the track. A sample with a squared Mahalanobis
distance above ``maneuver_d2`` re-opens that filter's velocity; when the CV filter cannot
explain it (and the projectile one cannot either, or the class is not projectile) it is a
motion onset: the classification window restarts there and the next sample re-opens the
velocity again (the onset sample saw only part of the motion).

Class selection (eq. 12) at every sample: each hypothesis is back-propagated from its
filter's current state to the real timestamps of the window's past samples (no
resampling); e_traj sums the distance to the measured positions (common to all classes)
and to that filter's past velocities. Static is preferred over linear unless linear is
better by more than an object at ``static_speed_m_s`` would be; leaving the current class
needs a margin of ``switch_margin`` per past sample (hysteresis); an onset from rest at a
throwing speed, confirmed by the next sample, is taken as projectile (release prior).
"""

from __future__ import annotations

import logging
import math
from collections import deque

import numpy as np

from perception.axiskf import AxisFilters
from perception.classes import (
    ProjectileModel,
    linear_states,
    projectile_one,
    projectile_positions,
    projectile_states,
    window_errors,
)
from perception.fresh import FreshFit, fit_fresh
from perception.kfmath import ModelCache, horizon_pos_cov
from perception.margins import uncertainty_margin_m
from perception.noise import TrackingNoise
from perception.records import MotionClass, ObstaclePrediction

logger = logging.getLogger(__name__)

_ORDER = (MotionClass.STATIC, MotionClass.LINEAR, MotionClass.PROJECTILE)
CV, PROJ = 0, 1  # hypothesis index in AxisFilters


class Track:
    """State of one obstacle id; ``update`` with one sample, ``predict`` at a time.

    Not thread-safe: the caller serialises ``update`` and ``predict`` (``Tracker``).
    """

    def __init__(self, obstacle_id: int, t_s: float, pos_m: np.ndarray,
                 cache: ModelCache) -> None:
        cfg = cache.cfg
        self.obstacle_id = obstacle_id
        self.cache = cache
        self.model = ProjectileModel(
            gravity_m_s2=cfg.gravity_m_s2, drag_per_s=cfg.drag_per_s,
            plane_z_m=cfg.bounce_plane_z_m(obstacle_id), restitution=cfg.restitution,
            restitution_tangential=cfg.restitution_tangential,
            rest_speed_m_s=cfg.rest_speed_m_s,
        )
        et = cfg.restitution_tangential
        self._bounce_gain = ((1.0, 1.0, -1.0), (et, et, -cfg.restitution))  # J on (p, v)
        # the noise its filters, gates and tests use: configured, or measured (perception.noise)
        self._noise = (TrackingNoise(cfg.meas_noise_m, unverified_m=cfg.unverified_noise_m)
                       if cfg.adaptive_noise else None)
        self.meas_noise_m = cfg.meas_noise_m if self._noise is None else self._noise.noise_m
        self.meas_var_m2 = self.meas_noise_m**2
        if self._noise is not None:
            self._noise.observe(t_s, pos_m)
        self.kf = AxisFilters()
        self._save = AxisFilters()
        self._set_state(pos_m.tolist(), [0.0, 0.0, 0.0], cfg.init_vel_std_m_s)
        # classification window: (t_s, z, v_cv, v_projectile, velocity weight), oldest first
        self._hist: deque[tuple] = deque(maxlen=cfg.window_m + 1)
        self._span = 0.0  # sum over the window's past samples of |tau_j| + w_j
        self.t_last_s = t_s
        self.motion_class = MotionClass.STATIC
        self.class_errors: dict[str, float] = {}
        self.radius_latched_m: float | None = None
        self._onset_from_rest = False
        self._window_from_onset = False
        self._since_onset = 1 << 30
        self._moving_start = False  # started from the least-squares fit of its first samples
        # raw samples of a fresh track (see perception.fresh); None once it is not fresh
        self._fresh: list[tuple[float, tuple[float, float, float]]] | None = [
            (t_s, tuple(pos_m.tolist()))]
        self._prior: MotionClass | None = None  # class decided by a prior at this sample
        self._fit_noise_m = 0.0  # the last fresh fit's residual scatter (0: none yet)
        self.gated_run = 0
        self._gated_t: list[float] = []
        self._gated_z: list[np.ndarray] = []
        self.samples = 1
        self.class_changes = 0
        self._push(t_s, tuple(pos_m.tolist()), 1.0)

    # ------------------------------------------------------------------ filter views

    @property
    def x_cv(self) -> np.ndarray:
        """Constant-velocity filter state [p, v] (a copy)."""
        return self.kf.state_array(CV)

    @property
    def x_proj(self) -> np.ndarray:
        """Projectile filter state [p, v] (a copy)."""
        return self.kf.state_array(PROJ)

    @property
    def p_cv(self) -> np.ndarray:
        return self.kf.cov_array(CV)

    @property
    def p_proj(self) -> np.ndarray:
        return self.kf.cov_array(PROJ)

    def _set_state(self, pos: list[float], vel: list[float], vel_std: float) -> None:
        r = self.meas_var_m2
        self.kf.set(pos * 2, vel * 2, [r] * 6, [0.0] * 6, [vel_std**2] * 6)

    # ------------------------------------------------------------------ filtering

    def _predict(self, dt: float, prev: AxisFilters) -> None:
        """Both hypotheses over dt from ``prev`` (the state before the step)."""
        kf = self.kf
        kf.predict(*self.cache.step_coefs(dt))
        plane = self.model.plane_z_m
        if kf.p[5] < plane or prev.p[5] < plane:
            states, t_bounce = projectile_states(prev.state_array(PROJ), np.array([dt]),
                                                 self.model)
            kf.p[3:6] = states[0, :3].tolist()
            kf.v[3:6] = states[0, 3:].tolist()
            if t_bounce is not None:
                kf.reflect(PROJ, *self._bounce_gain)
                kf.pvv[5] += (self.cache.cfg.restitution_std * prev.v[5]) ** 2

    def _innovations(self, z: tuple[float, float, float], dt: float
                     ) -> tuple[bool, float, bool, float]:
        """Gate test and squared Mahalanobis distance of z against both priors.

        Returns (outside_cv, d2_cv, outside_projectile, d2_projectile).
        """
        cfg = self.cache.cfg
        kf = self.kf
        r = self.meas_var_m2
        allow0 = min(cfg.gate_speed_m_s * dt, cfg.gate_max_m)
        out = []
        for k in (CV, PROJ):
            i = 3 * k
            y0, y1, y2 = z[0] - kf.p[i], z[1] - kf.p[i + 1], z[2] - kf.p[i + 2]
            s0, s1, s2 = kf.ppp[i] + r, kf.ppp[i + 1] + r, kf.ppp[i + 2] + r
            allow = allow0 + cfg.gate_sigma * math.sqrt(max(s0, s1, s2))
            out.append(math.sqrt(y0 * y0 + y1 * y1 + y2 * y2) > allow)
            out.append(y0 * y0 / s0 + y1 * y1 / s1 + y2 * y2 / s2)
        return out[0], out[1], out[2], out[3]

    def update(self, t_s: float, z: np.ndarray) -> tuple[bool, str | None, str | None]:
        """Fuse one sample (t_s > t_last_s). Returns (accepted, reason, event)."""
        out = self._fuse(t_s, z)
        if out[0] and self._noise is not None and self._noise.observe(t_s, z):
            self.meas_noise_m = self._noise.noise_m  # from the next sample on
            self.meas_var_m2 = self.meas_noise_m**2
        return out

    def _fuse(self, t_s: float, z: np.ndarray) -> tuple[bool, str | None, str | None]:
        cfg = self.cache.cfg
        kf = self.kf
        dt = t_s - self.t_last_s
        zt = tuple(z.tolist())
        save = self._save
        save.copy_from(kf)
        self._predict(dt, save)
        out_c, d2_c, out_b, d2_b = self._innovations(zt, dt)
        if out_c and out_b:
            kf.copy_from(save)
            if self._gated_t:
                # a persistent jump is a run of gated samples consistent with each other
                dtg = t_s - self._gated_t[-1]
                step = float(np.linalg.norm(z - self._gated_z[-1]))
                if step > cfg.gate_speed_m_s * dtg + cfg.gate_sigma * self.meas_noise_m * 1.5:
                    self.gated_run = 0
                    self._gated_t.clear()
                    self._gated_z.clear()
            self.gated_run += 1
            self._gated_t.append(t_s)
            self._gated_z.append(z.copy())
            if self.gated_run >= cfg.reinit_after:
                self._reinit(t_s, z)
                return True, None, "reinitialised"
            logger.debug("track %d: gated sample at %.3f s", self.obstacle_id, t_s)
            return False, "gated", None
        if self.gated_run:
            self.gated_run = 0
            self._gated_t.clear()
            self._gated_z.clear()
        if self._fresh is not None:
            self._fresh.append((t_s, zt))
            started = self._fresh_start(t_s)
            if len(self._fresh) >= cfg.fresh_samples:
                self._fresh = None
            if started:
                # first seen moving: the fit of its samples replaces the filter update
                self.t_last_s = t_s
                self.samples += 1
                self._push(t_s, z, 1.0)
                return True, None, "moving_start"
        man_c = d2_c > cfg.maneuver_d2
        man_b = d2_b > cfg.maneuver_d2
        # right after an onset the filters are still catching up (the onset sample saw only
        # part of the motion): a lower threshold re-opens the velocity, without restarting
        # the window
        follow = self._since_onset < cfg.onset_follow_samples
        self._since_onset += 1
        infl_c = man_c or (follow and d2_c > cfg.onset_follow_d2)
        infl_b = man_b or (follow and d2_b > cfg.onset_follow_d2)
        if infl_c or infl_b:
            # manoeuvre: that filter forgets its velocity before this step
            kf.copy_from(save)
            vinf = cfg.onset_vel_std_m_s**2
            if infl_c:
                kf.inflate_velocity(CV, vinf)
            if infl_b:
                kf.inflate_velocity(PROJ, vinf)
            self._predict(dt, save)
        kf.update(zt, self.meas_var_m2)
        self.t_last_s = t_s
        self.samples += 1
        event = None
        wv = 1.0
        if man_c and (man_b or self.motion_class is not MotionClass.PROJECTILE):
            # motion onset: the window restarts here; this sample's velocity straddles the
            # onset, so only its position counts in e_traj
            self._onset_from_rest = (self.motion_class is MotionClass.STATIC and (
                self.samples > cfg.window_m + 1)) or self._onset_from_rest
            self._hist.clear()
            self._fresh = None
            self._since_onset = 0
            self._window_from_onset = True
            event = "motion_onset"
            wv = 0.0
        elif len(self._hist) >= 2:
            self._onset_from_rest = False
        self._push(t_s, zt, wv)
        if self.motion_class is MotionClass.STATIC:
            # an object at rest is not in free flight: the projectile filter restarts from
            # the constant-velocity one, so a release starts from an unbiased state
            kf.hypothesis_to(CV, PROJ)
        return True, None, event

    def _reinit(self, t_s: float, z: np.ndarray) -> None:
        cfg = self.cache.cfg
        vel = np.zeros(3)
        if len(self._gated_t) >= 2 and self._gated_t[-1] > self._gated_t[0]:
            # mean velocity over the run of gated samples
            vel = (self._gated_z[-1] - self._gated_z[0]) / (self._gated_t[-1] - self._gated_t[0])
            speed = float(np.linalg.norm(vel))
            if speed > cfg.gate_speed_m_s:
                vel *= cfg.gate_speed_m_s / speed
        # a run that moves fast (a throw seen through a dropout) restarts like an onset
        moving = float(np.linalg.norm(vel)) > cfg.release_speed_m_s
        self._set_state(z.tolist(), vel.tolist(),
                        cfg.onset_vel_std_m_s if moving else cfg.init_vel_std_m_s)
        self._onset_from_rest = moving and self.motion_class is MotionClass.STATIC and (
            self.samples > cfg.window_m + 1)
        self._window_from_onset = moving
        self._since_onset = 0 if moving else 1 << 30
        self._fresh = None
        logger.info("track %d: re-initialised after %d gated samples", self.obstacle_id,
                    self.gated_run)
        self.gated_run = 0
        self._gated_t.clear()
        self._gated_z.clear()
        self.t_last_s = t_s
        self.samples += 1
        self._hist.clear()
        self._push(t_s, tuple(z.tolist()), 0.0)

    def _fresh_start(self, t_s: float) -> bool:
        """Fit of a fresh track (see ``perception.fresh``); True when it restarts the filters.

        Sets the class prior: a throw in flight when the fitted speed is above the release
        speed by ``inflight_speed_sigma`` standard deviations, else linear (once).
        """
        cfg = self.cache.cfg
        fresh = self._fresh
        fit = fit_fresh([r[0] for r in fresh], [r[1] for r in fresh], self.meas_noise_m,
                        cfg.gravity_m_s2)
        if fit is None:
            return False
        # the motion's significance with the noise these samples show while the track has
        # not measured its own (between the floor and the unverified noise it assumes)
        self._fit_noise_m = fit.resid_noise_m
        scale = self.observed_noise_m() / self.meas_noise_m
        if fit.speed_d2() <= cfg.maneuver_d2 * scale * scale:
            return False
        # in flight: fast, and not known to be under the bounce plane (a ball sampled as it
        # reaches the floor sits on the plane within its noise)
        pos_std_m = math.sqrt(fit.var_pos_m2) * scale
        throw = (fit.speed_m_s - cfg.inflight_speed_sigma * fit.speed_std_m_s * scale
                 > cfg.release_speed_m_s and fit.pos_proj[2]
                 > self.model.plane_z_m - cfg.inflight_speed_sigma * pos_std_m)
        if throw and self.motion_class is not MotionClass.PROJECTILE:
            self._prior = MotionClass.PROJECTILE
        if self._moving_start:
            return False
        if self._prior is None and self.motion_class is MotionClass.STATIC:
            self._prior = MotionClass.LINEAR
        self._start_from_fit(fit, t_s)
        return True

    def _start_from_fit(self, fit: FreshFit, t_s: float) -> None:
        """Both filters and the window's past velocities from the fresh-track fit."""
        self.kf.set([*fit.pos_cv, *fit.pos_proj], [*fit.vel_cv, *fit.vel_proj],
                    [fit.var_pos_m2] * 6, [fit.cov_pv] * 6, [fit.var_vel_m2_s2] * 6)
        past = list(self._hist)
        self._hist.clear()
        vel_cv = list(fit.vel_cv)
        for t, zz, _, _, _ in past:
            self._hist.append((t, zz, vel_cv, list(fit.projectile_velocity_at(t - t_s)), 0.0))
        self._moving_start = True
        logger.debug("track %d: first seen moving at %.2f m/s", self.obstacle_id,
                     fit.speed_m_s)

    # ------------------------------------------------------------------ classification

    def _push(self, t_s: float, z: tuple[float, float, float], wv: float) -> None:
        v = self.kf.v
        self._hist.append((t_s, z, v[0:3], v[3:6], wv))
        self._classify()

    def window_errors(self) -> dict[str, float]:
        """e_traj (eq. 12) of each class over the current window (empty if < 2 samples);
        ``perception.classes.window_errors``."""
        errs, self._span = window_errors(self._hist, self.kf.state(CV), self.kf.state(PROJ),
                                         self.model)
        return errs

    def _classify(self) -> None:
        cfg = self.cache.cfg
        h = self._hist
        prev = self.motion_class
        errs = self.window_errors()
        self.class_errors = errs
        vx, vy, vz = self._hist[-1][2]
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        if not errs:
            # a single sample since (re)start or onset: nothing to compare yet
            new = prev
            if (self._window_from_onset and speed > cfg.static_speed_m_s
                    and prev is MotionClass.STATIC):
                new = MotionClass.LINEAR
        else:
            span = self._span  # sum over past samples of |tau_j| + w_j
            # linear contains static: static wins unless linear explains the window better
            # than an object moving at static_speed_m_s would, beyond the noise (2 sigma
            # per past position)
            allowance = (cfg.static_speed_m_s * span
                         + 2.0 * self.meas_noise_m * (len(h) - 1))
            scores = (errs["static"] - allowance, errs["linear"], errs["projectile"])
            best = 0
            if scores[1] < scores[best]:
                best = 1
            # a fresh track not yet started from its fit becomes projectile only by the
            # in-flight prior: its velocities are still the start-from-rest transient
            if scores[2] < scores[best] and (self._fresh is None or self._moving_start):
                best = 2
            new = _ORDER[best]
            if new is not prev and cfg.switch_margin > 0.0:
                # hysteresis: leave the current class only for a clearly better one
                cur = scores[_ORDER.index(prev)]
                if scores[best] + cfg.switch_margin * (len(h) - 1) >= cur:
                    new = prev
            if (len(h) == 2 and self._onset_from_rest and speed > cfg.release_speed_m_s
                    and self.kf.p[2] > self.model.plane_z_m):
                # prior of a release: an onset from rest that the next sample confirms
                # (no new onset) at a throwing speed is taken as a throw; the window
                # (with the hysteresis) decides from there
                new = MotionClass.PROJECTILE
            if self._prior is not None:
                new = self._prior
                self._prior = None
            if self.radius_latched_m is None and len(h) == h.maxlen:
                # latched at the first full-window classification: never flips mid-flight
                self.radius_latched_m = cfg.radius_by_class.get(new.value,
                                                               cfg.default_radius_m)
        if new is not prev:
            self.class_changes += 1
            logger.debug("track %d: class %s -> %s", self.obstacle_id, prev.value, new.value)
        self.motion_class = new

    # ------------------------------------------------------------------ prediction

    def radius_m(self) -> float:
        cfg = self.cache.cfg
        r = cfg.radius_by_id.get(self.obstacle_id)
        if r is not None:
            return r
        if self.radius_latched_m is not None:
            return self.radius_latched_m
        return cfg.radius_by_class.get(self.motion_class.value, cfg.default_radius_m)

    def horizon_bound(self, t_s: float) -> tuple[np.ndarray, float]:
        """Centre and radius of a ball holding every sphere ``predict(t_s)`` would give: the
        position now; the path the class can cover by the horizon's end (|v| t, + g t^2 / 2
        in flight: drag and bounces only shorten it) plus the largest clearance."""
        c = self.cache
        cls = self.motion_class
        k = 3 * (PROJ if cls is MotionClass.PROJECTILE else CV)
        kf = self.kf
        centre = np.array(kf.p[k:k + 3])
        clearance = self.radius_m() + float(c.r_s[-1]) + c.cfg.cov_margin_max_m
        if cls is MotionClass.STATIC:
            return centre, clearance
        if t_s < self.t_last_s:  # a clock error: predict() handles it, bound nothing
            return centre, math.inf
        t_end = t_s - self.t_last_s + float(c.tau_h[-1])
        vx, vy, vz = kf.v[k:k + 3]
        path = math.sqrt(vx * vx + vy * vy + vz * vz) * t_end
        if cls is MotionClass.PROJECTILE:
            path += 0.5 * c.cfg.gravity_m_s2 * t_end * t_end
        return centre, path + clearance

    def observed_noise_m(self) -> float:
        """The tracking noise this track's samples show (never under the floor): its
        own, or while it has not measured it, its fresh fit's residual scatter clamped to
        the floor and the unverified noise it assumes (a fit of a handful of samples knows
        it only roughly). Scales the fresh fit's motion tests and the margin's k."""
        noise = self.meas_noise_m
        if self._noise is not None and not self._noise.verified and self._fit_noise_m > 0.0:
            noise = min(noise, max(self.cache.cfg.meas_noise_m, self._fit_noise_m))
        return noise

    def predict(self, t_s: float) -> ObstaclePrediction:
        """Horizon prediction at t_s + j * Ts with the current class."""
        c = self.cache
        cfg = c.cfg
        # never extrapolate backwards by more than the timeout (a caller clock error)
        dt_a = max(t_s - self.t_last_s, -cfg.track_timeout_s)
        cls = self.motion_class
        kf = self.kf
        if dt_a > 0.0:  # the covariances at t_s (the means follow each class's model)
            kf = AxisFilters()
            kf.copy_from(self.kf)
            kf.predict(*c.step_coefs(dt_a))
        if cls is MotionClass.PROJECTILE:
            x0 = self.kf.state_array(PROJ)
            x_a = projectile_one(x0, dt_a, self.model) if dt_a != 0.0 else x0
            pos, t_b, vz_in = projectile_positions(x_a, c.tau_h, self.model, c.coef_h)
            vel = x_a[3:].copy()
            cov = horizon_pos_cov(c.c_b, c.qd_b, kf.ppp[3:6], kf.ppv[3:6], kf.pvv[3:6])
            if t_b is not None:
                # after the bounce the restitution uncertainty grows the z variance (z is
                # mirrored, which leaves this axis-diagonal covariance unchanged)
                k = int(np.searchsorted(c.tau_h, t_b))
                cov[k:, 2, 2] += ((cfg.restitution_std * vz_in) * (c.tau_h[k:] - t_b)) ** 2
        elif cls is MotionClass.LINEAR:
            x_a = linear_states(self.kf.state_array(CV), [dt_a])[0]
            pos = linear_states(x_a, c.tau_h)[:, :3]
            vel = x_a[3:]
            cov = horizon_pos_cov(c.c_cv, c.qd_cv, kf.ppp[0:3], kf.ppv[0:3], kf.pvv[0:3])
        else:
            pos = np.repeat(np.array([self.kf.p[0:3]]), c.tau_h.shape[0], axis=0)
            vel = np.zeros(3)
            cov = np.zeros((c.tau_h.shape[0], 3, 3))
            cov.reshape(-1, 9)[:, ::4] = self.kf.ppp[0:3]
        radius = self.radius_m()
        k_sigma = c.k_sigma[cls]
        if c.k_noise_scaled[cls]:
            k_sigma *= self.observed_noise_m() / cfg.meas_noise_m
        if k_sigma <= 0.0:
            margin = c.zero_margin
        elif cls is MotionClass.STATIC:  # the same covariance at every step
            margin = np.repeat(uncertainty_margin_m(cov[:1], k_sigma, cfg.cov_margin_max_m),
                               cov.shape[0])
        else:
            margin = uncertainty_margin_m(cov, k_sigma, cfg.cov_margin_max_m)
        clearance = c.r_s + margin
        clearance += radius
        return ObstaclePrediction(
            obstacle_id=self.obstacle_id, t_s=t_s, motion_class=cls,
            pos_m=np.ascontiguousarray(pos), vel_m_s=vel, radius_m=radius,
            clearance_m=clearance, pos_cov_m2=cov, class_errors=self.class_errors,
            uncertainty_margin_m=margin, meas_noise_m=self.meas_noise_m,
        )
