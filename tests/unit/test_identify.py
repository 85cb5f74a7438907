"""planner.identify: delayed first-order attitude fit, thrust curve and drag on simulated data."""

import math

import numpy as np
import pytest

from planner.identify import (
    DELAY_BOUNDS_S,
    fit_attitude,
    fit_drag,
    fit_thrust,
    identify_model,
)
from planner.model import DRAG_BOUNDS_1_S, GAIN_BOUNDS, TAU_BOUNDS_S, ModelParams

G = 9.81


def stamps(duration_s, seed):
    """Irregular stamps like PX4 state arrivals (34 and 68 ms cycles)."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.choice([0.034, 0.068, 0.05], size=int(duration_s / 0.03)))
    return t[t < duration_s]


def excitation(t, seed, std=0.15, dither=0.02):
    rng = np.random.default_rng(seed + 100)
    cmd, level = np.zeros(t.size), 0.0
    for k in range(t.size):
        if rng.random() < 0.08:
            level = rng.normal(0.0, std)
        cmd[k] = level + dither * rng.normal()
    return cmd


def plant(t, cmd, *, delay_s, tau_s=0.2, gain=0.7, noise_rad=0.005, seed=0,
          second_order=None):
    """Fine-step plant driven by cmd held from each stamp, delayed; sampled at t with noise."""
    h = 0.0005
    tf = np.arange(0.0, t[-1] + h, h)
    i = np.searchsorted(t, tf - delay_s, side="right") - 1
    uf = np.where(i >= 0, cmd[np.clip(i, 0, None)], 0.0)
    y, yd = np.zeros(tf.size), 0.0
    for k in range(tf.size - 1):
        if second_order is None:
            y[k + 1] = y[k] + h * (gain * uf[k] - y[k]) / tau_s
        else:
            wn, zeta = second_order
            yd += h * (wn * wn * (gain * uf[k] - y[k]) - 2.0 * zeta * wn * yd)
            y[k + 1] = y[k] + h * yd
    rng = np.random.default_rng(seed + 7)
    return np.interp(t, tf, y) + noise_rad * rng.normal(size=t.size)


@pytest.mark.parametrize("delay_s", [0.0, 0.05, 0.1, 0.15])
def test_attitude_fit_recovers_delay_tau_and_gain(delay_s):
    t = stamps(20.0, seed=int(delay_s * 1000))
    cmd = excitation(t, seed=1)
    meas = plant(t, cmd, delay_s=delay_s, tau_s=0.25, gain=0.7, noise_rad=0.005)
    fit = fit_attitude(t, cmd, meas)
    assert fit.ok, fit.reason
    assert abs(fit.delay_s - delay_s) < 0.02
    assert fit.tau_s == pytest.approx(0.25, rel=0.15)
    assert fit.gain == pytest.approx(0.7, rel=0.08)
    assert fit.r2 > 0.9 and fit.rms_rad < 0.01
    assert fit.n_samples == t.size and fit.excitation_rad > 0.05


def test_attitude_fit_on_a_second_order_plant_gives_usable_delay_and_amplitude():
    t = stamps(20.0, seed=3)
    cmd = excitation(t, seed=3)
    meas = plant(t, cmd, delay_s=0.1, gain=0.7, second_order=(8.0, 0.6), noise_rad=0.005)
    fit = fit_attitude(t, cmd, meas)
    assert fit.ok, fit.reason
    # The first-order fit absorbs the second-order lag into delay plus tau.
    assert 0.1 <= fit.delay_s <= 0.25
    assert fit.gain == pytest.approx(0.7, rel=0.1)
    assert fit.r2 > 0.9


def test_attitude_fit_without_excitation_is_not_ok():
    t = stamps(20.0, seed=4)
    rng = np.random.default_rng(4)
    cmd = 1e-3 * rng.normal(size=t.size)
    meas = 1e-3 * rng.normal(size=t.size)
    fit = fit_attitude(t, cmd, meas)
    assert not fit.ok and "excitation" in fit.reason


@pytest.mark.parametrize("case", ["short", "nan", "gap", "backwards"])
def test_attitude_fit_rejects_unusable_data(case):
    t = stamps(20.0, seed=5)
    cmd = excitation(t, seed=5)
    meas = plant(t, cmd, delay_s=0.05)
    if case == "short":
        t, cmd, meas = t[:40], cmd[:40], meas[:40]
    elif case == "nan":
        meas = meas.copy()
        meas[::3] = np.nan
    elif case == "gap":
        t = t.copy()
        t[200:] += 1.0
    else:
        t = t.copy()
        t[100] = t[99] - 0.01
    fit = fit_attitude(t, cmd, meas)
    assert not fit.ok and fit.reason


def test_attitude_fit_outside_the_bounds_is_clipped_and_flagged():
    t = stamps(20.0, seed=6)
    cmd = excitation(t, seed=6)
    meas = plant(t, cmd, delay_s=0.05, tau_s=0.03, gain=2.5, noise_rad=0.002)
    fit = fit_attitude(t, cmd, meas)
    # faster and stronger than the box: flown at its edge, which only makes plans gentler
    assert fit.ok and "clipped" in fit.reason
    assert fit.tau_s == TAU_BOUNDS_S[0] and fit.gain == GAIN_BOUNDS[1]
    assert DELAY_BOUNDS_S[0] <= fit.delay_s <= DELAY_BOUNDS_S[1]


def test_attitude_fit_slower_or_weaker_than_the_box_is_refused():
    """Out of the box the other way the model would plan harder than the vehicle allows."""
    t = stamps(20.0, seed=6)
    cmd = excitation(t, seed=6)
    for tau_s, gain in ((3.0, 0.8), (0.3, 0.2)):
        meas = plant(t, cmd, delay_s=0.05, tau_s=tau_s, gain=gain, noise_rad=0.002)
        fit = fit_attitude(t, cmd, meas)
        assert not fit.ok and "outside" in fit.reason, (tau_s, gain, fit)
        assert TAU_BOUNDS_S[0] <= fit.tau_s <= TAU_BOUNDS_S[1]
        assert GAIN_BOUNDS[0] <= fit.gain <= GAIN_BOUNDS[1]


def test_a_response_faster_than_the_bound_moves_its_lag_into_the_delay():
    """A vehicle with tau under the bound is fitted at the bound, its delay refitted for it:
    the model's lag (delay + tau) stays the vehicle's, rather than the prior being kept."""
    t = stamps(20.0, seed=8)
    cmd = excitation(t, seed=8)
    meas = plant(t, cmd, delay_s=0.12, tau_s=0.06, gain=0.95, noise_rad=0.002)
    fit = fit_attitude(t, cmd, meas)
    assert fit.ok and fit.tau_s == TAU_BOUNDS_S[0], fit.reason
    assert fit.delay_s < 0.12 - 0.02  # part of the missing lag moved into the delay
    assert fit.delay_s + fit.tau_s == pytest.approx(0.12 + 0.06, abs=0.03)
    assert fit.gain == pytest.approx(0.95, abs=0.05) and fit.r2 > 0.95


def translational(t, *, hover, exponent, drag, delay_s=0.1, seed=0):
    """Vertical and horizontal motion of eq. 1 under a wandering throttle and tilt."""
    rng = np.random.default_rng(seed)
    thr = hover * (1.0 + 0.05 * np.sin(2.0 * np.pi * 0.4 * t) + 0.01 * rng.normal(size=t.size))
    phi = 0.1 * np.sin(2.0 * np.pi * 0.23 * t)
    theta = 0.1 * np.sin(2.0 * np.pi * 0.17 * t + 1.0)
    h = 0.001
    tf = np.arange(0.0, t[-1] + h, h)
    i = np.clip(np.searchsorted(t, tf - delay_s, side="right") - 1, 0, None)
    thrust = G * (thr[i] / hover) ** exponent
    ph, th = np.interp(tf, t, phi), np.interp(tf, t, theta)
    acc_dir = np.column_stack([np.cos(ph) * np.sin(th), -np.sin(ph),
                               np.cos(ph) * np.cos(th)])
    v = np.zeros((tf.size, 3))
    for k in range(tf.size - 1):
        a = thrust[k] * acc_dir[k] - np.array([0.0, 0.0, G]) - np.asarray(drag) * v[k]
        v[k + 1] = v[k] + h * a
    vel = np.column_stack([np.interp(t, tf, v[:, j]) for j in range(3)])
    return thr, phi, theta, vel + 0.005 * rng.normal(size=vel.shape)


@pytest.mark.parametrize("exponent", [1.0, 2.0])
def test_thrust_fit_recovers_hover_throttle_and_curve(exponent):
    t = stamps(30.0, seed=8)
    thr, phi, theta, vel = translational(t, hover=0.42, exponent=exponent,
                                         drag=(0.3, 0.4, 0.5))
    fit = fit_thrust(t, thr, vel, phi, theta, exponent=None, delay_s=0.1)
    assert fit.ok, fit.reason
    assert fit.hover_throttle == pytest.approx(0.42, abs=0.01)
    assert fit.exponent_identified and fit.exponent == exponent


def test_drag_fit_recovers_drag_per_axis():
    t = stamps(30.0, seed=9)
    drag = (0.3, 0.6, 0.5)
    thr, phi, theta, vel = translational(t, hover=0.5, exponent=2.0, drag=drag)
    thrust = G * (thr / 0.5) ** 2
    fit = fit_drag(t, vel, phi, theta, thrust, delay_s=0.1)
    for ax, want in zip(fit.axes, drag, strict=True):
        assert ax.ok, ax.reason
        assert ax.drag_1_s == pytest.approx(want, abs=0.1)


def test_drag_fit_at_hover_is_not_ok_and_bounded():
    t = stamps(20.0, seed=10)
    rng = np.random.default_rng(10)
    vel = 0.01 * rng.normal(size=(t.size, 3))
    fit = fit_drag(t, vel, np.zeros(t.size), np.zeros(t.size), np.full(t.size, G))
    for ax in fit.axes:
        assert not ax.ok and "excitation" in ax.reason
        assert DRAG_BOUNDS_1_S[0] <= ax.drag_1_s <= DRAG_BOUNDS_1_S[1]


def test_identify_model_keeps_the_prior_where_nothing_is_identified():
    t = stamps(20.0, seed=11)
    n = t.size
    rng = np.random.default_rng(11)
    prior = ModelParams(0.5, 0.5, 1.0, 1.0, (0.1, 0.1, 0.2))
    ident = identify_model(t, 1e-3 * rng.normal(size=n), 1e-3 * rng.normal(size=n),
                           np.zeros(n), np.zeros(n), np.zeros((n, 3)), np.full(n, 0.5),
                           prior=prior, prior_delay_s=0.05, prior_hover_throttle=0.5)
    assert ident.model == prior
    assert ident.delay_s == 0.05
    assert not ident.roll.ok and not ident.pitch.ok
    assert ident.model.is_bounded() and math.isfinite(ident.hover_throttle)
