"""Tracker: obstacle tracks by id; ``update(measurement)`` and ``predict(t_s)``."""

from __future__ import annotations

import logging
import math
from collections import Counter
from numbers import Integral, Real

import numpy as np

from perception.config import TrackerConfig
from perception.kfmath import ModelCache
from perception.records import Measurement, ObstaclePrediction, TrackerStats, UpdateResult
from perception.track import Track

logger = logging.getLogger(__name__)

_MAX_ABS_POS_M = 1.0e5  # beyond this a coordinate is garbage, not an obstacle


class Tracker:
    """Kalman-filter obstacle tracks with trajectory class selection (paper sec. II-E).

    Time is the measurement clock (seconds). Bad samples are refused with a reason and
    counted; nothing raises to the caller from ``update``.

    Not thread-safe: ``update`` (one call per sample as it arrives, ~30 us), ``expire``,
    ``set_focus`` and ``predict`` (once per cycle, ~30 us per track) change or read the
    same tracks, so a caller feeding samples from a reader thread and predicting from the
    cycle thread must hold one lock around every call.
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config if config is not None else TrackerConfig()
        self._cache = ModelCache(self.config)
        self._tracks: dict[int, Track] = {}
        self._rejected: Counter[str] = Counter()
        self._accepted = 0
        self._gated = 0
        self._reinit = 0
        self._expired = 0
        self._onsets = 0
        self._created = 0
        self._evicted = 0
        self._focus: np.ndarray | None = None
        # each track's distance from the focus, computed once per focus and kept up to date
        # as tracks come and go (not as they move within a cycle): a flood of new ids costs
        # one distance and one max over floats per sample
        self._focus_m: dict[int, float] | None = None

    # ------------------------------------------------------------------ step methods

    def set_focus(self, pos_m: np.ndarray | None) -> None:
        """The point tracks threaten (the vehicle); when the tracker is full, a new track
        nearer to it than the farthest track takes that one's place. None: first come."""
        self._focus = None if pos_m is None else np.asarray(pos_m, dtype=float).copy()
        self._focus_m = None

    def _make_room(self, pos: np.ndarray) -> bool:
        """Drop the track farthest from the focus if the new sample is nearer to it."""
        if self._focus is None or not self._tracks:
            return False
        if self._focus_m is None:
            f = self._focus
            self._focus_m = {k: _dist(tr.x_cv, f) for k, tr in self._tracks.items()}
        dist = self._focus_m
        far = max(dist, key=dist.__getitem__)
        if _dist(pos, self._focus) >= dist[far]:
            return False
        logger.debug("track %d dropped for a nearer one (%.1f m away)", far, dist[far])
        del self._tracks[far]
        del dist[far]
        self._evicted += 1
        return True

    def update(self, meas: Measurement) -> UpdateResult:
        """Fuse one measurement; returns whether it was accepted and why not."""
        reason = self._validate(meas)
        if reason is not None:
            return self._reject(reason, meas)
        oid = int(meas.obstacle_id)
        t_s = float(meas.t_s)
        pos = meas.pos_m
        track = self._tracks.get(oid)
        if track is not None:
            if t_s < track.t_last_s:
                return self._reject("out_of_order", meas)
            if t_s == track.t_last_s:
                return self._reject("duplicate_timestamp", meas)
            if t_s - track.t_last_s > self.config.track_timeout_s:
                logger.info("track %d: stale for %.3f s, restarted", oid, t_s - track.t_last_s)
                del self._tracks[oid]
                if self._focus_m is not None:
                    self._focus_m.pop(oid, None)
                self._expired += 1
                track = None
        if track is None:
            if len(self._tracks) >= self.config.max_tracks and not self._make_room(pos):
                return self._reject("too_many_tracks", meas)
            self._tracks[oid] = Track(oid, t_s, np.array(pos, dtype=float), self._cache)
            if self._focus_m is not None and self._focus is not None:
                self._focus_m[oid] = _dist(pos, self._focus)
            self._created += 1
            self._accepted += 1
            return UpdateResult(True, None, "new_track")
        try:
            accepted, why, event = track.update(t_s, pos)
        except Exception:  # a track in an unknown state is dropped, the caller carries on
            logger.exception("track %d: update failed, track dropped", oid)
            del self._tracks[oid]
            if self._focus_m is not None:
                self._focus_m.pop(oid, None)
            return self._reject("internal_error", meas)
        if not accepted:
            self._gated += 1
            self._rejected[why or "rejected"] += 1
            return UpdateResult(False, why, None)
        self._accepted += 1
        if event == "reinitialised":
            self._reinit += 1
        elif event == "motion_onset":
            self._onsets += 1
        return UpdateResult(True, None, event)

    def predict(self, t_s: float) -> tuple[ObstaclePrediction, ...]:
        """Predictions of every live track at ``t_s + j * ts_s``; expires stale tracks."""
        if not isinstance(t_s, Real) or not math.isfinite(float(t_s)):
            raise ValueError(f"t_s must be a finite number, got {t_s!r}")
        t_s = float(t_s)
        self.expire(t_s)
        return tuple(self._tracks[k].predict(t_s) for k in sorted(self._tracks))

    # ------------------------------------------------------------------ life cycle

    def expire(self, t_s: float) -> int:
        """Drop tracks whose last sample is older than ``track_timeout_s``."""
        stale = [k for k, tr in self._tracks.items()
                 if t_s - tr.t_last_s > self.config.track_timeout_s]
        if stale:
            self._focus_m = None
        for k in stale:
            logger.info("track %d: expired at %.3f s", k, t_s)
            del self._tracks[k]
        self._expired += len(stale)
        return len(stale)

    @property
    def track_ids(self) -> tuple[int, ...]:
        return tuple(sorted(self._tracks))

    def track(self, obstacle_id: int) -> Track | None:
        """The live track of an id (read-only use: inspection, plotting)."""
        return self._tracks.get(obstacle_id)

    @property
    def stats(self) -> TrackerStats:
        return TrackerStats(
            accepted=self._accepted, rejected=dict(self._rejected), gated=self._gated,
            reinitialised=self._reinit, expired=self._expired, motion_onsets=self._onsets,
            tracks_created=self._created, active_tracks=len(self._tracks),
        )

    # ------------------------------------------------------------------ helpers

    def _reject(self, reason: str, meas: object) -> UpdateResult:
        self._rejected[reason] += 1
        logger.debug("measurement refused (%s): %r", reason, meas)
        return UpdateResult(False, reason, None)

    @staticmethod
    def _validate(meas: Measurement) -> str | None:
        if type(meas) is not Measurement and not isinstance(meas, Measurement):
            return "bad_type"
        oid = meas.obstacle_id
        if type(oid) is not int and (isinstance(oid, bool) or not isinstance(oid, Integral)):
            return "bad_id"
        t = meas.t_s
        if type(t) is not float and (isinstance(t, bool) or not isinstance(t, Real)):
            return "bad_time"
        if not math.isfinite(t):
            return "non_finite_time"
        pos = meas.pos_m
        if not isinstance(pos, np.ndarray) or pos.dtype.kind != "f":
            return "bad_position_type"
        if pos.shape != (3,):
            return "bad_shape"
        x, y, z = pos.tolist()
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            return "non_finite_position"
        if max(abs(x), abs(y), abs(z)) > _MAX_ABS_POS_M:
            return "position_out_of_range"
        return None


def _dist(a: np.ndarray, b: np.ndarray) -> float:
    """Distance of the first three entries (plain floats: np.linalg.norm costs 3 us here)."""
    return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)
