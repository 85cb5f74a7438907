"""Obstacle samples from a tracking system: checks, clock mapping and the queue.

Not thread-safe on its own: AutopilotClient calls it under its lock.
"""

from __future__ import annotations

import logging
import math
from collections import deque

import numpy as np

from . import frames
from .records import ObstacleMeasurement

logger = logging.getLogger(__name__)

OBSTACLE_COMPONENT = 25  # DESIGN's tracks component
FUTURE_TOLERANCE_S = 0.5  # a sample stamped further ahead of the vehicle's clock is refused
TRACKER_CLOCK_STEP_S = 1.0  # a foreign tracker's clock going back this far: it restarted
MAX_SAMPLE_RATE_HZ = 120.0  # per id: samples closer together are coalesced (dropped, counted)


class ObstacleIntake:
    """Checks each sample and queues it on the vehicle's clock.

    ``tracks_clock`` "vehicle": stamps are already on the autopilot's clock; "foreign": each
    obstacle system gets an offset (smallest receipt on the vehicle clock minus stamp),
    learnt again when that system's clock goes back. A sample closer on the vehicle clock to
    the id's last queued one than 1 / ``max_rate_hz`` is coalesced: dropped, so a flood
    costs the tracker at most that rate per id (0: no limit). ``counts`` is the client's
    counter table (obstacles, obstacles_dropped, obstacles_wrong_component, obstacles_future,
    obstacles_coalesced, ignored_messages).
    """

    def __init__(self, *, queue_len: int, component: int, tracks_clock: str,
                 counts: dict[str, int], max_rate_hz: float = MAX_SAMPLE_RATE_HZ) -> None:
        if isinstance(max_rate_hz, bool) or not isinstance(max_rate_hz, int | float) \
                or not 0.0 <= max_rate_hz < math.inf:
            raise ValueError(f"max_rate_hz: must be a number >= 0, got {max_rate_hz!r}")
        self._min_interval_s = 1.0 / max_rate_hz if max_rate_hz > 0.0 else 0.0
        self._last_queued_s: dict[int, float] = {}
        self._queue: deque[ObstacleMeasurement] = deque(maxlen=queue_len)
        self._component = component
        self._tracks_clock = tracks_clock
        self._counts = counts
        self._offsets_s: dict[int, float] = {}
        self._last_stamp_s: dict[int, float] = {}

    def accept(self, sysid: int, component: int, stamp_s: float, pos_ned_m: np.ndarray,
               recv_monotonic_s: float, vehicle_now_s: float | None, *,
               from_tracks_link: bool) -> bool:
        """Queue one sample; False (counted) when it is refused."""
        if not np.all(np.isfinite(pos_ned_m)):
            self._counts["ignored_messages"] += 1
            return False
        if component != self._component:
            self._counts["obstacles_wrong_component"] += 1
            return False
        t_vehicle_s = stamp_s
        if from_tracks_link and self._tracks_clock == "foreign":
            if vehicle_now_s is None:
                self._counts["ignored_messages"] += 1
                return False
            last = self._last_stamp_s.get(sysid)
            if last is not None and stamp_s < last - TRACKER_CLOCK_STEP_S:
                self._offsets_s.pop(sysid, None)
                self._last_queued_s.pop(sysid, None)  # a new clock: nothing to coalesce with
                logger.warning("obstacle %d: tracker clock went back; offset re-learnt", sysid)
            self._last_stamp_s[sysid] = stamp_s
            offset = min(self._offsets_s.get(sysid, math.inf), vehicle_now_s - stamp_s)
            self._offsets_s[sysid] = offset
            t_vehicle_s = stamp_s + offset
        elif vehicle_now_s is not None and t_vehicle_s > vehicle_now_s + FUTURE_TOLERANCE_S:
            self._counts["obstacles_future"] += 1
            return False
        last = self._last_queued_s.get(sysid)
        if last is not None and 0.0 <= t_vehicle_s - last < self._min_interval_s:
            self._counts["obstacles_coalesced"] += 1
            return False
        self._last_queued_s[sysid] = t_vehicle_s
        if len(self._queue) == self._queue.maxlen:
            self._counts["obstacles_dropped"] += 1
        self._queue.append(ObstacleMeasurement(
            obstacle_id=sysid, stamp_s=stamp_s, pos_nwu_m=frames.ned_to_nwu(pos_ned_m),
            recv_monotonic_s=recv_monotonic_s, t_vehicle_s=t_vehicle_s,
            from_tracks_link=from_tracks_link))
        self._counts["obstacles"] += 1
        return True

    def pending(self) -> bool:
        """Whether samples wait in the queue."""
        return bool(self._queue)

    def drain(self) -> list[ObstacleMeasurement]:
        """Every queued sample, oldest first; the queue is empty after."""
        out = list(self._queue)
        self._queue.clear()
        return out
