"""The cycle's post-command work: after the send in the runner, never changing a command."""

import math

import numpy as np

from companion import config as cfgmod
from companion.config import CompanionConfig
from companion.controller import Controller
from companion.runner import Runner
from mavlink_io.records import VehicleState
from tests.integration.test_companion_runner_faults import RebootingAutopilot


def _state(k: int) -> VehicleState:
    """A vehicle rocking in roll and pitch at 1 m, so identification gets varied samples."""
    t_ms = 1000 + 50 * k
    return VehicleState(time_boot_ms=t_ms, pos_nwu_m=(0.02 * math.sin(0.3 * k), 0.0, 1.0),
                        vel_nwu_m_s=(0.1 * math.cos(0.3 * k), 0.0, 0.0),
                        roll_rad=0.05 * math.sin(0.7 * k), pitch_rad=0.04 * math.cos(0.5 * k),
                        yaw_rad=0.0, armed=True, mode="OFFBOARD", landed=False,
                        recv_monotonic_s=0.0, attitude_time_boot_ms=t_ms)


def _spy(ctl: Controller, events: list) -> None:
    """Log the identification samples and the echo's send records as they happen."""
    observe, sent = ctl.identifier.observe, ctl.echo.sent
    ctl.identifier.observe = lambda t, *a: (events.append(("observe", t)), observe(t, *a))
    ctl.echo.sent = lambda t, *a: (events.append(("sent", t)), sent(t, *a))


def test_after_command_takes_the_cycles_samples_and_the_next_step_catches_up(shared_planner):
    """The identification sample and the echo record of a cycle are taken by after_command,
    not by step; a caller that never calls it gets them at the start of the next step,
    before anything of that step, so the commands are the same either way."""
    cfg = cfgmod.replace(CompanionConfig(), link={"cycle_clock": "vehicle"})
    recs_a = []
    a = Controller(cfg, planner=shared_planner)  # the planner is shared: one after the other
    ev_a: list = []
    _spy(a, ev_a)
    try:
        for k in range(30):
            rec = a.step(_state(k))
            assert not ev_a  # nothing of this cycle's learning before its command is out
            a.after_command()
            assert ev_a == [("sent", rec.time_s), ("observe", rec.time_s)]
            ev_a.clear()
            a.after_command()  # a second call has nothing left to do
            assert not ev_a
            recs_a.append(rec)
    finally:
        a.close()
    b = Controller(cfg, planner=shared_planner)
    ev_b: list = []
    _spy(b, ev_b)
    try:
        for k in range(30):
            n_before = len(ev_b)
            rec = b.step(_state(k))
            if k > 0:  # the last cycle's, run first
                assert ev_b[n_before:] == [("sent", recs_a[k - 1].time_s),
                                           ("observe", recs_a[k - 1].time_s)]
            np.testing.assert_array_equal(rec.u_world, recs_a[k].u_world)
            assert rec.command == recs_a[k].command
    finally:
        b.close()


def test_the_runner_learns_after_the_send(shared_planner):
    """In the runner the cycle's identification sample follows its command's send."""
    cfg = cfgmod.replace(CompanionConfig(), link={"cycle_clock": "vehicle"})
    ap = RebootingAutopilot(reboot_after=10_000, total=80)
    ctl = Controller(cfg, planner=shared_planner)
    order: list[str] = []
    observe, send = ctl.identifier.observe, ap.send_attitude_target
    ctl.identifier.observe = lambda *a: (order.append("observe"), observe(*a))
    ap.send_attitude_target = lambda *a: (order.append("send"), send(*a))[1]
    result = Runner(ctl, ap).run()
    ctl.close()
    assert result.cycles > 40
    first = order.index("observe")  # the first cycle in control
    assert order[first - 1] == "send"
    assert order[first:] == ["observe", "send"] * ((len(order) - first) // 2) + \
        ["observe"] * ((len(order) - first) % 2)
