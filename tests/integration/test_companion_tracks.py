"""A flood of junk track ids cannot keep a real obstacle out of the planner."""

import numpy as np

from companion import config as cfgmod
from companion.config import CompanionConfig
from companion.controller import Controller
from mavlink_io.records import ObstacleMeasurement, VehicleState


def state(t_ms: int) -> VehicleState:
    return VehicleState(time_boot_ms=t_ms, pos_nwu_m=(0.0, 0.0, 1.0), vel_nwu_m_s=(0, 0, 0),
                        roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0, armed=True, mode="OFFBOARD",
                        landed=False, recv_monotonic_s=0.0, attitude_time_boot_ms=t_ms)


def sample(oid: int, t_s: float, pos) -> ObstacleMeasurement:
    return ObstacleMeasurement(obstacle_id=oid, stamp_s=t_s, pos_nwu_m=np.asarray(pos, float),
                               recv_monotonic_s=0.0, t_vehicle_s=t_s, from_tracks_link=False)


def test_junk_ids_far_away_give_way_to_a_near_obstacle(shared_planner):
    cfg = cfgmod.replace(CompanionConfig(), obstacles={"max_tracks": 8})
    ctl = Controller(cfg, planner=shared_planner)
    junk = [sample(120 + i, 0.0, (30.0 + i, 5.0, 1.0)) for i in range(40)]
    ctl.step(state(0), junk)
    assert len(ctl.tracker.track_ids) == 8  # full of junk
    rec = ctl.step(state(50), [sample(100, 0.05, (1.2, 0.0, 1.0))])
    assert 100 in {p.obstacle_id for p in rec.predictions}
    assert rec.distances_m[100] < 1.5
    ctl.close()


def test_tracks_beyond_reach_over_the_horizon_are_not_predicted(shared_planner):
    """A ring of still tracks 30 m away cannot constrain a 2 s plan: they are tracked but
    neither predicted nor given planner slots; a near one and a fast throw from 25 m are."""
    ctl = Controller(CompanionConfig(), planner=shared_planner)
    ring = [(30.0 * np.cos(a), 30.0 * np.sin(a), 1.0)
            for a in np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False)]
    for k in range(6):  # 50 ms of samples at 100 Hz, a cycle every 50 ms
        t = 0.01 * k
        meas = [sample(120 + i, t, p) for i, p in enumerate(ring)]
        meas.append(sample(100, t, (2.0, 0.5, 1.0)))  # near and still
        meas.append(sample(101, t, (25.0 - 12.0 * t, 0.0, 1.0 + 6.0 * t - 4.9 * t * t)))
        rec = ctl.step(state(10 * k), meas)
    assert len(ctl.tracker.track_ids) == 14
    predicted = {p.obstacle_id for p in rec.predictions}
    assert predicted == {100, 101}, predicted
    assert rec.plan is not None and rec.plan.ok
    ctl.close()
