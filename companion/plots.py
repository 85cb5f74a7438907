"""PNG figures of a flight log, like the paper's: paths, distances, solve time, e_traj; and
the attitude command against the response (ringing, delay, identified model)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from companion.flightlog import CLASS_NAMES, load
from companion.metrics import RINGING_CUT_HZ, ringing_std_rad
from companion.safety import FlightState

logger = logging.getLogger(__name__)


def _slots(data: np.ndarray) -> list[int]:
    names = data.dtype.names or ()
    return sorted({int(n[3:n.index("_")]) for n in names if n.startswith("obs") and
                   n.endswith("_id")})


def _avoidance_start(data: np.ndarray, k: int, radius: float) -> int | None:
    """First cycle where the predicted path of slot k comes within its clearance of the UAV."""
    names = data.dtype.names or ()
    steps = sorted({int(n.split("_p")[1].split("_")[0]) for n in names
                    if n.startswith(f"obs{k}_p") and n.endswith("_n_m")})
    pos = np.stack([data["pos_n_m"], data["pos_e_m"], data["pos_d_m"]], axis=1)
    for i in range(len(data)):
        for j in steps:
            p = np.array([data[f"obs{k}_p{j}_{a}_m"][i] for a in "ned"])
            if np.all(np.isfinite(p)) and np.linalg.norm(p - pos[i]) < radius + 0.2:
                return i
    return None


def plot_log(log_path: Path, out_dir: Path) -> list[Path]:
    """Write paths.png, distances.png, solve_time.png, e_traj.png, attitude.png; return
    their paths."""
    data = load(log_path)
    if data.size < 2 or data.dtype.names is None or "time_s" not in data.dtype.names:
        raise ValueError(f"{log_path}: not a flight log with at least two rows")
    out_dir.mkdir(parents=True, exist_ok=True)
    meta_path = log_path.with_suffix(log_path.suffix + ".json")
    title = json.loads(meta_path.read_text()).get("scenario", "") if meta_path.is_file() else ""
    t = data["time_s"] - data["time_s"][0]
    slots = [k for k in _slots(data) if np.any(data[f"obs{k}_id"] >= 0)]
    written: list[Path] = []

    fig, axes = new_figure((11, 4.5), 1, 2, margins=(0.06, 0.99, 0.11, 0.91, 0.2, 0.2))
    for ax, (a, b, la, lb) in zip(axes, (("pos_e_m", "pos_n_m", "east (m)", "north (m)"),
                                         ("pos_n_m", "pos_d_m", "north (m)", "up (m)")),
                                  strict=True):
        sign = -1.0 if b == "pos_d_m" else 1.0
        ax.plot(data[a], sign * data[b], "k-", lw=2, label="UAV")
        for k in slots:
            oa, ob = a.replace("pos", f"obs{k}"), b.replace("pos", f"obs{k}")
            m = data[f"obs{k}_id"] >= 0
            oid = int(np.max(data[f"obs{k}_id"]))
            ax.plot(data[oa][m], sign * data[ob][m], "-", label=f"obstacle {oid}")
            i0 = _avoidance_start(data, k, float(np.nanmax(data[f"obs{k}_radius_m"])))
            if i0 is not None:
                names = [n for n in data.dtype.names if n.startswith(f"obs{k}_p")
                         and n.endswith("_n_m")]
                pa = [data[n.replace("_n_m", "_" + a[4:])][i0] for n in names]
                pb = [data[n.replace("_n_m", "_" + b[4:])][i0] for n in names]
                ax.plot(pa, sign * np.asarray(pb), "--o", ms=3,
                        label=f"prediction of {oid} at t={t[i0]:.2f} s")
        ax.set_xlabel(la)
        ax.set_ylabel(lb)
        ax.axis("equal")
        ax.grid(True)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"paths {title}")
    written.append(save_figure(fig, out_dir / "paths.png"))

    fig, ax = new_figure((8, 4))
    for k in slots:
        m = data[f"obs{k}_id"] >= 0
        oid = int(np.max(data[f"obs{k}_id"]))
        ax.plot(t[m], data[f"obs{k}_distance_m"][m], label=f"distance to {oid}")
        ax.axhline(float(np.nanmax(data[f"obs{k}_radius_m"])), ls="--", lw=1,
                   color=ax.lines[-1].get_color(), label=f"r_obs {oid}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance (m)")
    ax.grid(True)
    if slots:
        ax.legend(fontsize=8)
    written.append(save_figure(fig, out_dir / "distances.png"))

    fig, ax = new_figure((8, 4))
    ax.plot(t, data["solve_ms"], ".-", lw=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("solve time (ms)")
    ax.grid(True)
    written.append(save_figure(fig, out_dir / "solve_time.png"))

    fig, ax = new_figure((8, 4))
    for k in slots:
        oid = int(np.max(data[f"obs{k}_id"]))
        for c in CLASS_NAMES:
            ax.semilogy(t, data[f"obs{k}_e_{c}"], label=f"{oid} {c}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("e_traj")
    ax.grid(True)
    if slots:
        ax.legend(fontsize=7)
    written.append(save_figure(fig, out_dir / "e_traj.png"))
    written.append(_attitude_figure(data, t, out_dir))
    return written


def _attitude_figure(data: np.ndarray, t: np.ndarray, out_dir: Path) -> Path:
    """Commanded against measured roll and pitch in OFFBOARD, with the command's ringing
    (std above RINGING_CUT_HZ) and the delay and model the planner flew."""
    off = data["safety_state"] == int(FlightState.OFFBOARD)
    fig, axes = new_figure((9, 7.5), 3, 1, margins=(0.09, 0.98, 0.07, 0.96, 0.2, 0.3),
                           sharex=True)
    for ax, (cmd, meas, name) in zip(axes[:2], (("cmd_roll_rad", "roll_rad", "roll"),
                                                ("cmd_pitch_rad", "pitch_rad", "pitch")),
                                     strict=True):
        ax.plot(t, data[cmd], "-", lw=1, label=f"commanded {name}")
        ax.plot(t, data[meas], "-", lw=1, label=f"measured {name}")
        ring = (ringing_std_rad(t[off], data[cmd][off], RINGING_CUT_HZ).std_rad
                if off.sum() > 8 else float("nan"))
        ax.set_ylabel(f"{name} (rad, NED)")
        ax.set_title(f"commanded {name}: std above {RINGING_CUT_HZ} Hz in OFFBOARD "
                     f"{ring:.4f} rad", fontsize=9)
        ax.grid(True)
        ax.legend(fontsize=7, loc="upper right")
    ax = axes[2]
    ax.plot(t, data["delay_ms"], label="delay compensated (ms)")
    ax.plot(t, 1000.0 * data["tau_phi_s"], label="tau_phi (ms)")
    ax.plot(t, 1000.0 * data["tau_theta_s"], label="tau_theta (ms)")
    ax.plot(t, 1000.0 * data["tracking_margin_m"], label="tracking margin (mm)")
    ax.set_xlabel("time (s)")
    ax.grid(True)
    ax.legend(fontsize=7, loc="upper right")
    return save_figure(fig, out_dir / "attitude.png")


# left, right, bottom, top, wspace, hspace (figure fractions): set, not computed per
# figure (tight_layout draws every figure twice: a quarter of the plotting time here)
DEFAULT_MARGINS = (0.09, 0.98, 0.12, 0.95, 0.2, 0.2)
PNG_COMPRESS_LEVEL = 1  # zlib level: files about 7 % larger, a figure about 8 % faster


def new_figure(size_in: tuple[float, float], rows: int = 1, cols: int = 1, *,
               margins: tuple[float, ...] | None = DEFAULT_MARGINS, **kw: Any
               ) -> tuple[Any, Any]:
    """A matplotlib Figure on the Agg canvas (no pyplot, no global state) and its axes
    (``Figure.subplots``). ``margins`` None: laid out tight at save time instead."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=size_in)
    axes = fig.subplots(rows, cols, **kw)
    if margins is not None:
        left, right, bottom, top, wspace, hspace = margins
        fig.subplots_adjust(left=left, right=right, bottom=bottom, top=top, wspace=wspace,
                            hspace=hspace)
    else:
        fig.set_layout_engine("tight")
    return fig, axes


def save_figure(fig: Any, path: Path, dpi: int = 110) -> Path:
    """Write a figure of new_figure as PNG; its path."""
    fig.savefig(path, dpi=dpi, pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})
    logger.info("wrote %s", path)
    return path
