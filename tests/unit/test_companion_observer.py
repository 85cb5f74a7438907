"""The state observer's noise meter and its noise-adaptive gains."""

import numpy as np
import pytest

from companion.delay import CommandHistory, EstimatorConfig, NoiseMeter, StateObserver, kalman_gain
from planner import PlannerConfig
from planner.model import rk4_np

PCFG = PlannerConfig()


def _stamps(rng: np.random.Generator, n: int) -> np.ndarray:
    """Irregular sample times, as LOCAL_POSITION_NED at ~30 Hz reaches 50 ms cycles."""
    return np.cumsum(rng.choice([0.033, 0.05, 0.067], size=n))


def _truth(t: np.ndarray) -> np.ndarray:
    """A manoeuvring vehicle: 0.5 m and 1.3 m/s of sinusoidal motion per axis."""
    w = np.array([2.6, 1.7, 3.1])
    pos = 0.5 * np.sin(np.outer(t, w))
    vel = 0.5 * w * np.cos(np.outer(t, w))
    return np.hstack([pos, vel])


@pytest.mark.parametrize("sigma_p,sigma_v", [(0.002, 0.01), (0.01, 0.05), (0.03, 0.15)])
def test_the_meter_measures_white_noise_on_a_manoeuvring_vehicle(sigma_p, sigma_v):
    rng = np.random.default_rng(7)
    t = _stamps(rng, 400)
    meas = _truth(t) + np.hstack([rng.normal(0, sigma_p, (t.size, 3)),
                                  rng.normal(0, sigma_v, (t.size, 3))])
    meter = NoiseMeter(window=200)
    assert meter.variances() is None
    for tk, pv in zip(t, meas, strict=True):
        meter.add(float(tk), pv)
    var_p, var_v = meter.variances()
    np.testing.assert_allclose(np.sqrt(var_v), sigma_v, rtol=0.25)
    np.testing.assert_allclose(np.sqrt(var_p), sigma_p, rtol=0.3)


def test_noise_correlated_in_time_measures_small():
    # an estimator's output: errors that wander slowly (0.3 s time constant), 3 cm / 0.15 m/s
    rng = np.random.default_rng(8)
    t = _stamps(rng, 400)
    err = np.zeros((t.size, 6))
    for k in range(1, t.size):
        a = np.exp(-(t[k] - t[k - 1]) / 0.3)
        err[k] = a * err[k - 1] + np.sqrt(1 - a * a) * rng.normal(0, [0.03] * 3 + [0.15] * 3)
    meter = NoiseMeter(window=200)
    for tk, pv in zip(t, _truth(t) + err, strict=True):
        meter.add(float(tk), pv)
    var_p, var_v = meter.variances()
    assert np.all(np.sqrt(var_p) < 0.6 * 0.03)
    assert np.all(np.sqrt(var_v) < 0.5 * 0.15)


def test_kalman_gain_is_the_scalar_steady_state_gain():
    for lam in (0.01, 0.3, 5.0):
        g = float(kalman_gain(lam))
        p_prior = g / (1.0 - g)  # P- / r at the fixed point P- = P- r / (P- + r) + q
        assert p_prior * (1.0 - g) + lam == pytest.approx(p_prior)


def _hold(cfg: EstimatorConfig, sigma_p: float, sigma_v: float, near: bool = False,
          steps: int = 200) -> tuple[StateObserver, float]:
    """A hover measured with white noise; the observer and its velocity error RMS."""
    rng = np.random.default_rng(3)
    obs = StateObserver(cfg, PCFG)
    h = CommandHistory(keep_s=5.0)
    x_true = np.zeros(8)
    u = np.array(PCFG.u_ref)
    err = []
    for k in range(steps):
        t = 0.05 * k
        noise = np.concatenate([rng.normal(0, sigma_p, 3), rng.normal(0, sigma_v, 3),
                                np.zeros(2)])
        x_est = obs.update(t, x_true + noise, h, 0.0, None, near=near)
        if k > steps // 2:
            err.append(np.linalg.norm(x_est[3:6] - x_true[3:6]))
        h.record(t, u)
        x_true = rk4_np(x_true, u, 0.05, cfg=PCFG)
    return obs, float(np.sqrt(np.mean(np.square(err))))


def test_noisier_measurements_lower_the_gains_within_their_bounds():
    cfg = EstimatorConfig()
    base = np.array([cfg.position_gain] * 3 + [cfg.velocity_gain] * 3)
    at_ref, _ = _hold(cfg, cfg.reference_pos_noise_m, cfg.reference_vel_noise_m_s)
    noisy, err_adaptive = _hold(cfg, 0.03, 0.15)
    very, _ = _hold(cfg, 1.0, 5.0)
    assert np.all(at_ref.gain[:6] > 0.75 * base)
    assert np.all(noisy.gain[:6] < 0.6 * base)
    assert np.all(noisy.gain[:6] >= cfg.min_gain_scale * base - 1e-12)
    np.testing.assert_allclose(very.gain[:6], cfg.min_gain_scale * base)
    assert noisy.noise_m is not None and noisy.noise_m[3:] == pytest.approx([0.15] * 3, rel=0.3)
    _, err_fixed = _hold(EstimatorConfig(adaptive=False), 0.03, 0.15)
    assert err_adaptive < 0.8 * err_fixed  # the lower gains pass less of the noise


def test_near_an_obstacle_the_configured_gains_apply():
    cfg = EstimatorConfig()
    obs, _ = _hold(cfg, 0.03, 0.15, near=True)
    np.testing.assert_allclose(obs.gain[:6], [cfg.position_gain] * 3 + [cfg.velocity_gain] * 3)


@pytest.mark.parametrize("kwargs,field", [
    ({"noise_window": 5}, "estimator.noise_window"),
    ({"min_gain_scale": 0.0}, "estimator.min_gain_scale"),
    ({"reference_vel_noise_m_s": float("nan")}, "estimator.reference_vel_noise_m_s"),
    ({"adaptive": "yes"}, "estimator.adaptive"),
])
def test_bad_adaptive_settings_name_the_key(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        EstimatorConfig(**kwargs)
