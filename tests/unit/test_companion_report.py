"""The vehicle report's summary: violations split by the avoidability rule's bound."""

from companion.report import summarise


def _row(variant: str, *obstacles: tuple[float, float | None]) -> dict:
    return {"variant": variant, "radius_violations": sum(m < 0 for m, _ in obstacles),
            "collisions": 0, "solve_ms": {"p99": 1.0}, "loop_overhead_ms": {"p99": 1.0},
            "obstacles": [{"r_obs_m": 0.4, "margin_m": m, "bound_m": b} for m, b in obstacles]}


def test_a_violation_beyond_the_bound_is_not_counted_as_avoidable():
    rows = [_row("new", (-0.09, 0.32)),  # inside r_obs, the rule says no one could keep it
            _row("new", (-0.01, 0.45)),  # inside r_obs with 5 cm of reach left: avoidable
            _row("new", (-0.02, None)),  # no bound (several obstacles): counted avoidable
            _row("new", (0.03, 0.45)),
            _row("base", (0.1, None))]
    new = summarise(rows)["new"]
    assert new["radius_violations"] == 3
    assert new["violations_avoidable"] == 2
    assert new["obstacles_unavoidable"] == 1
    assert new["worst_margin_m"] == -0.09
