"""Campaign statistics: violation rates with Wilson intervals, worst cases, rates per bin.

A run "violates" when the vehicle came inside r_obs of any obstacle (the simulator's
ground truth) at least once. Rates are over the runs that flew to their end; runs that
broke (timeout, crash, error) are counted and listed apart, never as safe or unsafe.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

Z95 = 1.959963984540054
TTA_EDGES_S = (0.0, 0.8, 1.0, 1.2, 1.4, 1.6, 2.5, math.inf)
SPEED_EDGES_M_S = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0, math.inf)
WORST_N = 5


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float] | None:
    """Wilson score interval of k successes in n trials (None for n = 0)."""
    if n == 0:
        return None
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (0.0 if k == 0 else max(0.0, centre - half), 1.0 if k == n else min(1.0, centre + half))


def _rate(rows: Sequence[dict[str, Any]], key: str = "violated") -> dict[str, Any]:
    n = len(rows)
    k = sum(1 for r in rows if r[key])
    ci = wilson(k, n)
    return {"runs": n, "count": k, "rate": None if n == 0 else round(k / n, 6),
            "ci95": None if ci is None else [round(ci[0], 6), round(ci[1], 6)]}


def _bins(rows: Sequence[dict[str, Any]], key: str, edges: Sequence[float]
          ) -> list[dict[str, Any]]:
    out = []
    for lo, hi in itertools.pairwise(edges):
        sel = [r for r in rows if r[key] is not None and lo <= r[key] < hi]
        if sel:
            out.append({"bin": [lo, None if math.isinf(hi) else hi], **_rate(sel)})
    return out


def _worst(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    ranked = sorted((r for r in rows if r["min_margin_m"] is not None),
                    key=lambda r: (r["min_margin_m"], r["seed"]))
    return [{"seed": r["seed"], "family": r["family"], "min_margin_m": round(r["min_margin_m"], 4),
             "min_distance_m": r["min_distance_m"], "obstacle_id": r["worst_obstacle_id"],
             "r_obs_m": _r_obs(r), "time_to_arrival_s": r["time_to_arrival_s"],
             "rel_speed_m_s": r["rel_speed_m_s"], "avoidable": r["avoidable"],
             "collisions": r["collisions"]} for r in ranked[:WORST_N]]


def _r_obs(r: dict[str, Any]) -> float | None:
    ids, radii = r.get("obs_id") or [], r.get("obs_r_obs_m") or []
    return dict(zip(ids, radii, strict=False)).get(r["worst_obstacle_id"])


def _pct(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"min": None, "p01": None, "p05": None, "median": None}
    a = np.asarray(values, dtype=float)
    return {"min": round(float(a.min()), 4), "p01": round(float(np.percentile(a, 1)), 4),
            "p05": round(float(np.percentile(a, 5)), 4),
            "median": round(float(np.median(a)), 4)}


def variant_summary(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    flown = [r for r in rows if r["failure"] is None]
    broken = [r for r in rows if r["failure"] is not None]
    avoidable = [r for r in flown if r["avoidable"]]
    p99 = [r["solve_ms_p99"] for r in flown if r["solve_ms_p99"] is not None]
    smax = [r["solve_ms_max"] for r in flown if r["solve_ms_max"] is not None]
    fams = sorted({r["family"] for r in flown})
    return {
        "runs": len(rows), "flown": len(flown), "failed": len(broken),
        "failures": [{"seed": r["seed"], "reason": r["failure"]} for r in broken[:20]],
        "violations_all": _rate(flown),
        "violations_avoidable": _rate(avoidable),
        "collisions_all": _rate(flown, "collided"),
        "collisions_avoidable": _rate(avoidable, "collided"),
        "unavoidable_runs": len(flown) - len(avoidable),
        "violating_seeds": sorted(r["seed"] for r in flown if r["violated"])[:50],
        "min_margin_m": _pct([r["min_margin_m"] for r in flown if r["min_margin_m"] is not None]),
        "worst": _worst(flown),
        "by_time_to_arrival_s": _bins(flown, "time_to_arrival_s", TTA_EDGES_S),
        "by_rel_speed_m_s": _bins(flown, "rel_speed_m_s", SPEED_EDGES_M_S),
        "by_family": {f: _rate([r for r in flown if r["family"] == f]) for f in fams},
        "solve_ms": {"p99_median": round(float(np.median(p99)), 3) if p99 else None,
                     "max": round(float(max(smax)), 3) if smax else None},
        "deadline_misses": int(sum(r["deadline_misses"] or 0 for r in flown)),
        "failsafe_runs": int(sum(1 for r in flown if r["failsafe"])),
        "lockstep_timeouts": int(sum(r["lockstep_timeouts"] or 0 for r in flown)),
        "wall_time_s_median": round(float(np.median([r["wall_time_s"] for r in flown])), 3)
        if flown else None,
    }


def paired(rows: Sequence[dict[str, Any]], a: str, b: str) -> dict[str, Any]:
    """On the seeds both variants flew: where only one of them violated r_obs."""
    va = {r["seed"]: r["violated"] for r in rows if r["variant"] == a and r["failure"] is None}
    vb = {r["seed"]: r["violated"] for r in rows if r["variant"] == b and r["failure"] is None}
    common = sorted(set(va) & set(vb))
    return {"seeds": len(common),
            f"only_{a}": sorted(s for s in common if va[s] and not vb[s])[:50],
            f"only_{b}": sorted(s for s in common if vb[s] and not va[s])[:50],
            "both": sum(1 for s in common if va[s] and vb[s])}


def summarise(rows: Sequence[dict[str, Any]], *, spec_name: str, spec_hash: str,
              variants: Sequence[str]) -> dict[str, Any]:
    """The campaign's JSON summary (``variants`` in the order asked)."""
    present = [v for v in variants if any(r["variant"] == v for r in rows)]
    present += sorted({r["variant"] for r in rows} - set(present))
    out: dict[str, Any] = {
        "spec": spec_name, "spec_hash": spec_hash,
        "seeds": len({r["seed"] for r in rows}),
        "variants": {v: variant_summary([r for r in rows if r["variant"] == v])
                     for v in present},
    }
    if "nmpc" in present and len(present) > 1:
        out["paired_with_nmpc"] = {v: paired(rows, "nmpc", v) for v in present if v != "nmpc"}
    return out
