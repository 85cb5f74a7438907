"""Campaign specs, draws, avoidability, statistics and the results folder (no flights)."""

import dataclasses
import math
import tomllib

import numpy as np
import pytest

from companion.campaign import avoid
from companion.campaign.dist import SpecError, fixed
from companion.campaign.draw import draw_run, to_toml
from companion.campaign.results import ResultsDir, ResultsError
from companion.campaign.run import draw_columns
from companion.campaign.spec import CampaignSpec, load, loads, packaged_specs
from companion.campaign.summary import summarise, wilson
from companion.cli import main


def test_packaged_specs_load_and_hash_only_what_defines_a_flight():
    names = ("paper", "mismatched", "px4like", "faulty_link", "windy")
    assert set(packaged_specs()) >= set(names)
    specs = {n: load(n)[0] for n in names}
    assert len({s.hash for s in specs.values()}) == len(names)
    paper = specs["paper"]
    assert dataclasses.replace(paper, runs=3, base_seed=9, name="x").hash == paper.hash
    assert dataclasses.replace(paper, duration_s=6.0).hash != paper.hash


@pytest.mark.parametrize(("text", "key"), [
    ("runs = 0", "runs"),
    ("bogus = 1", "bogus"),
    ("[scenario.throw]\ntime_to_arrival_s = { uniform = [1.6, 0.6] }",
     "scenario.throw.time_to_arrival_s"),
    ("[scenario.throw]\naim_offset_m = { normal = [0, 1] }", "scenario.throw.aim_offset_m"),
    ("[scenario]\nfamily = { choice = [\"throw\", \"meteor\"] }", "scenario.family"),
    ("[scenario.throw]\ntime_to_arrival_s = { uniform = [0.6, 4.5] }",
     "scenario.throw.time_to_arrival_s"),
    ("[vehicle]\nhover_throttle = { uniform = [0.4, 1.2] }", "vehicle.hover_throttle"),
    ("[vehicle]\nwings = 2", "vehicle.wings"),
    ("[vehicle]\nwind_n_m_s = { uniform = [-50.0, 5.0] }", "vehicle.wind_n_m_s"),
    ("[vehicle]\nthrust_trim_pitch_rad = 0.5", "vehicle.thrust_trim_pitch_rad"),
    ("[vehicle]\npreset = \"jumbo\"", "vehicle.preset"),
    ("[link.to_vehicle]\nloss = 0.95", "link.to_vehicle.loss"),
    ("[tracking]\nfirst_detection = \"never\"", "tracking.first_detection"),
    ("[tracking]\nrate_hz = \"fast\"", "tracking.rate_hz"),
    ("[scenario.multiple]\nstagger_s = { uniform = [0, 2] }", "scenario.multiple.stagger_s"),
])
def test_bad_specs_name_the_key(text, key):
    with pytest.raises(SpecError) as err:
        loads(text)
    assert err.value.key == key and err.value.reason


def test_bad_spec_on_the_command_line_exits_2_with_key_and_reason(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle]\ncommand_latency_ms = { uniform = [0, -5] }\n")
    assert main(["campaign", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "vehicle.command_latency_ms" in err and "lo <= hi" in err
    assert main(["campaign", str(tmp_path / "missing.toml")]) == 2
    assert main(["campaign", "paper", "--planner", "teleport", "--out",
                 str(tmp_path / "o2")]) == 2
    assert "--planner" in capsys.readouterr().err


def test_a_seed_draws_the_same_run_and_sections_draw_independently():
    paper, _ = load("paper")
    mism, _ = load("mismatched")
    for seed in (1, 2, 3, 7):
        a, b = draw_run(paper, seed), draw_run(paper, seed)
        assert to_toml(a.scenario) == to_toml(b.scenario) and a.vehicle == b.vehicle
        m = draw_run(mism, seed)
        assert m.scenario["obstacles"] == a.scenario["obstacles"]  # same obstacles ...
        assert m.vehicle != a.vehicle  # ... on another vehicle
    assert to_toml(draw_run(paper, 1).scenario) != to_toml(draw_run(paper, 2).scenario)


def test_written_files_read_back_in_the_simulator_exactly():
    from sim_bridge.scenario import Scenario
    from sim_bridge.vehicle import VehicleParams

    spec, _ = load("faulty_link")
    for seed in range(1, 12):
        d = draw_run(spec, seed)
        scen = Scenario.from_dict(tomllib.loads(to_toml(d.scenario)))
        assert scen.obstacles[0].pos0_ned_m == tuple(d.scenario["obstacles"][0]["pos0_ned_m"])
        assert VehicleParams.from_toml_text(to_toml(d.vehicle)) == VehicleParams(
            **{**d.vehicle, "drag_per_s": tuple(d.vehicle["drag_per_s"])})


def test_a_throw_arrives_where_and_when_it_was_aimed():
    spec = dataclasses.replace(CampaignSpec(), scenario=dataclasses.replace(
        CampaignSpec().scenario, family=fixed("throw")))
    for seed in range(1, 6):
        d = draw_run(spec, seed)
        o = d.obstacles[0]
        tta = d.params["throw.time_to_arrival_s"]
        assert abs(o.time_to_arrival_s - tta) < 0.1
        assert o.miss_m <= d.params["throw.aim_offset_m"] + 1e-3
        assert 3.0 < o.rel_speed_m_s < 12.0


def test_avoidability_rule():
    assert avoid.reach_m(0.0) == 0.0
    reach = [avoid.reach_m(t) for t in (0.2, 0.4, 0.8, 1.2)]
    assert reach == sorted(reach) and reach[0] < 0.1 < reach[-1]
    direct = avoid.ObstacleCase(r_obs_m=0.4, miss_m=0.0, time_to_arrival_s=1.2)
    assert avoid.assess([direct], 0.1).avoidable
    late = avoid.ObstacleCase(r_obs_m=0.4, miss_m=0.0, time_to_arrival_s=0.3)
    res = avoid.assess([direct, late], 0.1)
    assert not res.avoidable and res.need_m == 0.4 and res.slack_m < 0
    wide = avoid.ObstacleCase(r_obs_m=0.4, miss_m=0.5, time_to_arrival_s=0.2)
    assert avoid.assess([wide], 0.1).avoidable
    static = avoid.ObstacleCase(r_obs_m=0.4, miss_m=0.0, time_to_arrival_s=None)
    assert avoid.assess([static], 0.1).slack_m == math.inf
    assert avoid.reaction_s(rate_hz=50, dropout=0.5, latency_ms=100) == pytest.approx(
        5 / 25 + 0.05 + 0.1)


def test_wilson_interval():
    lo, hi = wilson(0, 1000)
    assert lo == 0.0 and hi == pytest.approx(0.00383, abs=1e-4)
    lo, hi = wilson(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-3) and hi == pytest.approx(0.5962, abs=1e-3)
    assert wilson(0, 0) is None


def _row(spec, seed, variant, margin, *, failure=None):
    d = draw_run(spec, seed)
    row = draw_columns(spec, d, variant)
    r = d.obstacles[0].r_obs_m
    row.update(failure=failure, obs_min_distance_m=[r + margin] * len(d.obstacles),
               min_margin_m=margin, min_distance_m=r + margin,
               worst_obstacle_id=d.obstacles[0].id, radius_violations=int(margin < 0),
               collisions=0, violated=margin < 0, collided=False, solve_ms_p99=1.0,
               solve_ms_max=2.0, deadline_misses=0, failsafe=False, lockstep_timeouts=0,
               wall_time_s=1.0, sim_time_s=5.0)
    return row


def test_summary_rates_worst_cases_and_pairs():
    spec, _ = load("paper")
    rows = [_row(spec, s, "nmpc", 0.2 if s != 3 else -0.05) for s in range(1, 9)]
    rows += [_row(spec, s, "hover", -0.3 if s % 2 else 0.1) for s in range(1, 9)]
    rows.append({**_row(spec, 9, "nmpc", 0.0), "failure": "timeout: no result"})
    out = summarise(rows, spec_name="paper", spec_hash=spec.hash, variants=("nmpc", "hover"))
    n = out["variants"]["nmpc"]
    assert n["flown"] == 8 and n["failed"] == 1 and n["failures"][0]["seed"] == 9
    assert n["violations_all"]["count"] == 1 and n["worst"][0]["seed"] == 3
    assert n["violations_all"]["ci95"][0] < 0.125 < n["violations_all"]["ci95"][1]
    assert sum(b["runs"] for b in n["by_rel_speed_m_s"]) <= 8
    pair = out["paired_with_nmpc"]["hover"]
    assert pair["seeds"] == 8
    assert pair["only_nmpc"] == [] and pair["only_hover"] == [1, 5, 7] and pair["both"] == 1


def test_results_rows_are_whole_files_keyed_by_variant_and_seed(tmp_path):
    spec, text = load("paper")
    res = ResultsDir(tmp_path / "r")
    res.prepare(text, spec.hash, resume=False)
    for s in (1, 2):
        res.write_row(_row(spec, s, "nmpc", 0.1))
    res.write_row(_row(spec, 2, "nmpc", 0.3))  # the same key replaces, never duplicates
    assert res.done_keys() == {("nmpc", 1), ("nmpc", 2)}
    rows = res.rows()
    assert len(rows) == 2 and np.isclose(
        next(r for r in rows if r["seed"] == 2)["min_margin_m"], 0.3)
    with pytest.raises(ResultsError, match="--resume"):
        res.prepare(text, spec.hash, resume=False)
    with pytest.raises(ResultsError, match="spec changed"):
        res.prepare(text, "0" * 16, resume=True)
    res.prepare(text, spec.hash, resume=True)


def test_a_vector_is_drawn_one_component_at_a_time():
    """windy's wind and trim components land in the simulator's vectors, the rest of each
    vector kept."""
    from companion.campaign.draw import draw_run

    spec, _ = load("windy")
    d = draw_run(spec, 5)
    wind, trim = d.vehicle["wind_ned_m_s"], d.vehicle["thrust_trim_rad"]
    assert len(wind) == 3 and wind[2] == 0.0 and 0.0 < math.hypot(*wind[:2]) <= 5.0 * 2**0.5
    assert len(trim) == 2 and all(0.0 < abs(a) <= 0.035 for a in trim)
    assert len({tuple(draw_run(spec, s).vehicle["wind_ned_m_s"]) for s in range(1, 6)}) == 5
