"""Campaign figures (matplotlib, Agg): margin distribution, rate against time to arrival,
paths of the worst runs (from their re-flown logs)."""

from __future__ import annotations

import itertools
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from companion.campaign.summary import TTA_EDGES_S, wilson
from companion.plots import new_figure, save_figure

logger = logging.getLogger(__name__)


def margin_distribution(rows: Sequence[dict[str, Any]], variants: Sequence[str],
                        path: Path) -> Path:
    """Histogram of each run's smallest distance minus r_obs, per variant."""
    fig, ax = new_figure((7, 4), margins=None)
    vals = {v: [r["min_margin_m"] for r in rows if r["variant"] == v
                and r["failure"] is None and r["min_margin_m"] is not None] for v in variants}
    every = [x for xs in vals.values() for x in xs]
    bins = np.linspace(min([*every, -0.1]), max([*every, 0.5]), 40)
    for v, xs in vals.items():
        if xs:
            ax.hist(xs, bins=bins, histtype="step", linewidth=1.5, label=f"{v} (n={len(xs)})")
    ax.axvline(0.0, color="k", linestyle="--", linewidth=1)
    ax.set_xlabel("min distance - r_obs (m); < 0 is inside r_obs")
    ax.set_ylabel("runs")
    ax.set_title("Closest approach per run")
    ax.legend()
    return save_figure(fig, path)


def rate_vs_tta(rows: Sequence[dict[str, Any]], variants: Sequence[str], path: Path) -> Path:
    """Violation rate per time-to-arrival bin with 95% Wilson intervals."""
    fig, ax = new_figure((7, 4), margins=None)
    edges = TTA_EDGES_S
    for i, v in enumerate(variants):
        xs, ys, lo, hi = [], [], [], []
        for a, b in itertools.pairwise(edges):
            sel = [r for r in rows if r["variant"] == v and r["failure"] is None
                   and r["time_to_arrival_s"] is not None and a <= r["time_to_arrival_s"] < b]
            if not sel:
                continue
            k = sum(1 for r in sel if r["violated"])
            ci = wilson(k, len(sel))
            assert ci is not None
            xs.append(np.mean([r["time_to_arrival_s"] for r in sel]) + 0.01 * i)
            ys.append(k / len(sel))
            lo.append(k / len(sel) - ci[0])
            hi.append(ci[1] - k / len(sel))
        if xs:
            ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=v)
    ax.set_xlabel("time to arrival (s, release to closest approach)")
    ax.set_ylabel("runs inside r_obs (rate)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("Violation rate against time to arrival (95% Wilson)")
    ax.legend()
    return save_figure(fig, path)


def worst_paths(runs: Sequence[tuple[dict[str, Any], Path]], path: Path) -> Path | None:
    """Top view and distance over time of re-flown runs (``runs``: row, its folder with
    the simulator's truth.csv)."""
    runs = [(r, d) for r, d in runs if (d / "truth.csv").is_file()]
    if not runs:
        return None
    from matplotlib.patches import Circle

    fig, axes = new_figure((4.2 * len(runs), 7.5), 2, len(runs), margins=None, squeeze=False)
    for col, (row, folder) in enumerate(runs):
        data = np.genfromtxt(folder / "truth.csv", delimiter=",", names=True, dtype=None,
                             encoding="utf-8")
        top, dist = axes[0, col], axes[1, col]
        pn, pe = data["x_ned_m"], data["y_ned_m"]
        top.plot(pe, pn, "b-", label="vehicle")
        pos = np.stack([data["x_ned_m"], data["y_ned_m"], data["z_ned_m"]], axis=1)
        for oid, r_obs in zip(row["obs_id"], row["obs_r_obs_m"], strict=True):
            o = np.stack([data[f"obs{oid}_{a}_ned_m"] for a in "xyz"], axis=1)
            d = np.linalg.norm(o - pos, axis=1)
            k = int(np.argmin(d))
            top.plot(o[:, 1], o[:, 0], "-", alpha=0.7, label=f"obstacle {oid}")
            top.add_patch(Circle((o[k, 1], o[k, 0]), r_obs, fill=False, color="r",
                                     linestyle="--"))
            top.plot(pe[k], pn[k], "ko", markersize=4)
            dist.plot(data["t_s"], d, label=f"obstacle {oid}")
            dist.axhline(r_obs, color="r", linestyle="--", linewidth=0.8)
        top.set_aspect("equal", adjustable="box")
        top.set_xlim(-3, 3)
        top.set_ylim(-3, 3)
        top.set_xlabel("east (m)")
        top.set_ylabel("north (m)")
        top.set_title(f"{row['variant']} seed {row['seed']} ({row['family']})\n"
                      f"margin {row['min_margin_m']:+.3f} m", fontsize=9)
        top.legend(fontsize=7)
        dist.set_ylim(0, 3)
        dist.set_xlabel("sim time (s)")
        dist.set_ylabel("distance (m); r_obs dashed")
    save_figure(fig, path, dpi=100)
    return path
