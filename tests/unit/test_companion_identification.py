"""companion.identification: online refits keep the prior without excitation, stay bounded."""

import math

import numpy as np
import pytest

from companion.identification import IdentificationConfig, OnlineIdentifier
from planner.identify import DELAY_BOUNDS_S
from planner.model import GAIN_BOUNDS, TAU_BOUNDS_S, ModelParams
from tests.unit.test_identify import excitation, plant, stamps

PRIOR = ModelParams(0.5, 0.5, 1.0, 1.0, (0.1, 0.1, 0.2))
G = 9.81


def feed(ident, t, phi_cmd, theta_cmd, phi, theta, vel=None):
    vel = np.zeros((t.size, 3)) if vel is None else vel
    for k in range(t.size):
        ident.observe(t[k], (G, phi_cmd[k], theta_cmd[k]), phi[k], theta[k], vel[k], 0.5)


def test_before_any_data_the_estimate_is_the_prior():
    ident = OnlineIdentifier(IdentificationConfig(initial_delay_s=0.08), PRIOR)
    est = ident.estimate()
    assert est.model == PRIOR and est.delay_s == 0.08
    assert est.updates == 0 and est.age_s == math.inf
    assert not any(est.attitude_identified) and not est.delay_identified


def test_hover_without_excitation_keeps_the_prior_and_stays_bounded():
    t = stamps(40.0, seed=1)
    rng = np.random.default_rng(1)
    noise = lambda: 1e-3 * rng.normal(size=t.size)  # noqa: E731
    ident = OnlineIdentifier(IdentificationConfig(), PRIOR)
    feed(ident, t, noise(), noise(), noise(), noise(), 0.01 * rng.normal(size=(t.size, 3)))
    est = ident.estimate()
    assert est.refits >= 20
    assert est.model.tau_phi_s == PRIOR.tau_phi_s and est.model.k_theta == PRIOR.k_theta
    assert est.model.drag_1_s == PRIOR.drag_1_s
    assert est.delay_s == 0.0 and not est.delay_identified
    assert est.model.is_bounded()
    assert "excitation" in est.reason


def test_online_fit_converges_to_the_plant():
    t = stamps(45.0, seed=2)
    phi_cmd, theta_cmd = excitation(t, seed=2), excitation(t, seed=3)
    phi = plant(t, phi_cmd, delay_s=0.12, tau_s=0.2, gain=0.8, seed=2)
    theta = plant(t, theta_cmd, delay_s=0.12, tau_s=0.3, gain=0.6, seed=3)
    ident = OnlineIdentifier(IdentificationConfig(smoothing_s=2.0), PRIOR)
    feed(ident, t, phi_cmd, theta_cmd, phi, theta)
    est = ident.estimate()
    assert est.attitude_identified == (True, True) and est.delay_identified
    assert est.delay_s == pytest.approx(0.12, abs=0.02)
    assert est.model.tau_phi_s == pytest.approx(0.2, rel=0.2)
    assert est.model.tau_theta_s == pytest.approx(0.3, rel=0.2)
    assert est.model.k_phi == pytest.approx(0.8, rel=0.1)
    assert est.model.k_theta == pytest.approx(0.6, rel=0.1)
    assert est.updates >= 20 and est.age_s < 2.0
    assert all(r > 0.9 for r in est.r2)
    assert est.last_refit_ms < 200.0


def _identified(tau_s: float, gain: float):
    """The estimate after 30 s of an excited plant with this attitude response."""
    t = stamps(30.0, seed=4)
    cmd = excitation(t, seed=4)
    meas = plant(t, cmd, delay_s=0.05, tau_s=tau_s, gain=gain, seed=4)
    ident = OnlineIdentifier(IdentificationConfig(), PRIOR)
    feed(ident, t, cmd, cmd, meas, meas)
    return ident.estimate()


def test_a_plant_outside_the_bounds_is_rejected_and_the_model_stays_stable():
    est = _identified(tau_s=3.0, gain=0.2)
    assert est.model.is_bounded() and est.model == PRIOR.bounded()
    assert not any(est.attitude_identified) and "outside" in est.reason
    assert DELAY_BOUNDS_S[0] <= est.delay_s <= DELAY_BOUNDS_S[1]


def test_a_plant_faster_and_stronger_than_the_bounds_is_flown_at_their_edge():
    est = _identified(tau_s=0.02, gain=3.0)
    assert est.model.is_bounded() and est.attitude_identified == (True, True)
    assert est.model.tau_phi_s == pytest.approx(TAU_BOUNDS_S[0])
    assert est.model.k_theta == pytest.approx(GAIN_BOUNDS[1]) and "clipped" in est.reason


def test_a_prior_outside_the_bounds_is_clipped():
    ident = OnlineIdentifier(IdentificationConfig(), ModelParams(0.01, 9.0, 5.0, -1.0,
                                                                 (3.0, -1.0, math.nan)))
    assert ident.estimate().model.is_bounded()


def test_a_time_gap_restarts_the_window():
    t = stamps(12.0, seed=6)
    cmd = excitation(t, seed=6)
    meas = plant(t, cmd, delay_s=0.1, seed=6)
    ident = OnlineIdentifier(IdentificationConfig(), PRIOR)
    feed(ident, t, cmd, cmd, meas, meas)
    refits = ident.estimate().refits
    later = t + t[-1] + 5.0
    n = int(np.searchsorted(t, 0.8 * IdentificationConfig().min_window_s))
    feed(ident, later[:n], cmd[:n], cmd[:n], meas[:n], meas[:n])
    assert ident.estimate().refits == refits  # < min_window_s of data since the gap


def test_non_finite_samples_are_ignored():
    ident = OnlineIdentifier(IdentificationConfig(), PRIOR)
    ident.observe(0.0, (math.nan, 0.0, 0.0), 0.0, 0.0, (0.0, 0.0, 0.0), 0.5)
    ident.observe(0.05, (G, 0.0, 0.0), math.inf, 0.0, (0.0, 0.0, 0.0), 0.5)
    assert ident.estimate().model == PRIOR


def test_disabled_identifier_returns_the_prior():
    t = stamps(20.0, seed=7)
    cmd = excitation(t, seed=7)
    meas = plant(t, cmd, delay_s=0.1, seed=7)
    ident = OnlineIdentifier(IdentificationConfig(enabled=False), PRIOR)
    feed(ident, t, cmd, cmd, meas, meas)
    assert ident.estimate().model == PRIOR and ident.estimate().refits == 0


@pytest.mark.parametrize(("field", "value"), [
    ("window_s", 2.0), ("update_period_s", 0.0), ("min_r2", 1.5), ("smoothing_s", -1.0),
    ("initial_delay_s", 0.9), ("min_excitation_rad", math.nan), ("enabled", 1),
    ("thrust_exponent", 3.0), ("prior_tau_s", 0.05), ("prior_tau_s", 2.0)])
def test_config_errors_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        IdentificationConfig(**{field: value})


def test_without_waiting_the_refits_run_on_a_worker_process_and_agree():
    """The wall clock's identifier (it never waits) fits on a worker process, off the GIL
    the control cycle needs; fed slowly enough for every refit to land, it gives what the
    lockstep identifier gives on the same data."""
    import time

    t = stamps(25.0, seed=2)
    phi_cmd, theta_cmd = excitation(t, seed=2), excitation(t, seed=3)
    phi = plant(t, phi_cmd, delay_s=0.12, tau_s=0.2, gain=0.8, seed=2)
    theta = plant(t, theta_cmd, delay_s=0.12, tau_s=0.3, gain=0.6, seed=3)
    cfg = IdentificationConfig(smoothing_s=2.0)
    locked = OnlineIdentifier(cfg, PRIOR, wait_for_refit=True)
    feed(locked, t, phi_cmd, theta_cmd, phi, theta)
    free = OnlineIdentifier(cfg, PRIOR, wait_for_refit=False)
    try:
        for k in range(t.size):
            free.observe(t[k], (G, phi_cmd[k], theta_cmd[k]), phi[k], theta[k], np.zeros(3),
                         0.5)
            while free._pending is not None and not free._pending.done():
                time.sleep(0.005)  # let the worker finish, as a slow loop would
        from concurrent.futures import ProcessPoolExecutor

        assert isinstance(free._executor, ProcessPoolExecutor)
        a, b = locked.estimate(), free.estimate()
        assert b.refits > 5 and b.refits >= a.refits - 1  # the last may still be out
        assert b.delay_s == pytest.approx(a.delay_s, abs=0.005)
        assert b.model.tau_phi_s == pytest.approx(a.model.tau_phi_s, rel=0.05)
    finally:
        free.close()


def test_the_prior_is_the_identification_prior_unless_the_planner_table_sets_one():
    from companion import config as cfgmod
    from companion.config import CompanionConfig
    from companion.controller import prior_model
    from planner.config import PlannerConfig

    paper = PlannerConfig()
    cfg = cfgmod.replace(CompanionConfig(), identification={"prior_tau_s": 0.25})
    m = prior_model(cfg)
    assert (m.tau_phi_s, m.tau_theta_s) == (0.25, 0.25) and m.k_phi == paper.k_phi
    identified = cfgmod.replace(cfg, planner={"tau_phi_s": 0.3, "tau_theta_s": 0.4})
    m = prior_model(identified)
    assert (m.tau_phi_s, m.tau_theta_s) == (0.3, 0.4)  # e.g. written by companion identify
    m = prior_model(cfgmod.replace(cfg, identification={"prior_tau_s": 0.0}))
    assert (m.tau_phi_s, m.tau_theta_s) == (paper.tau_phi_s, paper.tau_theta_s)


def _excited(seconds, seed=2):
    t = stamps(seconds, seed=seed)
    phi_cmd, theta_cmd = excitation(t, seed=seed), excitation(t, seed=seed + 1)
    phi = plant(t, phi_cmd, delay_s=0.12, tau_s=0.2, gain=0.8, seed=seed)
    theta = plant(t, theta_cmd, delay_s=0.12, tau_s=0.3, gain=0.6, seed=seed + 1)
    return t, phi_cmd, theta_cmd, phi, theta


def test_a_refit_that_raises_keeps_the_model_and_stops_identification(monkeypatch, caplog):
    import companion.identification as ci

    def broken(*args, **kw):
        raise np.linalg.LinAlgError("singular")

    monkeypatch.setattr(ci, "fit_window", broken)
    ident = OnlineIdentifier(IdentificationConfig(), PRIOR)  # lockstep: waits for each refit
    feed(ident, *_excited(20.0))  # observe() never raises
    est = ident.estimate()
    assert est.model == PRIOR and est.refits == 0
    assert "refit failed: LinAlgError" in est.reason
    assert any("identification stopped after 3 failed refits" in r.getMessage()
               for r in caplog.records)


def test_a_worker_process_that_dies_is_replaced_and_the_flight_goes_on(caplog):
    import os
    import signal
    import time

    t, phi_cmd, theta_cmd, phi, theta = _excited(25.0)
    free = OnlineIdentifier(IdentificationConfig(smoothing_s=2.0), PRIOR, wait_for_refit=False)
    killed_at = None
    try:
        for k in range(t.size):
            free.observe(t[k], (G, phi_cmd[k], theta_cmd[k]), phi[k], theta[k], np.zeros(3),
                         0.5)
            while free._pending is not None and not free._pending.done():
                time.sleep(0.005)
            if killed_at is None and free.estimate().refits >= 2:
                killed_at = free.estimate().refits
                for pid in list(free._executor._processes):  # the worker dies (OOM, ...)
                    os.kill(pid, signal.SIGKILL)
        est = free.estimate()
        assert killed_at is not None and est.refits > killed_at + 3  # a new worker refits
        assert any("refit failed: BrokenProcessPool" in r.getMessage() for r in caplog.records)
        assert est.model.tau_phi_s == pytest.approx(0.2, rel=0.25)
    finally:
        free.close()


def test_a_worker_that_cannot_start_does_not_stop_the_companion(monkeypatch, caplog):
    def no_process(self):
        raise OSError("cannot spawn")

    monkeypatch.setattr(OnlineIdentifier, "_new_executor", no_process)
    ident = OnlineIdentifier(IdentificationConfig(), PRIOR, wait_for_refit=False)
    assert any("worker not started" in r.getMessage() for r in caplog.records)
    feed(ident, *_excited(20.0))  # each refit fails to start its worker; flying goes on
    est = ident.estimate()
    assert est.model == PRIOR and "refit failed: OSError: cannot spawn" in est.reason
    assert any("identification stopped" in r.getMessage() for r in caplog.records)
