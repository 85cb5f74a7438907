"""Escape starts: a plan that cannot keep its clearance is solved again from guesses on
either side (planner.Planner._escape_starts), in flight and on a fixed problem."""

import numpy as np

from companion.campaign.run import RunTask, fly_task
from companion.campaign.spec import load, loads
from planner.planner import ESCAPE_SIGNS


def test_a_ball_the_single_start_lets_through_is_passed_clear():
    """Mismatched seed 330 (a throw with 0.6 s to arrival): from the warm start alone the
    plan escapes to the side it linearised on and the ball passes inside r_obs; with the
    escape starts the vehicle keeps clear."""
    spec, text = load("mismatched")
    single = loads(text + "\n[companion.planner]\nescape_offset_m = 0.0\n")
    with_starts = fly_task(RunTask(spec, 330))
    without = fly_task(RunTask(single, 330))
    assert with_starts["failure"] is None and without["failure"] is None
    assert without["min_margin_m"] < 0.0 < with_starts["min_margin_m"]
    assert with_starts["collisions"] == 0


def test_the_start_from_hover_lets_the_newest_prediction_choose_the_side(monkeypatch):
    """Mismatched seed 976 (two throws 0.75 and 0.9 s from release): from the warm start
    moved up or down the plans keep the side the first predictions chose, a dive the floor
    stops, and the second ball passes inside r_obs; the start from hover escapes clear."""
    import planner.planner as pp
    spec, _ = load("mismatched")
    with_hover = fly_task(RunTask(spec, 976))
    monkeypatch.setattr(pp, "ESCAPE_SIGNS", tuple(s for s in pp.ESCAPE_SIGNS if s != 0.0))
    moved_only = fly_task(RunTask(spec, 976))
    assert with_hover["failure"] is None and moved_only["failure"] is None
    assert moved_only["min_margin_m"] < 0.0 < with_hover["min_margin_m"]


def test_feasible_plans_run_no_escape_start(shared_planner):
    cfg = shared_planner.cfg
    assert cfg.escape_offset_m > 0.0
    n1 = cfg.horizon_steps + 1
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    obs = np.zeros((cfg.max_obstacles, n1, 3))
    obs[0] = [3.0, 0.0, 1.0]  # far: nothing to violate
    clr = np.full((cfg.max_obstacles, n1), 0.5)
    act = np.zeros(cfg.max_obstacles, dtype=bool)
    act[0] = True
    shared_planner.reset()
    before = shared_planner.stats["escape_starts"]
    plan = shared_planner.solve(x, np.array(cfg.u_ref), x, obs, clr, act)
    assert plan.ok and shared_planner.stats["escape_starts"] == before
    # a sphere arriving on the vehicle in 0.1 s: the clearance cannot be kept, every start
    # is tried when the deadline leaves time for them
    obs[0] = np.linspace([0.4, 0.0, 1.0], [-7.6, 0.0, 1.0], n1)
    plan = shared_planner.solve(x, np.array(cfg.u_ref), x, obs, clr, act, deadline_ms=1e4)
    assert shared_planner.stats["escape_starts"] == before + len(ESCAPE_SIGNS)  # all (lockstep)
    assert np.isfinite(plan.u0).all()
