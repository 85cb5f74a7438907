"""ObstacleIntake: a flood of samples per id is coalesced to the configured rate."""

import numpy as np
import pytest

from mavlink_io.records import CLIENT_RECORD_FIELDS, ClientStats
from mavlink_io.tracks import OBSTACLE_COMPONENT, ObstacleIntake


def _intake(rate_hz: float) -> tuple[ObstacleIntake, dict[str, int]]:
    counts = {k: 0 for k in ClientStats.__dataclass_fields__ if k not in CLIENT_RECORD_FIELDS}
    return ObstacleIntake(queue_len=100_000, component=OBSTACLE_COMPONENT,
                          tracks_clock="vehicle", counts=counts, max_rate_hz=rate_hz), counts


def _feed(intake: ObstacleIntake, sysid: int, stamps_s: np.ndarray) -> int:
    return sum(intake.accept(sysid, OBSTACLE_COMPONENT, float(t), np.array([1.0, 2.0, -1.0]),
                             0.0, 10.0, from_tracks_link=True) for t in stamps_s)


def test_a_1khz_stream_reaches_the_tracker_at_the_rate_limit_per_id():
    intake, counts = _intake(120.0)
    stamps = np.arange(0.0, 1.0, 0.001)
    kept_a = _feed(intake, 101, stamps)
    kept_b = _feed(intake, 102, stamps[::10])  # 100 Hz: under the limit, all kept
    assert kept_a <= 121 and kept_a >= 110
    assert kept_b == 100
    assert counts["obstacles_coalesced"] == len(stamps) - kept_a
    out = intake.drain()
    gaps = np.diff([m.t_vehicle_s for m in out if m.obstacle_id == 101])
    assert gaps.min() >= 1.0 / 120.0 - 1e-9  # evenly thinned, no bursts
    assert gaps.max() < 2.0 / 120.0


def test_a_stamp_going_back_is_not_coalesced_but_left_to_the_tracker():
    intake, counts = _intake(120.0)
    assert _feed(intake, 101, np.array([5.0, 4.0])) == 2
    assert counts["obstacles_coalesced"] == 0


def test_rate_zero_keeps_every_sample_and_bad_rates_are_refused():
    intake, _ = _intake(0.0)
    assert _feed(intake, 101, np.arange(0.0, 0.1, 0.001)) == 100
    for bad in (-1.0, float("nan"), True):
        with pytest.raises(ValueError, match="max_rate_hz"):
            _intake(bad)
