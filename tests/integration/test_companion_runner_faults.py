"""The runner against scripted autopilots: a reboot, lost ACKs, a failing log, a failing cycle."""

import threading
import time

import numpy as np
import pytest

from companion import config as cfgmod
from companion.config import CompanionConfig
from companion.controller import Controller
from companion.runner import Runner
from companion.safety import FlightState
from mavlink_io.records import VehicleState


class RebootingAutopilot:
    """Hovering states every 50 ms in OFFBOARD; after ``reboot_after`` of them the clock
    starts again at 0 (and ``reboots`` says so), as an autopilot that rebooted."""

    def __init__(self, reboot_after: int, total: int, *, ack_delay_s: float = 0.0) -> None:
        self.reboot_after, self.total = reboot_after, total
        self.i = -1
        self.reboots = 0
        self.sent: list[int] = []
        self.sent_at: list[float] = []
        self.modes: list[str] = []
        self.ack_delay_s = ack_delay_s
        self.t0 = time.monotonic()
        self.commands: list[tuple[tuple[float, ...], float]] = []

    def _state(self, i: int) -> VehicleState:
        k = i if i < self.reboot_after else i - self.reboot_after
        t_ms = 1000 + 50 * k if i < self.reboot_after else 50 * k
        return VehicleState(time_boot_ms=t_ms, pos_nwu_m=(0.0, 0.0, 1.0),
                            vel_nwu_m_s=(0.0, 0.0, 0.0), roll_rad=0.0, pitch_rad=0.0,
                            yaw_rad=0.0, armed=True, mode="OFFBOARD", landed=False,
                            recv_monotonic_s=0.0, attitude_time_boot_ms=t_ms)

    def wait_heartbeat(self, timeout_s):
        return 1

    @property
    def last_heartbeat_monotonic_s(self):
        return time.monotonic() if self.heartbeats else self.t0

    heartbeats = True
    powering_off = False  # (AutopilotClient.powering_off: it never powers off)
    attitude_target_ms = None  # sends no ATTITUDE_TARGET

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
        """Wall-clock use: the state of now (50 ms steps since the start)."""
        i = min(int((time.monotonic() - self.t0) / 0.05), self.reboot_after - 1)
        if time.monotonic() - self.t0 > 0.05 * self.total:
            return None
        st = self._state(i)
        object.__setattr__(st, "recv_monotonic_s", time.monotonic())
        return st

    def drain_obstacles(self):
        return []

    def drain_attitude_targets(self):
        return []  # an autopilot that echoes nothing: the delay stays the configured one

    def wait_obstacles(self, timeout_s):
        time.sleep(timeout_s)
        return []

    def send_attitude_target(self, time_boot_ms, q, thrust):
        self.sent.append(int(time_boot_ms))
        self.sent_at.append(time.monotonic())
        self.commands.append((tuple(q), float(thrust)))
        return True

    def set_mode(self, mode, **kw):
        time.sleep(self.ack_delay_s)  # the ACKs take this long (lost and retried)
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
    assert "rebooted" in result.reason and result.exit_code == 7
    assert result.final_state == FlightState.OFFBOARD  # it was commanding when it happened
    # nothing was sent on the new clock
    assert ap.sent and max(ap.sent) < 1000 + 50 * 40 and min(ap.sent) >= 1000
    assert np.all(np.diff(ap.sent) > 0)


def test_setpoints_keep_streaming_while_a_command_waits_for_its_ack(shared_planner):
    """Wall clock: OFFBOARD's ACK takes 1.2 s (two lost ACKs and a retry); the stream never
    pauses for it (PX4 leaves OFFBOARD after 1 s without setpoints)."""
    cfg = cfgmod.replace(CompanionConfig(), link={"cycle_clock": "wall"})
    ap = RebootingAutopilot(reboot_after=10_000, total=90, ack_delay_s=1.2)
    stop_after = threading.Timer(4.0, lambda: stop.set())
    stop = threading.Event()
    stop_after.start()
    result = Runner(Controller(cfg, planner=shared_planner), ap).run(stop, hold_on_stop=False)
    stop_after.cancel()
    assert "OFFBOARD" in ap.modes
    assert any(t.target == FlightState.OFFBOARD for t in result.transitions)
    gaps = np.diff(ap.sent_at)
    # 50 ms cycles; the bound leaves room for a loaded machine, far below the 1.2 s wait
    assert len(ap.sent_at) > 40 and gaps.max() < 0.25, gaps.max()


class FailingLog:
    def __init__(self) -> None:
        self.writes = 0

    def write(self, rec, state) -> None:
        self.writes += 1
        raise OSError(28, "No space left on device")


def test_a_failing_log_stops_logging_not_flying(shared_planner):
    cfg = cfgmod.replace(CompanionConfig(), link={"cycle_clock": "vehicle"})
    ap = RebootingAutopilot(reboot_after=10_000, total=60)
    log = FailingLog()
    result = Runner(Controller(cfg, planner=shared_planner), ap, log).run()
    assert log.writes == 1  # tried once, then logging stopped
    assert result.cycles == 59  # every state the autopilot sent was flown
    assert any(t.target == FlightState.OFFBOARD for t in result.transitions)
    assert result.reason.startswith("vehicle state stale")  # the scripted states ran out


def test_an_exception_in_the_cycle_ends_with_hold_and_a_reason(shared_planner, monkeypatch):
    cfg = cfgmod.replace(CompanionConfig(), link={"cycle_clock": "vehicle"})
    ap = RebootingAutopilot(reboot_after=10_000, total=200)
    ctl = Controller(cfg, planner=shared_planner)
    real_step = ctl.step
    calls = []

    def step(*a, **kw):
        calls.append(1)
        if len(calls) == 40:
            raise RuntimeError("a bug in the cycle")
        return real_step(*a, **kw)

    monkeypatch.setattr(ctl, "step", step)
    result = Runner(ctl, ap).run()
    assert result.final_state == FlightState.FAILSAFE
    assert result.reason == "internal error: RuntimeError: a bug in the cycle"
    assert result.exit_code == 8
    assert ap.modes[-1] == "HOLD"  # asked the autopilot to hold: it was commanding
    assert len(ap.sent) == 39


def test_a_stale_heartbeat_ends_the_flight_with_hold(shared_planner, monkeypatch):
    cfg = cfgmod.replace(CompanionConfig(), link={"cycle_clock": "vehicle"},
                         safety={"stale_heartbeat_s": 1.5})
    ap = RebootingAutopilot(reboot_after=10_000, total=400)
    ctl = Controller(cfg, planner=shared_planner)
    real_step = ctl.step

    def step(*a, **kw):  # the autopilot goes quiet on the heartbeat once flying
        if ctl.identifier is not None and len(ap.sent) > 40:
            ap.heartbeats = False
            time.sleep(0.05)
        return real_step(*a, **kw)

    monkeypatch.setattr(ctl, "step", step)
    result = Runner(ctl, ap).run()
    assert result.final_state == FlightState.FAILSAFE
    assert result.reason.startswith("no autopilot heartbeat"), result.reason
    assert ap.modes[-1] == "HOLD"


def test_leaving_the_geofence_ends_the_flight_with_hold(shared_planner):
    cfg = cfgmod.replace(CompanionConfig(), link={"cycle_clock": "vehicle"},
                         safety={"geofence_min_ned_m": (-1.0, -1.0, -0.5),
                                 "geofence_max_ned_m": (1.0, 1.0, 0.5)})
    ap = RebootingAutopilot(reboot_after=10_000, total=100)  # hovers 1 m up: above the fence
    result = Runner(Controller(cfg, planner=shared_planner), ap).run()
    assert result.final_state == FlightState.FAILSAFE
    assert "geofence" in result.reason and result.exit_code == 5
    assert ap.modes == []  # it was only streaming: the vehicle is left in its mode


def test_hold_and_land_both_unanswered_is_its_own_outcome(shared_planner):
    from mavlink_io import CommandTimeout

    class Deaf(RebootingAutopilot):
        def set_mode(self, mode, **kw):
            if mode in ("HOLD", "LAND"):
                raise CommandTimeout(176, 3, 0.5)
            super().set_mode(mode, **kw)

    cfg = cfgmod.replace(CompanionConfig(), link={"cycle_clock": "vehicle"})
    ap = Deaf(reboot_after=10_000, total=60)  # states run out in OFFBOARD: failsafe
    result = Runner(Controller(cfg, planner=shared_planner), ap).run()
    assert result.final_state == FlightState.FAILSAFE
    assert result.outcome == "hold_failed" and result.exit_code == 9


def test_a_command_the_gate_flags_is_never_sent(shared_planner, monkeypatch):
    """One cycle computes an out-of-box command: the runner sends level hover instead."""
    import dataclasses

    cfg = cfgmod.replace(CompanionConfig(), link={"cycle_clock": "vehicle"})
    ap = RebootingAutopilot(reboot_after=10_000, total=60)
    ctl = Controller(cfg, planner=shared_planner)
    real_step = ctl.step
    calls = []

    def step(*a, **kw):
        rec = real_step(*a, **kw)
        calls.append(1)
        if len(calls) == 30:  # a bug upstream: thrust past full, tilt past the box
            bad = dataclasses.replace(rec.command, thrust_norm=1.5, q_wxyz=(0.9, 0.3, 0, 0))
            return dataclasses.replace(rec, command=bad, u_world=np.array([20.0, 0.9, 0.0]))
        return rec

    monkeypatch.setattr(ctl, "step", step)
    Runner(ctl, ap).run()
    assert len(ap.commands) >= 55
    for q, thrust in ap.commands:
        assert 0.0 <= thrust <= 1.0 and abs(np.linalg.norm(q) - 1.0) < 1e-3
    q30, thrust30 = ap.commands[29]
    assert q30 == pytest.approx((1.0, 0.0, 0.0, 0.0)) and thrust30 == pytest.approx(0.5, abs=0.05)


def test_on_the_wall_clock_samples_reach_the_tracker_as_they_arrive(shared_planner):
    """Wall clock: obstacle samples are ingested by the worker as they arrive, never in the
    cycle (drain_obstacles is not called); the cycle predicts the track they made."""
    from mavlink_io.records import ObstacleMeasurement

    class Tracked(RebootingAutopilot):
        drained = 0

        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.samples = [ObstacleMeasurement(
                obstacle_id=101, stamp_s=1.0 + 0.01 * k, pos_nwu_m=(3.0, 0.0, 1.0),
                recv_monotonic_s=0.0, t_vehicle_s=1.0 + 0.01 * k) for k in range(20)]
            self.handed = 0

        def drain_obstacles(self):
            self.drained += 1
            return []

        def wait_obstacles(self, timeout_s):
            if self.samples:
                self.handed += 1
                return [self.samples.pop(0)]
            time.sleep(timeout_s)
            return []

    class Records:
        def __init__(self) -> None:
            self.predicted: set[int] = set()

        def write(self, rec, state) -> None:
            self.predicted.update(p.obstacle_id for p in rec.predictions)

    cfg = cfgmod.replace(CompanionConfig(), link={"cycle_clock": "wall"})
    ap = Tracked(reboot_after=10_000, total=40)
    log = Records()
    stop = threading.Event()
    timer = threading.Timer(1.5, stop.set)
    timer.start()
    result = Runner(Controller(cfg, planner=shared_planner), ap, log).run(stop,
                                                                          hold_on_stop=False)
    timer.cancel()
    assert result.cycles > 5
    assert ap.handed == 20 and ap.drained == 0
    assert 101 in log.predicted


def test_an_autopilot_powering_off_gets_its_last_step_flown_then_the_run_ends(shared_planner):
    """The power-off heartbeat comes right after the last step's state; however the
    reader and the cycle interleave, that state is flown (the log ends with it) and the
    run then ends with its own reason, without asking for HOLD."""

    class PoweringOff(RebootingAutopilot):
        """Answers the command of its second-to-last step with its last step and, right
        behind it, the power-off: both are in before the next cycle starts."""

        def send_attitude_target(self, time_boot_ms, q, thrust):
            sent = super().send_attitude_target(time_boot_ms, q, thrust)
            if self.i + 2 >= self.total:
                self.powering_off = True
            return sent

        def latest_state(self):
            """The newest state received: the last step's, once it powers off."""
            j = self.i + 1 if self.powering_off and self.i + 1 < self.total else self.i
            return self._state(j) if j >= 0 else None

    cfg = cfgmod.replace(CompanionConfig(), link={"cycle_clock": "vehicle"})
    ap = PoweringOff(reboot_after=10_000, total=50)
    result = Runner(Controller(cfg, planner=shared_planner), ap).run()
    assert result.reason == "autopilot powering off" and result.exit_code == 0
    assert ap.sent[-1] == 1000 + 50 * 49  # the last state's command went out
    assert "HOLD" not in ap.modes and "LAND" not in ap.modes
