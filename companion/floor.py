"""The floor as one more sphere for the planner: keep the vehicle above a minimum altitude.

The NMPC of the paper has no floor, and on escaping a throw it may dive into the ground
(a vehicle at 1 m has little room below). The floor becomes a sphere of radius
FLOOR_SPHERE_RADIUS_M whose top is the minimum altitude under each predicted position, so
every back-end and variant keeps it with the obstacles' soft constraint and slack. It takes
a planner slot only when the last plan came near it. Pure: no I/O.
"""

from __future__ import annotations

import numpy as np

FLOOR_SPHERE_RADIUS_M = 100.0  # flat to 5 mm over +-1 m of horizontal motion in a cycle
FLOOR_ENGAGE_M = 0.5  # the floor takes a slot once the last plan came this close to it


def floor_slot(min_altitude_m: float, pos_nwu_m: np.ndarray, last_plan_nwu_m: np.ndarray | None,
               n1: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Centres (n1, 3) and clearances (n1,) of the floor sphere, or None while far from it.

    ``last_plan_nwu_m``: the previous plan's positions (any length >= 1), shifted one step
    to this cycle's horizon; None: the vehicle's position over the whole horizon.
    """
    if last_plan_nwu_m is None or len(last_plan_nwu_m) < 2:
        path = np.repeat(np.asarray(pos_nwu_m, dtype=float)[None, :3], n1, axis=0)
    else:
        shifted = np.asarray(last_plan_nwu_m, dtype=float)[1:, :3]
        pad = np.repeat(shifted[-1:], max(0, n1 - len(shifted)), axis=0)
        path = np.vstack([shifted, pad])[:n1]
    lowest = min(float(path[:, 2].min()), float(pos_nwu_m[2]))
    if not np.isfinite(lowest) or lowest > min_altitude_m + FLOOR_ENGAGE_M:
        return None
    centres = path.copy()
    centres[:, 2] = min_altitude_m - FLOOR_SPHERE_RADIUS_M
    return centres, np.full(n1, FLOOR_SPHERE_RADIUS_M)
