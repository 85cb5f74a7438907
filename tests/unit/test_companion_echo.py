"""The ATTITUDE_TARGET echo's delay: matching commands to echoes, and the estimate."""

import math

import numpy as np
import pytest

from companion.config import ConfigError, from_mapping
from companion.echo import ECHO_MATCH_TOL, EchoDelay

TS = 0.05


def _commands(rng: np.random.Generator, n: int) -> list[tuple[float, np.ndarray]]:
    """Commands at 20 Hz: small random tilts (the hover's own noise) and throttles."""
    out = []
    for i in range(n):
        q = np.array([1.0, *rng.normal(0.0, 0.01, 3)])
        out.append((i * TS, np.concatenate([q / np.linalg.norm(q), [0.5 + 0.01 * rng.random()]])))
    return out


def _fly(est: EchoDelay, cmds, echo_times_s, delay_s: float) -> None:
    """The autopilot echoes, at each echo time, the newest command already in effect."""
    k = 0
    for te in echo_times_s:
        while k < len(cmds) and cmds[k][0] <= te:
            est.sent(cmds[k][0], cmds[k][1][:4], cmds[k][1][4])
            k += 1
        live = [c for t, c in cmds if t + delay_s <= te + 1e-12]
        if live:
            c = live[-1].astype(np.float32).astype(float)  # the wire is float32
            est.observe(te, c[:4], c[4])


@pytest.mark.parametrize("delay_s", [0.0, 0.037, 0.1, 0.243])
def test_a_jittered_echo_gives_the_delay_to_a_few_ms(delay_s):
    rng = np.random.default_rng(3)
    cmds = _commands(rng, 200)
    echo_t = np.cumsum(rng.uniform(0.015, 0.025, 500))  # ~50 Hz, phase drifting
    est = EchoDelay(window=40, min_samples=5, max_delay_s=0.4)
    _fly(est, cmds, echo_t, delay_s)
    assert est.matches > 50
    assert abs(est.period_s - 0.02) < 0.003
    assert abs(est.estimate_s() - delay_s) < 0.006, (est.estimate_s(), delay_s)


@pytest.mark.parametrize("delay_s", [0.0, 0.094, 0.2])
def test_an_echo_in_phase_with_the_commands_is_within_half_a_period(delay_s):
    """Lockstep: echoes and commands on the same 50 ms grid, the phase never changes."""
    cmds = _commands(np.random.default_rng(4), 100)
    echo_t = [TS * (i + 1) for i in range(100)]  # after each step, before its command
    est = EchoDelay(window=40, min_samples=5, max_delay_s=0.4)
    _fly(est, cmds, echo_t, delay_s)
    assert abs(est.estimate_s() - delay_s) <= 0.5 * TS + 1e-9, (est.estimate_s(), delay_s)


def test_no_estimate_from_an_autopilot_whose_echo_is_not_the_command():
    """A shaped or replaced setpoint matches nothing: no estimate, never a wrong one."""
    rng = np.random.default_rng(5)
    cmds = _commands(rng, 100)
    est = EchoDelay(window=40, min_samples=5, max_delay_s=0.4)
    for t, c in cmds:
        est.sent(t, c[:4], c[4])
        shaped = c + 50.0 * ECHO_MATCH_TOL
        est.observe(t + 0.1, shaped[:4], shaped[4])
    assert est.estimate_s() is None and est.matches == 0 and est.unmatched == len(cmds)


def test_a_command_that_stands_still_is_not_matched():
    """The same command for many cycles: which one an echo shows is unknowable."""
    est = EchoDelay(window=40, min_samples=1, max_delay_s=0.4)
    q, thr = (1.0, 0.0, 0.0, 0.0), 0.5
    for i in range(20):
        est.sent(i * TS, q, thr)
        if i >= 2:
            est.observe(i * TS + 0.01, q, thr)
    assert est.matches == 0 and est.estimate_s() is None


def test_the_estimate_is_bounded_and_bad_input_is_ignored():
    rng = np.random.default_rng(6)
    cmds = _commands(rng, 60)
    est = EchoDelay(window=40, min_samples=5, max_delay_s=0.4)
    for t, c in cmds:
        est.sent(t, c[:4], c[4])
    for t, c in cmds[:30]:
        est.observe(t + 1.2, c[:4], c[4])  # an echo 1.2 s late: beyond any delay claimed
    est.observe(math.nan, (1.0, 0.0, 0.0, 0.0), 0.5)
    est.observe(5.0, (math.nan, 0.0, 0.0, 0.0), 0.5)
    est.sent(math.inf, (1.0, 0.0, 0.0, 0.0), 0.5)
    assert est.estimate_s() == pytest.approx(0.4)


def test_a_clock_that_goes_back_starts_over():
    rng = np.random.default_rng(7)
    est = EchoDelay(window=40, min_samples=1, max_delay_s=0.4)
    first = _commands(rng, 10)
    for t, c in first:
        est.sent(100.0 + t, c[:4], c[4])
    est.sent(0.0, first[0][1][:4], first[0][1][4] + 0.001)  # rebooted: the clock restarts
    t0, c0 = first[3]
    assert est.observe(100.0 + t0 + 0.1, c0[:4], c0[4]) is None  # forgotten with the old clock


def test_echo_settings_are_checked():
    with pytest.raises(ConfigError, match="echo_min_samples"):
        from_mapping({"delay": {"echo_window": 10, "echo_min_samples": 20}})
    with pytest.raises(ConfigError, match=r"delay\.echo"):
        from_mapping({"delay": {"echo": "yes"}})


@pytest.mark.parametrize("seed", range(6))
def test_the_estimate_is_the_lags_decile_midpoint_less_half_the_echo_period(seed):
    """The estimate's formula against numpy's percentile and median on the same lags and
    echo gaps (the version it replaced), to 1e-12 s."""
    rng = np.random.default_rng(seed)
    est = EchoDelay(window=int(rng.integers(5, 41)), min_samples=5, max_delay_s=0.4)
    cmds = _commands(rng, 120)
    echo_t = np.cumsum(rng.uniform(0.012, 0.03, 300))
    _fly(est, cmds, echo_t, float(rng.uniform(0.0, 0.2)))
    lags, gaps = list(est._lags), list(est._gaps)
    assert len(lags) >= est.min_samples
    lo, hi = np.percentile(lags, (10.0, 90.0))
    want = min(max(0.5 * (lo + hi) - 0.5 * float(np.median(gaps)), 0.0), est.max_delay_s)
    assert est.estimate_s() == pytest.approx(want, abs=1e-12)
