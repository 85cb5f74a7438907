"""One obstacle track: two filterpy Kalman filters, gating, class selection, prediction.

Filters (state [x, y, z, vx, vy, vz], NWU, z up), both updated with every accepted sample:

* constant velocity (CV), the reference of the static and linear hypotheses;
* projectile: exact linear-drag transition with gravity as control input and the floor
  bounce applied in its prediction, the reference of the projectile hypothesis (a CV
  filter lags gravity and biases e_traj toward "linear").

Classification (eq. 12) back-propagates each hypothesis from the current filtered state to
the real timestamps of the last M filtered states of its filter (no resampling) and sums
the position and velocity errors. The window restarts at motion onset (a sample neither
filter explains), so a throw is judged on post-release samples only.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from filterpy.kalman import KalmanFilter

from perception.classes import (
    ProjectileModel,
    cv_transition,
    drag_transition,
    horizon_covariance_terms,
    linear_states,
    projectile_states,
    white_noise_q,
)
from perception.config import TrackerConfig
from perception.records import MotionClass, ObstaclePrediction

logger = logging.getLogger(__name__)

_ORDER = (MotionClass.STATIC, MotionClass.LINEAR, MotionClass.PROJECTILE)


class ModelCache:
    """Per-configuration constants shared by all tracks (horizon terms, r_s profile)."""

    def __init__(self, cfg: TrackerConfig) -> None:
        n = cfg.horizon_steps
        self.cfg = cfg
        self.R = np.eye(3) * cfg.meas_noise_m**2
        self.drag = np.asarray(cfg.drag_per_s, dtype=float)
        self.var_cv = cfg.cv_accel_noise_m_s2**2
        self.var_bal = cfg.projectile_accel_noise_m_s2**2
        self.tau_h = np.arange(n + 1) * cfg.ts_s
        self.r_s = cfg.safety_radius_max_m * np.arange(n + 1) / n
        f_cv = cv_transition(cfg.ts_s)
        phi, q = horizon_covariance_terms(f_cv, white_noise_q(cfg.ts_s, self.var_cv), n)
        self.phi_cv_pos, self.q_cv_pos = phi[:, :3, :].copy(), q[:, :3, :3].copy()
        f_b, _ = drag_transition(cfg.ts_s, self.drag, cfg.gravity_m_s2)
        phi, q = horizon_covariance_terms(f_b, white_noise_q(cfg.ts_s, self.var_bal), n)
        self.phi_b_pos, self.q_b_pos = phi[:, :3, :].copy(), q[:, :3, :3].copy()
        self.u_gravity = np.array([0.0, 0.0, -cfg.gravity_m_s2])


def _new_filter(pos: np.ndarray, cache: ModelCache, vel_std: float) -> KalmanFilter:
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.x = np.zeros(6)
    kf.x[:3] = pos
    kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
    kf.R = cache.R.copy()
    kf.P = np.diag([cache.cfg.meas_noise_m**2] * 3 + [vel_std**2] * 3)
    return kf


class Track:
    """State of one obstacle id; ``update`` with one sample, ``predict`` at a time."""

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
        self._j_bounce = np.diag([1.0, 1.0, -1.0, cfg.restitution_tangential,
                                  cfg.restitution_tangential, -cfg.restitution])
        self.kf_cv = _new_filter(pos_m, cache, cfg.init_vel_std_m_s)
        self.kf_bal = _new_filter(pos_m, cache, cfg.init_vel_std_m_s)
        m1 = cfg.window_m + 1
        self._t_hist = np.zeros(m1)
        self._z_hist = np.zeros((m1, 3))
        self._vc_hist = np.zeros((m1, 3))
        self._vb_hist = np.zeros((m1, 3))
        self._wv_hist = np.ones(m1)
        self._n = 0
        # scratch buffers (no per-call allocation of matrices)
        self._f_cv = np.eye(6)
        self._q = np.zeros((6, 6))
        self._f_b = np.eye(6)
        self._b_b = np.zeros((6, 3))
        self._save = [np.zeros(6), np.zeros((6, 6)), np.zeros(6), np.zeros((6, 6))]
        self.t_last_s = t_s
        self.motion_class = MotionClass.STATIC
        self.class_errors: dict[str, float] = {}
        self.radius_latched_m: float | None = None
        self.gated_run = 0
        self._gated_t: list[float] = []
        self._gated_z: list[np.ndarray] = []
        self.samples = 1
        self.class_changes = 0
        self._push(t_s, pos_m, 1.0)

    # ------------------------------------------------------------------ filtering

    def _predict_cv(self, dt: float) -> None:
        f = cv_transition(dt, self._f_cv)
        self.kf_cv.predict(F=f, Q=white_noise_q(dt, self.cache.var_cv, self._q))

    def _predict_bal(self, dt: float, x_prev: np.ndarray) -> None:
        c = self.cache
        f, bm = drag_transition(dt, c.drag, c.cfg.gravity_m_s2, self._f_b, self._b_b)
        kf = self.kf_bal
        kf.predict(u=c.u_gravity, B=bm, F=f, Q=white_noise_q(dt, c.var_bal, self._q))
        plane = self.model.plane_z_m
        if kf.x[2] < plane or x_prev[2] < plane:
            states, t_bounce = projectile_states(x_prev, np.array([dt]), self.model)
            kf.x = states[0]
            if t_bounce is not None:
                j = self._j_bounce
                kf.P = j @ kf.P @ j.T
                kf.P[5, 5] += (c.cfg.restitution_std * x_prev[5]) ** 2

    def _save_state(self) -> None:
        s = self._save
        np.copyto(s[0], self.kf_cv.x)
        np.copyto(s[1], self.kf_cv.P)
        np.copyto(s[2], self.kf_bal.x)
        np.copyto(s[3], self.kf_bal.P)

    def _restore(self, cv: bool, bal: bool) -> None:
        s = self._save
        if cv:
            self.kf_cv.x = s[0].copy()
            self.kf_cv.P = s[1].copy()
        if bal:
            self.kf_bal.x = s[2].copy()
            self.kf_bal.P = s[3].copy()

    def _innovation(self, kf: KalmanFilter, z: np.ndarray, dt: float) -> tuple[bool, float]:
        """(outside the gate, squared Mahalanobis distance) of z against kf's prior."""
        cfg = self.cache.cfg
        y = z - kf.x[:3]
        s = kf.P[:3, :3] + self.cache.R
        allow = min(cfg.gate_speed_m_s * dt, cfg.gate_max_m) + cfg.gate_sigma * math.sqrt(
            max(s[0, 0], s[1, 1], s[2, 2]))
        dist = math.sqrt(float(y @ y))
        return dist > allow, float(y @ np.linalg.solve(s, y))

    def update(self, t_s: float, z: np.ndarray) -> tuple[bool, str | None, str | None]:
        """Fuse one sample (t_s > t_last_s). Returns (accepted, reason, event)."""
        cfg = self.cache.cfg
        dt = t_s - self.t_last_s
        self._save_state()
        x_prev_b = self._save[2]
        self._predict_cv(dt)
        self._predict_bal(dt, x_prev_b)
        out_c, d2_c = self._innovation(self.kf_cv, z, dt)
        out_b, d2_b = self._innovation(self.kf_bal, z, dt)
        if out_c and out_b:
            self._restore(True, True)
            self.gated_run += 1
            self._gated_t.append(t_s)
            self._gated_z.append(z.copy())
            if self.gated_run >= cfg.reinit_after:
                self._reinit(t_s, z)
                return True, None, "reinitialised"
            logger.debug("track %d: gated sample at %.3f s", self.obstacle_id, t_s)
            return False, "gated", None
        self.gated_run = 0
        self._gated_t.clear()
        self._gated_z.clear()
        man_c = d2_c > cfg.maneuver_d2
        man_b = d2_b > cfg.maneuver_d2
        if man_c or man_b:
            self._restore(man_c, man_b)
            vinf = cfg.onset_vel_std_m_s**2
            if man_c:
                self.kf_cv.P[3:, 3:] += np.eye(3) * vinf
                self._predict_cv(dt)
            if man_b:
                self.kf_bal.P[3:, 3:] += np.eye(3) * vinf
                self._predict_bal(dt, self._save[2])
        self.kf_cv.update(z)
        self.kf_bal.update(z)
        self.t_last_s = t_s
        self.samples += 1
        event = None
        wv = 1.0
        if man_c and (man_b or self.motion_class is not MotionClass.PROJECTILE):
            # motion onset: the window restarts here; this sample's velocity straddles the
            # onset, so only its position counts in e_traj
            self._n = 0
            event = "motion_onset"
            wv = 0.0
        self._push(t_s, z, wv)
        if self.motion_class is MotionClass.STATIC:
            # an object at rest is not in free flight: the projectile filter restarts from
            # the constant-velocity one, so a release starts from an unbiased state
            self.kf_bal.x = self.kf_cv.x.copy()
            self.kf_bal.P = self.kf_cv.P.copy()
        return True, None, event

    def _reinit(self, t_s: float, z: np.ndarray) -> None:
        cfg = self.cache.cfg
        vel = np.zeros(3)
        if len(self._gated_t) >= 2 and self._gated_t[-1] > self._gated_t[-2]:
            vel = (self._gated_z[-1] - self._gated_z[-2]) / (self._gated_t[-1] - self._gated_t[-2])
            speed = float(np.linalg.norm(vel))
            if speed > cfg.gate_speed_m_s:
                vel *= cfg.gate_speed_m_s / speed
        for kf in (self.kf_cv, self.kf_bal):
            kf.x = np.concatenate([z, vel])
            kf.P = np.diag([cfg.meas_noise_m**2] * 3 + [cfg.onset_vel_std_m_s**2] * 3)
        logger.info("track %d: re-initialised after %d gated samples", self.obstacle_id,
                    self.gated_run)
        self.gated_run = 0
        self._gated_t.clear()
        self._gated_z.clear()
        self.t_last_s = t_s
        self.samples += 1
        self._n = 0
        self._push(t_s, z, 0.0)

    # ------------------------------------------------------------------ classification

    def _push(self, t_s: float, z: np.ndarray, wv: float) -> None:
        m1 = self._t_hist.shape[0]
        if self._n == m1:
            for a in (self._t_hist, self._z_hist, self._vc_hist, self._vb_hist, self._wv_hist):
                a[:-1] = a[1:]
            self._n -= 1
        k = self._n
        self._t_hist[k] = t_s
        self._z_hist[k] = z
        self._vc_hist[k] = self.kf_cv.x[3:]
        self._vb_hist[k] = self.kf_bal.x[3:]
        self._wv_hist[k] = wv
        self._n += 1
        self._classify()

    def window_errors(self) -> dict[str, float]:
        """e_traj (eq. 12) of each class over the current window (empty if < 2 samples).

        Each hypothesis is back-propagated from the current state of its filter to the real
        times of the past samples; the position term compares with the measured positions
        (common to all classes), the velocity term with that filter's past velocities.
        """
        n = self._n
        if n < 2:
            return {}
        taus = self._t_hist[n - 2::-1] - self._t_hist[n - 1]
        z = self._z_hist[n - 2::-1]
        w = self._wv_hist[n - 2::-1]
        xc = self.kf_cv.x
        vc = self._vc_hist[n - 2::-1]
        vb = self._vb_hist[n - 2::-1]

        def err(p: np.ndarray, v_pred: np.ndarray, v_hist: np.ndarray) -> float:
            dp = z - p
            dv = v_hist - v_pred
            return float(np.sqrt((dp * dp).sum(1)).sum()
                         + (w * np.sqrt((dv * dv).sum(1))).sum())

        e_s = err(xc[:3], 0.0, vc)
        e_l = err(xc[:3] + np.multiply.outer(taus, xc[3:]), xc[3:], vc)
        xp, _ = projectile_states(self.kf_bal.x, taus, self.model)
        e_p = err(xp[:, :3], xp[:, 3:], vb)
        return {"static": e_s, "linear": e_l, "projectile": e_p}

    def _classify(self) -> None:
        cfg = self.cache.cfg
        n = self._n
        prev = self.motion_class
        errs = self.window_errors()
        self.class_errors = errs
        if not errs:
            xc = self.kf_cv.x
            speed = math.sqrt(float(xc[3:] @ xc[3:]))
            new = prev
            if self.samples > 1 and speed > cfg.static_speed_m_s and prev is MotionClass.STATIC:
                new = MotionClass.LINEAR
        else:
            # linear contains static: static wins unless linear explains the window better
            # by more than the static speed per sample
            scores = (errs["static"] - (n - 1) * cfg.static_speed_m_s, errs["linear"],
                      errs["projectile"])
            best = min(range(3), key=lambda i: (scores[i], i))
            new = _ORDER[best]
            if new is not prev and cfg.switch_margin > 0.0:
                cur = scores[_ORDER.index(prev)]
                if scores[best] + cfg.switch_margin * (n - 1) >= cur:
                    new = prev
            if self.radius_latched_m is None:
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

    def predict(self, t_s: float) -> ObstaclePrediction:
        """Horizon prediction at t_s + j * Ts with the current class."""
        c = self.cache
        cfg = c.cfg
        dt_a = t_s - self.t_last_s
        cls = self.motion_class
        if cls is MotionClass.PROJECTILE:
            kf = self.kf_bal
            x_a = projectile_states(kf.x, np.array([dt_a]), self.model)[0][0]
            pos_states, t_b = projectile_states(x_a, c.tau_h, self.model)
            pos = pos_states[:, :3]
            vel = x_a[3:].copy()
            p_a = kf.P
            if dt_a > 0.0:
                f, _ = drag_transition(dt_a, c.drag, cfg.gravity_m_s2, self._f_b, self._b_b)
                p_a = f @ p_a @ f.T + white_noise_q(dt_a, c.var_bal, self._q)
            cov = c.phi_b_pos @ p_a @ c.phi_b_pos.transpose(0, 2, 1) + c.q_b_pos
            if t_b is not None:
                after = c.tau_h >= t_b
                cov[after, 0:2, 2] *= -1.0
                cov[after, 2, 0:2] *= -1.0
                k = int(np.argmax(after))
                vz_in = abs(pos_states[k, 5]) / max(cfg.restitution, 1e-3)
                cov[after, 2, 2] += (cfg.restitution_std * vz_in * (c.tau_h[after] - t_b)) ** 2
        elif cls is MotionClass.LINEAR:
            kf = self.kf_cv
            x_a = linear_states(kf.x, np.array([dt_a]))[0]
            pos = x_a[:3] + np.multiply.outer(c.tau_h, x_a[3:])
            vel = x_a[3:].copy()
            p_a = kf.P
            if dt_a > 0.0:
                f = cv_transition(dt_a, self._f_cv)
                p_a = f @ p_a @ f.T + white_noise_q(dt_a, c.var_cv, self._q)
            cov = c.phi_cv_pos @ p_a @ c.phi_cv_pos.transpose(0, 2, 1) + c.q_cv_pos
        else:
            kf = self.kf_cv
            pos = np.repeat(kf.x[None, :3], c.tau_h.shape[0], axis=0)
            vel = np.zeros(3)
            cov = np.repeat(kf.P[None, :3, :3], c.tau_h.shape[0], axis=0)
        radius = self.radius_m()
        clearance = radius + c.r_s
        if cfg.cov_inflation_k_sigma > 0.0:
            sig = np.sqrt(np.maximum(np.linalg.eigvalsh(cov)[:, -1], 0.0))
            clearance = clearance + cfg.cov_inflation_k_sigma * sig
        return ObstaclePrediction(
            obstacle_id=self.obstacle_id, t_s=t_s, motion_class=cls,
            pos_m=np.ascontiguousarray(pos), vel_m_s=vel, radius_m=radius,
            clearance_m=clearance, pos_cov_m2=cov, class_errors=self.class_errors,
        )
