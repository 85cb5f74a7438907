"""Command history, state observer and tracking-error margin of the control cycle."""

import numpy as np
import pytest

from companion.delay import (
    CommandHistory,
    DelayConfig,
    EstimatorConfig,
    MarginConfig,
    StateObserver,
    TrackingError,
)
from planner import PlannerConfig
from planner.model import ModelParams, rk4_np

PCFG = PlannerConfig()
HOVER = np.array(PCFG.u_ref)


def test_pending_lists_the_acting_input_then_the_ones_still_on_their_way():
    h = CommandHistory(keep_s=5.0)
    for k in range(6):
        h.record(0.05 * k, np.array([9.81, 0.01 * k, 0.0]))
    pend = h.pending(0.25, 0.1)  # inputs of t <= 0.15 act already; 0.2 and 0.25 are pending
    offsets = [round(o, 6) for o, _ in pend]
    assert offsets == [0.0, 0.05, 0.1]
    assert [round(u[1], 6) for _, u in pend] == [0.03, 0.04, 0.05]


def test_history_restarts_when_the_clock_goes_back():
    h = CommandHistory(keep_s=5.0)
    h.record(1.0, HOVER)
    h.record(0.5, HOVER + 1)
    assert len(h.pending(0.5, 0.0)) == 1


def test_observer_reduces_noise_and_follows_the_plant():
    rng = np.random.default_rng(3)
    obs = StateObserver(EstimatorConfig(), PCFG)
    h = CommandHistory(keep_s=5.0)
    x_true = np.zeros(8)
    u = np.array([9.81, 0.1, -0.05])
    err_meas, err_est = [], []
    for k in range(200):
        t = 0.05 * k
        noise = np.concatenate([rng.normal(0, 0.01, 3), rng.normal(0, 0.05, 3), np.zeros(2)])
        x_meas = x_true + noise
        x_est = obs.update(t, x_meas, h, 0.0, None)
        if k > 20:
            err_meas.append(np.linalg.norm(noise[3:6]))
            err_est.append(np.linalg.norm(x_est[3:6] - x_true[3:6]))
        h.record(t, u)
        x_true = rk4_np(x_true, u, 0.05, cfg=PCFG)
    assert np.sqrt(np.mean(np.square(err_est))) < 0.7 * np.sqrt(np.mean(np.square(err_meas)))


def test_observer_takes_a_jump_as_it_is():
    obs = StateObserver(EstimatorConfig(), PCFG)
    h = CommandHistory(keep_s=5.0)
    obs.update(0.0, np.zeros(8), h, 0.0, None)
    h.record(0.0, HOVER)
    jumped = np.zeros(8)
    jumped[0] = 2.0
    np.testing.assert_array_equal(obs.update(0.05, jumped, h, 0.0, None), jumped)
    assert obs.resets == 1


def test_tracking_margin_grows_with_model_error_and_is_capped():
    cfg = MarginConfig(k=2.0, max_m=0.15)
    te = TrackingError(cfg, PCFG)
    h = CommandHistory(keep_s=5.0)
    wrong = ModelParams(0.5, 0.5, 1.0, 1.0, (0.1, 0.1, 0.2))
    x = np.zeros(8)
    u = np.array([9.81, 0.2, 0.0])
    plant = PlannerConfig(tau_phi_s=0.2, k_phi=0.6)  # the vehicle is not the model
    for k in range(80):
        te.observe(0.05 * k, x, h, 0.0, wrong)
        h.record(0.05 * k, u if (k // 20) % 2 == 0 else -u * np.array([-1, 1, 1]))
        x = rk4_np(x, h.pending(0.05 * k, 0.0)[-1][1], 0.05, cfg=plant)
    prof = te.margin_profile_m(PCFG.horizon_steps + 1)
    assert te.rms_m > 0.01
    assert prof[0] == 0.0 and np.all(np.diff(prof) >= 0.0)
    assert prof[-1] == pytest.approx(min(0.15, 2.0 * te.rms_m))
    off = TrackingError(MarginConfig(tracking=False), PCFG)
    assert not off.margin_profile_m(5).any()


def test_the_floor_is_added_at_every_step_with_or_without_tracking():
    n1 = PCFG.horizon_steps + 1
    for tracking in (True, False):
        base = TrackingError(MarginConfig(tracking=tracking), PCFG).margin_profile_m(n1)
        floored = TrackingError(MarginConfig(tracking=tracking, floor_m=0.05),
                                PCFG).margin_profile_m(n1)
        assert np.allclose(floored - base, 0.05)


@pytest.mark.parametrize("cls,kwargs,field", [
    (DelayConfig, {"latency_ms": 900.0}, "delay.latency_ms"),
    (DelayConfig, {"initial_latency_ms": float("nan")}, "delay.initial_latency_ms"),
    (MarginConfig, {"lead_steps": 0}, "margins.lead_steps"),
    (MarginConfig, {"k": -1.0}, "margins.k"),
    (MarginConfig, {"floor_m": 0.9}, "margins.floor_m"),
    (EstimatorConfig, {"velocity_gain": 0.0}, "estimator.velocity_gain"),
    (EstimatorConfig, {"reset_m": float("inf")}, "estimator.reset_m"),
])
def test_bad_values_name_the_key(cls, kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        cls(**kwargs)
