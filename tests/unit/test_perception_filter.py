"""The per-axis filters against filterpy's 12-state KalmanFilter on the stacked matrices."""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter

from perception.axiskf import AxisFilters
from perception.classes import (
    cv_transition,
    drag_transition,
    horizon_covariance_terms,
    white_noise_q,
)
from perception.config import TrackerConfig
from perception.kfmath import ModelCache, horizon_pos_cov

CFG = TrackerConfig(drag_per_s=(0.1, 0.2, 0.3))


def _stacked(dt: float, cache: ModelCache) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    f, b, q = np.zeros((12, 12)), np.zeros((12, 3)), np.zeros((12, 12))
    f[:6, :6] = cv_transition(dt)
    f[6:, 6:], b[6:] = drag_transition(dt, cache.drag, CFG.gravity_m_s2)
    q[:6, :6] = white_noise_q(dt, cache.var_cv)
    q[6:, 6:] = white_noise_q(dt, cache.var_bal)
    return f, b, q


def _as_stacked(af: AxisFilters) -> tuple[np.ndarray, np.ndarray]:
    x = np.array(af.state(0) + af.state(1))
    p = np.zeros((12, 12))
    p[:6, :6], p[6:, 6:] = af.cov_array(0), af.cov_array(1)
    return x, p


def test_axis_filters_equal_filterpy_on_a_random_sequence():
    rng = np.random.default_rng(3)
    cache = ModelCache(CFG)
    kf = KalmanFilter(dim_x=12, dim_z=6)
    kf.H = np.zeros((6, 12))
    kf.H[:3, :3] = kf.H[3:, 6:9] = np.eye(3)
    kf.R = np.eye(6) * cache.meas_var_m2
    af = AxisFilters()
    af.set([0.0, 1.0, 2.0] * 2, [0.5, -0.2, 3.0] * 2, [1e-4] * 6, [0.0] * 6, [1.0] * 6)
    kf.x, kf.P = _as_stacked(af)
    u = np.array([0.0, 0.0, -CFG.gravity_m_s2])
    for k in range(60):
        dt = float(rng.uniform(0.005, 0.04))
        if k % 17 == 5:  # a manoeuvre re-opens one hypothesis's velocity
            af.inflate_velocity(k % 2, 64.0)
            kf.P[3 + 6 * (k % 2) + np.arange(3), 3 + 6 * (k % 2) + np.arange(3)] += 64.0
        f, b, q = _stacked(dt, cache)
        af.predict(*cache.step_coefs(dt))
        kf.predict(u=u, B=b, F=f, Q=q)
        z = rng.normal(size=3)
        af.update(tuple(z), cache.meas_var_m2)
        kf.update(np.concatenate((z, z)))
        x, p = _as_stacked(af)
        np.testing.assert_allclose(x, kf.x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(p, kf.P, rtol=1e-9, atol=1e-15)


def test_bounce_reflection_is_j_p_j():
    af = AxisFilters()
    af.set([0.0] * 6, [0.0] * 6, [1.0, 2.0, 3.0] * 2, [0.1, 0.2, 0.3] * 2, [4.0, 5.0, 6.0] * 2)
    before = af.cov_array(1)
    gains = ((1.0, 1.0, -1.0), (0.9, 0.9, -0.7))
    af.reflect(1, *gains)
    j = np.diag([*gains[0], *gains[1]])
    np.testing.assert_allclose(af.cov_array(1), j @ before @ j.T, rtol=1e-15)
    np.testing.assert_array_equal(af.cov_array(0), before)


def test_horizon_covariance_equals_the_matrix_propagation():
    cache = ModelCache(CFG)
    n = CFG.horizon_steps
    af = AxisFilters()
    af.set([0.0] * 6, [0.0] * 6, [0.01, 0.02, 0.03] * 2, [0.004, -0.002, 0.001] * 2,
           [0.5, 0.7, 0.9] * 2)
    for k, f, var, c, qd in (
            (0, cv_transition(CFG.ts_s), cache.var_cv, cache.c_cv, cache.qd_cv),
            (1, drag_transition(CFG.ts_s, cache.drag, CFG.gravity_m_s2)[0], cache.var_bal,
             cache.c_b, cache.qd_b)):
        phi, q = horizon_covariance_terms(f, white_noise_q(CFG.ts_s, var), n)
        p = af.cov_array(k)
        ref = phi[:, :3, :] @ p @ phi[:, :3, :].transpose(0, 2, 1) + q[:, :3, :3]
        got = horizon_pos_cov(c, qd, af.ppp[3 * k:3 * k + 3], af.ppv[3 * k:3 * k + 3],
                              af.pvv[3 * k:3 * k + 3])
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-15)
