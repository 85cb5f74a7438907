"""The runner against a scripted autopilot whose clock goes back (a reboot)."""

import time

import numpy as np

from companion import config as cfgmod
from companion.config import CompanionConfig
from companion.controller import Controller
from companion.runner import Runner
from companion.safety import FlightState
from mavlink_io.records import VehicleState


class RebootingAutopilot:
    """Hovering states every 50 ms in OFFBOARD; after ``reboot_after`` of them the clock
    starts again at 0 (and ``reboots`` says so), as an autopilot that rebooted."""

    def __init__(self, reboot_after: int, total: int) -> None:
        self.reboot_after, self.total = reboot_after, total
        self.i = -1
        self.reboots = 0
        self.sent: list[int] = []
        self.modes: list[str] = []

    def _state(self, i: int) -> VehicleState:
        k = i if i < self.reboot_after else i - self.reboot_after
        t_ms = 1000 + 50 * k if i < self.reboot_after else 50 * k
        return VehicleState(time_boot_ms=t_ms, pos_nwu_m=(0.0, 0.0, 1.0),
                            vel_nwu_m_s=(0.0, 0.0, 0.0), roll_rad=0.0, pitch_rad=0.0,
                            yaw_rad=0.0, armed=True, mode="OFFBOARD", landed=False,
                            recv_monotonic_s=0.0, attitude_time_boot_ms=t_ms)

    def wait_heartbeat(self, timeout_s):
        return 1

    def wait_state_after(self, time_boot_ms, timeout_s, *, newest=False):
        if self.i + 1 >= self.total:
            return None
        self.i += 1
        if self.i >= self.reboot_after:
            self.reboots = 1
        st = self._state(self.i)
        object.__setattr__(st, "recv_monotonic_s", time.monotonic())
        return st

    def latest_state(self):
        return self._state(max(self.i, 0))

    def drain_obstacles(self):
        return []

    def send_attitude_target(self, time_boot_ms, q, thrust):
        self.sent.append(int(time_boot_ms))
        return True

    def set_mode(self, mode, **kw):
        self.modes.append(mode)

    def arm(self, **kw):
        pass

    def set_message_interval(self, *a, **kw):
        pass

    def message_rates_hz(self):
        return {}


def test_a_reboot_stops_commanding_with_its_own_reason(shared_planner):
    cfg = cfgmod.replace(CompanionConfig(), link={"cycle_clock": "vehicle"})
    ap = RebootingAutopilot(reboot_after=40, total=60)
    result = Runner(Controller(cfg, planner=shared_planner), ap).run()
    assert "rebooted" in result.reason
    assert result.final_state == FlightState.OFFBOARD  # it was commanding when it happened
    # nothing was sent on the new clock
    assert ap.sent and max(ap.sent) < 1000 + 50 * 40 and min(ap.sent) >= 1000
    assert np.all(np.diff(ap.sent) > 0)
