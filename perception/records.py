"""Records at the perception boundary (frame NWU, z up, SI units)."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum
from types import MappingProxyType

import numpy as np

logger = logging.getLogger(__name__)


class MotionClass(str, Enum):  # noqa: UP042 - the contract asks for a str Enum
    """Trajectory class of an obstacle (paper sec. II-E)."""

    STATIC = "static"
    LINEAR = "linear"
    PROJECTILE = "projectile"


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Measurement:
    """One position measurement of an obstacle.

    The position is copied to a read-only float array when it converts; values are not
    validated here (the tracker refuses bad samples with a reason instead of raising).
    """

    obstacle_id: int
    t_s: float
    pos_m: np.ndarray

    def __post_init__(self) -> None:
        try:
            pos = np.array(self.pos_m, dtype=float)
        except (TypeError, ValueError):
            return
        object.__setattr__(self, "pos_m", _readonly(pos))


@dataclass(frozen=True)
class UpdateResult:
    """Outcome of ``Tracker.update``: refused samples carry a reason.

    ``event`` names what an accepted sample did beyond a plain update: "new_track",
    "reinitialised" or "motion_onset".
    """

    accepted: bool
    reason: str | None = None
    event: str | None = None


@dataclass(frozen=True)
class ObstaclePrediction:
    """Predicted obstacle over the horizon, positions at ``t_s + j * ts_s``, j = 0..N."""

    obstacle_id: int
    t_s: float
    motion_class: MotionClass
    pos_m: np.ndarray  # (N+1, 3)
    vel_m_s: np.ndarray  # (3,) at t_s, of the model used
    radius_m: float
    clearance_m: np.ndarray  # (N+1,) radius + r_s + uncertainty_margin_m
    pos_cov_m2: np.ndarray  # (N+1, 3, 3)
    class_errors: Mapping[str, float] = field(default_factory=dict)
    # (N+1,) the part of the clearance from the covariance: min(k_class sigma_j, cap)
    uncertainty_margin_m: np.ndarray | None = None
    # the tracking noise the track assumes (m): the configured floor, its own measured noise,
    # or before its first measurement the unverified assumption (perception.noise)
    meas_noise_m: float = math.nan

    def __post_init__(self) -> None:
        if self.uncertainty_margin_m is None:
            object.__setattr__(self, "uncertainty_margin_m",
                               np.zeros(np.shape(self.clearance_m)))
        for name in ("pos_m", "vel_m_s", "clearance_m", "pos_cov_m2", "uncertainty_margin_m"):
            a = getattr(self, name)
            if isinstance(a, np.ndarray) and a.flags.writeable:
                a.setflags(write=False)
        object.__setattr__(self, "class_errors", MappingProxyType(dict(self.class_errors)))


@dataclass(frozen=True)
class TrackerStats:
    """Counters of a tracker since construction."""

    accepted: int
    rejected: Mapping[str, int]
    gated: int
    reinitialised: int
    expired: int
    motion_onsets: int
    tracks_created: int
    active_tracks: int
