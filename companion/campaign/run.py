"""Fly one campaign run through the lockstep stack (``companion.demo.fly``) into a row.

The planner is built once per process and shared by its runs (``Controller`` resets it).
A run that raises becomes a row with ``failure`` set; the process-level guards (wall-time
limit, crashes) are the pool's (``companion.campaign.pool``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion import config as cfgmod
from companion.campaign.draw import RunDraw, draw_run, to_toml
from companion.campaign.spec import CampaignSpec
from companion.config import CompanionConfig

logger = logging.getLogger(__name__)

VARIANTS = ("nmpc", "nmpc-static", "apf", "hover")
VEHICLE_COLUMNS = ("hover_throttle", "thrust_exponent", "tau_roll_s", "tau_pitch_s",
                   "gain_roll", "gain_pitch", "tau_thrust_s", "command_latency_ms",
                   "pos_noise_m", "vel_noise_m_s", "att_noise_rad")
_PLANNERS: dict[Any, Any] = {}  # this process's planners, by planner config


@dataclass(frozen=True)
class RunTask:
    """One run: (spec, seed) and what flies it. ``keep_dir`` keeps the flight log, the
    simulator's truth log and the run's files there (replay, worst-case figures)."""

    spec: CampaignSpec
    seed: int
    variant: str = "nmpc"
    keep_dir: str | None = None


def variant_problem(name: str) -> str | None:
    """Why ``name`` cannot fly in this build, or None."""
    if name not in VARIANTS:
        return f"unknown planner {name!r}; known: {', '.join(VARIANTS)}"
    fields = {f.name for f in dataclasses.fields(CompanionConfig)}
    if "variant" not in fields and name != "nmpc":
        return (f"{name}: CompanionConfig has no 'variant' field in this build, so only "
                "nmpc can fly")
    return None


def companion_config(draw: RunDraw, variant: str, spec_companion: str = "{}"
                     ) -> CompanionConfig:
    cfg = cfgmod.from_mapping(json.loads(spec_companion))
    if draw.waypoints_ned_m:
        cfg = cfgmod.replace(cfg, mission={"waypoints_ned_m": draw.waypoints_ned_m})
    if "variant" in {f.name for f in dataclasses.fields(CompanionConfig)}:
        cfg = cfgmod.replace(cfg, variant=variant)
    elif variant != "nmpc":
        raise ValueError(variant_problem(variant))
    return cfg


def shared_planner(cfg: CompanionConfig | None = None) -> Any:
    """This process's planner for ``cfg``'s planner settings (default: the defaults'),
    built at the first call with them: runs whose spec sets planner fields fly those."""
    from companion.controller import planner_config
    from planner import Planner

    pcfg = planner_config(cfg if cfg is not None else CompanionConfig())
    if pcfg not in _PLANNERS:
        _PLANNERS[pcfg] = Planner(pcfg)
    return _PLANNERS[pcfg]


def draw_columns(spec: CampaignSpec, draw: RunDraw, variant: str) -> dict[str, Any]:
    """The row's key and drawn parameters (also filled for a run that broke)."""
    obs = draw.obstacles
    tta = [o.time_to_arrival_s for o in obs if o.time_to_arrival_s is not None]
    speed = [o.rel_speed_m_s for o in obs if o.rel_speed_m_s is not None]
    av = draw.avoidability
    v = draw.vehicle
    row: dict[str, Any] = {
        "spec_hash": spec.hash, "seed": draw.seed, "variant": variant, "family": draw.family,
        "n_obstacles": len(obs), "avoidable": av.avoidable,
        "avoid_need_m": av.need_m, "avoid_reach_m": _finite_or_none(av.reach_m),
        "avoid_slack_m": _finite_or_none(av.slack_m),
        "time_to_arrival_s": min(tta) if tta else None,
        "rel_speed_m_s": max(speed) if speed else None,
        "miss_m": min(o.miss_m for o in obs) if obs else None,
        "vehicle_preset": draw.vehicle_preset,
        **{f"v_{k}": float(v[k]) for k in VEHICLE_COLUMNS},
        **{f"v_drag_{a}_per_s": float(d) for a, d in zip("xyz", v["drag_per_s"], strict=True)},
        **{"link_" + k.replace(".", "_").replace("to_vehicle", "to").replace(
            "from_vehicle", "from"): val for k, val in draw.link.items()},
        **{f"trk_{k}": val for k, val in draw.tracking.items()},
        "obs_id": [o.id for o in obs], "obs_kind": [o.kind for o in obs],
        "obs_r_obs_m": [o.r_obs_m for o in obs], "obs_miss_m": [o.miss_m for o in obs],
        "obs_time_to_arrival_s": [o.time_to_arrival_s for o in obs],
        "obs_rel_speed_m_s": [o.rel_speed_m_s for o in obs],
        "params_json": json.dumps(draw.params, sort_keys=True),
    }
    return row


def _finite_or_none(v: float) -> float | None:
    return v if np.isfinite(v) else None


def failure_row(task: RunTask, reason: str, wall_time_s: float | None = None) -> dict[str, Any]:
    """A row for a run that did not fly to its end."""
    try:
        row = draw_columns(task.spec, draw_run(task.spec, task.seed), task.variant)
    except Exception as exc:  # the draw itself broke: keep the key
        row = {"spec_hash": task.spec.hash, "seed": task.seed, "variant": task.variant,
               "params_json": json.dumps({"draw_error": str(exc)})}
    row.update(failure=reason, wall_time_s=wall_time_s)
    return row


def _transition_times(transitions: list[dict[str, Any]]) -> dict[str, float]:
    return {t["to"]: t["monotonic_s"] for t in transitions}


def outcome_columns(summary: dict[str, Any], log_path: Path, deadline_ms: float,
                    t_start: float, t_flown: float) -> dict[str, Any]:
    """What the flight did: distances against r_obs, solves, safety, timings."""
    from companion import flightlog
    from companion.safety import FlightState

    obstacles = summary["obstacles"]
    dists = [o["min_distance_m"] for o in obstacles]
    margins = [d - o["r_obs_m"] for d, o in zip(dists, obstacles, strict=True)
               if d is not None]
    worst = int(np.argmin(margins)) if margins else None
    meta = json.loads(log_path.with_suffix(log_path.suffix + ".json").read_text())
    transitions = meta.get("transitions", [])
    data = flightlog.load(log_path)
    off = data[data["safety_state"] == int(FlightState.OFFBOARD)] if data.size > 1 else data
    solve = off["solve_ms"][np.isfinite(off["solve_ms"])] if off.size else np.array([])
    at = _transition_times(transitions)
    s = summary["solve_ms"]
    sim = summary.get("sim", {})
    return {
        "obs_min_distance_m": dists,
        "min_margin_m": margins[worst] if worst is not None else None,
        "min_distance_m": dists[worst] if worst is not None else None,
        "worst_obstacle_id": obstacles[worst]["id"] if worst is not None else None,
        "radius_violations": int(summary["radius_violations"]),
        "collisions": int(summary["collisions"]),
        "violated": int(summary["radius_violations"]) > 0,
        "collided": int(summary["collisions"]) > 0,
        "solve_ms_median": s["median"], "solve_ms_p99": s["p99"], "solve_ms_max": s["max"],
        "deadline_misses": int(np.sum(solve > deadline_ms)),
        "flagged_plans": int(np.sum(off["plan_status"] != 0)) if off.size else 0,
        "safety_transitions": json.dumps([f"{t['from']}>{t['to']}: {t['reason']}"
                                          for t in transitions]),
        "failsafe": any(t["to"] in ("FAILSAFE", "PREEMPTED") for t in transitions),
        "end_reason": summary.get("end"),
        "lockstep_timeouts": int(sim.get("lockstep_timeouts", 0)),
        "sim_time_s": summary.get("sim_time_s"), "cycles": int(summary.get("cycles", 0)),
        "connect_s": _span(t_start, at.get("STREAMING")),
        "stream_s": _span(at.get("STREAMING"), at.get("OFFBOARD")),
        "flight_s": _span(at.get("OFFBOARD"), at.get("STOPPED")),
        "teardown_s": _span(at.get("STOPPED"), t_flown),
    }


def _span(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else round(b - a, 4)


def fly_task(task: RunTask) -> dict[str, Any]:
    """Fly one run; returns its row (``failure`` set when it broke)."""
    from companion.demo import fly, load_scenario
    from companion.sim_process import forked_sim

    t0 = time.monotonic()
    draw = draw_run(task.spec, task.seed)
    row = draw_columns(task.spec, draw, task.variant)
    out = Path(task.keep_dir) if task.keep_dir else Path(tempfile.mkdtemp(prefix="campaign-"))
    try:
        out.mkdir(parents=True, exist_ok=True)
        scen_path = out / "scenario.toml"
        scen_path.write_text(to_toml(draw.scenario), encoding="utf-8")
        veh_path = out / "vehicle.toml"
        veh_path.write_text(to_toml(draw.vehicle), encoding="utf-8")
        cfg = companion_config(draw, task.variant, task.spec.companion)
        limit = task.spec.wall_limit_s
        sim_args = ("--vehicle", str(veh_path), "--max-wall-s", repr(limit), *draw.sim_args)
        if task.keep_dir:
            sim_args += ("--log", str(out / "truth.csv"))
        planner = shared_planner(cfg)
        t_fly = time.monotonic()
        summary = fly(load_scenario(str(scen_path)), cfg, out_dir=out, seed=task.seed,
                      sim_args=sim_args, planner=planner, wall_limit_s=limit,
                      launch_sim=forked_sim)  # without the simulator's imports per run
        t_flown = time.monotonic()
        row["setup_s"] = round(t_fly - t0, 4)
        row.update(outcome_columns(summary, Path(summary["log"]), planner.cfg.deadline_ms,
                                   t_fly, t_flown))
        row["failure"] = None
    except Exception as exc:
        logger.exception("run %s/%d broke", task.variant, task.seed)
        row["failure"] = f"{type(exc).__name__}: {exc}"[:2000]
    finally:
        if not task.keep_dir:
            shutil.rmtree(out, ignore_errors=True)
    row["wall_time_s"] = round(time.monotonic() - t0, 3)
    return row
