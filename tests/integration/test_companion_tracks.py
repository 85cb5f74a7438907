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
