"""Vehicle report: every scenario against latency, vehicle and the compensation parts.

``python -m companion.report --json`` flies, in lockstep on the built-in simulator, each
scenario at link latencies 0/50/100/150 ms (the simulator's ``--latency-ms``, both
directions), on the mismatched test vehicle with 100 ms and on the PX4-like preset, each
with the companion as configured ("new": delay compensation, identification, margins) and
with those parts switched off ("base"), on the same seeds. It prints one JSON object (and,
without --json, a Markdown table): minimum distance against r_obs per obstacle, hold error
and command ringing per vehicle, solve and loop time. This is a measurement script, not a
test: it takes minutes.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion import config as cfgmod
from companion import flightlog
from companion.campaign import avoid
from companion.config import CompanionConfig
from companion.demo import fly, load_scenario
from companion.metrics import hold_error_m, ringing_std_rad
from companion.safety import FlightState
from sim_bridge import scenario as sim_scenario
from sim_bridge.vehicle import VehicleParams

logger = logging.getLogger(__name__)

SCENARIOS = ("projectile", "bounce", "multiple", "pedestrian", "static")
LATENCIES_MS = (0.0, 50.0, 100.0, 150.0)
TESTS_DATA = Path(__file__).resolve().parents[1] / "tests" / "data"

# What "base" switches off: the compensation parts of the vehicle issue.
BASE_CHANGES: dict[str, dict[str, Any]] = {
    "delay": {"compensate": False},
    "identification": {"enabled": False, "prior_tau_s": 0.0},
    "margins": {"tracking": False},
    "estimator": {"enabled": False},
    "obstacles": {"uncertainty_margins": False},
}
# The identification flight "new" starts from: legs that excite roll and pitch (NED, m).
IDENT_WAYPOINTS_NED_M = ((0.0, 0.0, -1.0), (0.6, 0.0, -1.0), (0.6, -0.6, -1.2),
                         (0.0, -0.6, -1.0), (0.0, 0.0, -1.0), (0.6, 0.0, -1.0),
                         (0.6, -0.6, -1.2), (0.0, -0.6, -1.0))
HOVER_LONG = TESTS_DATA / "hover_long.toml"


@dataclass(frozen=True)
class Case:
    scenario: str
    vehicle: str  # "model", "mismatched", "px4_sih"
    latency_ms: float
    variant: str  # "base" or "new"
    seed: int


def _vehicle_args(vehicle: str) -> tuple[str, ...]:
    if vehicle == "model":
        return ()
    if vehicle == "mismatched":
        return ("--vehicle", str(TESTS_DATA / "mismatched_vehicle.toml"))
    return ("--vehicle", vehicle)


def config_for(variant: str, prior: dict[str, Any] | None = None) -> CompanionConfig:
    """"new": the defaults started from an identification flight's ``prior``; "base": the
    parts of the vehicle issue switched off."""
    cfg = CompanionConfig()
    if variant == "new":
        if prior:
            cfg = cfgmod.replace(cfg, planner=prior["planner"],
                                 delay={"initial_latency_ms": prior["latency_ms"]})
        return cfg
    return cfgmod.replace(cfg, **BASE_CHANGES)


def identification_flight(vehicle: str, latency_ms: float, seed: int, out_dir: Path,
                          planner: Any = None) -> dict[str, Any]:
    """Fly the waypoint legs with online identification; the priors it ends with."""
    cfg = cfgmod.replace(CompanionConfig(), mission={"waypoints_ned_m": IDENT_WAYPOINTS_NED_M,
                                                     "waypoint_acceptance_m": 0.2})
    sim_args = (*_vehicle_args(vehicle), "--latency-ms", str(latency_ms))
    s = fly(load_scenario(str(HOVER_LONG)), cfg, out_dir=out_dir, seed=seed,
            sim_args=sim_args, planner=planner)
    last = flightlog.load(s["log"])[-1]
    return {"latency_ms": round(float(last["delay_ms"]), 1),
            "planner": {"tau_phi_s": float(last["tau_phi_s"]),
                        "tau_theta_s": float(last["tau_theta_s"]),
                        "k_phi": float(last["k_phi"]), "k_theta": float(last["k_theta"]),
                        "drag_1_s": [float(last[f"drag_{a}_1_s"]) for a in "xyz"]}}


def fly_case(case: Case, out_dir: Path, planner: Any = None,
             prior: dict[str, Any] | None = None) -> dict[str, Any]:
    """One flight; the numbers of the report for it."""
    sim_args = (*_vehicle_args(case.vehicle), "--latency-ms", str(case.latency_ms))
    s = fly(load_scenario(case.scenario), config_for(case.variant, prior), out_dir=out_dir,
            seed=case.seed, sim_args=sim_args, planner=planner)
    log = flightlog.load(s["log"])
    off = log[log["safety_state"] == int(FlightState.OFFBOARD)]
    scen = sim_scenario.load_scenario(case.scenario)
    # the rule's bound is about a vehicle at its hold point: with several obstacles the
    # vehicle may be elsewhere when a later one comes, so only a lone obstacle gets one
    moving = [o for o in scen.obstacles if o.motion != "static"]
    bounds = avoid.scenario_bounds_m(scen, VehicleParams.load(
        _vehicle_args(case.vehicle)[-1] if case.vehicle != "model" else None),
        case.latency_ms) if len(moving) == 1 else {}
    t = off["time_s"]
    out: dict[str, Any] = {
        "scenario": case.scenario, "vehicle": case.vehicle, "latency_ms": case.latency_ms,
        "variant": case.variant, "seed": case.seed,
        "obstacles": [{"id": o["id"], "r_obs_m": o["r_obs_m"],
                       "min_distance_m": o["min_distance_m"],
                       "margin_m": None if o["min_distance_m"] is None
                       else round(o["min_distance_m"] - o["r_obs_m"], 4),
                       "bound_m": None if bounds.get(o["id"]) is None
                       else round(bounds[o["id"]], 4)}
                      for o in s["obstacles"]],
        "collisions": s["collisions"], "radius_violations": s["radius_violations"],
        "solve_ms": s["solve_ms"], "loop_overhead_ms": s["loop_overhead_ms"],
    }
    if t.size > 20:
        late = t >= t[0] + 0.5 * (t[-1] - t[0])  # the second half: after identification
        hold = hold_error_m(t[late], off["pos_n_m"][late], off["pos_e_m"][late],
                            off["ref_n_m"][late], off["ref_e_m"][late])
        ring = [ringing_std_rad(t[late], off[c][late])[0]
                for c in ("cmd_roll_rad", "cmd_pitch_rad")]
        out.update(hold_rms_m=round(hold.rms_m, 4), hold_worst_m=round(hold.worst_m, 4),
                   ringing_rad=round(max(ring), 4),
                   delay_ms_final=round(float(off["delay_ms"][-1]), 1),
                   tau_phi_s_final=round(float(off["tau_phi_s"][-1]), 3),
                   k_phi_final=round(float(off["k_phi"][-1]), 3))
    return out


def cases(seeds: tuple[int, ...], px4_preset: str | None) -> list[Case]:
    out = []
    for seed in seeds:
        for variant in ("base", "new"):
            for sc in SCENARIOS:
                for lat in LATENCIES_MS:
                    out.append(Case(sc, "model", lat, variant, seed))
                out.append(Case(sc, "mismatched", 100.0, variant, seed))
                if px4_preset:
                    out.append(Case(sc, px4_preset, 0.0, variant, seed))
            for veh in ("model", "mismatched", *([px4_preset] if px4_preset else [])):
                out.append(Case(str(HOVER_LONG), veh, 100.0 if veh == "mismatched" else 0.0,
                                variant, seed))
    return out


def markdown(rows: list[dict[str, Any]]) -> str:
    """Min distance per case: base | new; with the avoidability rule's bound (the best the
    vehicle could keep, campaign/avoid.py) where it is within twice r_obs."""
    key = {}
    for r in rows:
        k = (Path(r["scenario"]).stem, r["vehicle"], r["latency_ms"], r["seed"])
        key.setdefault(k, {})[r["variant"]] = r
    lines = ["| scenario | vehicle | latency | seed | base min d (m) | new min d (m) | "
             "base hold rms / ring | new hold rms / ring |", "|---|---|---|---|---|---|---|---|"]
    for (sc, veh, lat, seed), v in sorted(key.items()):
        def fmt(r: dict[str, Any] | None) -> tuple[str, str]:
            if r is None:
                return "-", "-"
            d = " / ".join(f"{o['min_distance_m']:.3f}" + (
                f" (bound {o['bound_m']:.3f})" if o.get("bound_m") is not None
                and o["bound_m"] < 2.0 * o["r_obs_m"] else "")
                for o in r["obstacles"]) or "-"
            nan = float("nan")
            h = f"{r.get('hold_rms_m', nan):.3f} / {r.get('ringing_rad', nan):.3f}"
            return d, h
        (bd, bh), (nd, nh) = fmt(v.get("base")), fmt(v.get("new"))
        lines.append(f"| {sc} | {Path(veh).stem} | {lat:.0f} | {seed} | {bd} | {nd} | {bh} "
                     f"| {nh} |")
    return "\n".join(lines)


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for variant in ("base", "new"):
        rs = [r for r in rows if r["variant"] == variant]
        margins = [o["margin_m"] for r in rs for o in r["obstacles"] if o["margin_m"] is not None]
        # the avoidability rule's bound (campaign/avoid.py): r_obs within the vehicle's reach
        avoidable = [o for r in rs for o in r["obstacles"]
                     if o["margin_m"] is not None and (o["bound_m"] is None
                                                      or o["bound_m"] >= o["r_obs_m"])]
        solve = [r["solve_ms"]["p99"] for r in rs if r["solve_ms"]["p99"] is not None]
        over = [r["loop_overhead_ms"]["p99"] for r in rs if r["loop_overhead_ms"]["p99"]]
        out[variant] = {
            "flights": len(rs),
            "radius_violations": int(sum(r["radius_violations"] for r in rs)),
            "collisions": int(sum(r["collisions"] for r in rs)),
            "worst_margin_m": min(margins) if margins else None,
            "violations_avoidable": sum(o["margin_m"] < 0.0 for o in avoidable),
            "obstacles_unavoidable": sum(o["bound_m"] is not None and o["bound_m"] < o["r_obs_m"]
                                         for r in rs for o in r["obstacles"]),
            "solve_ms_p99_median": float(np.median(solve)) if solve else None,
            "loop_overhead_ms_p99_median": float(np.median(over)) if over else None,
        }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m companion.report", description=__doc__)
    p.add_argument("--json", action="store_true", help="print one JSON object only")
    p.add_argument("--seeds", default="1", help="comma-separated simulator seeds (default 1)")
    p.add_argument("--px4-preset", default="px4_sih",
                   help="simulator vehicle for the PX4-like rows ('' to skip)")
    p.add_argument("--only", default="", help="comma-separated scenario names to fly")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    seeds = tuple(int(s) for s in args.seeds.split(",") if s)
    todo = cases(seeds, args.px4_preset or None)
    if args.only:
        keep = set(args.only.split(","))
        todo = [c for c in todo if Path(c.scenario).stem in keep]
    from companion.controller import Controller
    planner = Controller(CompanionConfig()).planner  # built once, shared (reset per flight)
    rows = []
    priors: dict[tuple[str, float, int], dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i, case in enumerate(todo):
            prior = None
            if case.variant == "new":
                key = (case.vehicle, case.latency_ms, case.seed)
                if key not in priors:
                    priors[key] = identification_flight(*key, Path(tmp) / f"id{i}", planner)
                prior = priors[key]
            rows.append(fly_case(case, Path(tmp) / str(i), planner, prior))
            logger.info("%d/%d %s", i + 1, len(todo), case)
    result = {"summary": summarise(rows), "rows": rows,
              "priors": [{"vehicle": k[0], "latency_ms": k[1], "seed": k[2], **v}
                         for k, v in priors.items()]}
    if args.json:
        sys.stdout.write(json.dumps(result) + "\n")
    else:
        sys.stdout.write(markdown(rows) + "\n\n" + json.dumps(result["summary"], indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
