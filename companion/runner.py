"""The offboard loop on a live link: handshake, cycles on the autopilot clock, failsafes."""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from companion.controller import Controller, CycleRecord
from companion.flightlog import FlightLog
from companion.safety import FlightState, SafetyStateMachine, command_problem
from mavlink_io.autopilot import AutopilotClient, CommandDenied, CommandTimeout
from mavlink_io.records import VehicleState

logger = logging.getLogger(__name__)

_DUE_TOLERANCE_S = 0.006
_OFFBOARD_CONFIRM_S = 3.0  # heartbeats come at 1 Hz


class LinkError(RuntimeError):
    """The autopilot never showed up, or refused what the loop needs."""


@dataclass(frozen=True)
class RunResult:
    final_state: FlightState
    reason: str
    cycles: int
    solve_ms: tuple[float, ...]
    overhead_ms: tuple[float, ...]
    hold_requested_after_s: float | None = None
    transitions: tuple = field(default_factory=tuple)


class Runner:
    """Drives one vehicle: stream, engage OFFBOARD, run the NMPC, fall back safely."""

    def __init__(self, controller: Controller, client: AutopilotClient,
                 log: FlightLog | None = None) -> None:
        self.ctl = controller
        self.client = client
        self.log = log
        self.cfg = controller.cfg
        self.safety = SafetyStateMachine()
        self._solve_ms: list[float] = []
        self._overhead_ms: list[float] = []
        self._cycles = 0
        self._stream_start_s: float | None = None
        self._offboard_since_s: float | None = None
        self._offboard_attempts = 0
        self._offboard_seen = False
        self._hold_after_s: float | None = None

    # -- helpers ---------------------------------------------------------------------------

    def _request_failsafe_mode(self, reason: str) -> None:
        """Ask the autopilot to hold (or land); falls back to land if hold is refused."""
        modes = [self.cfg.safety.failsafe_mode]
        if modes[0] != "LAND":
            modes.append("LAND")
        for mode in modes:
            try:
                self.client.set_mode(mode)
                logger.warning("asked the autopilot for %s (%s)", mode, reason)
                return
            except (CommandDenied, CommandTimeout) as exc:
                logger.error("could not switch to %s: %s", mode, exc)

    def _send(self, rec: CycleRecord, state: VehicleState) -> None:
        cmd = rec.command
        problem = command_problem(cmd.q_wxyz, cmd.thrust_norm, rec.u_world,
                                  np.asarray(self.ctl.pcfg.u_min), np.asarray(self.ctl.pcfg.u_max))
        if problem is not None:
            logger.error("command refused by the safety gate (%s); sending hover", problem)
            cmd = self.ctl.hover_command(state)
        self.client.send_attitude_target(state.time_boot_ms, cmd.q_wxyz, cmd.thrust_norm)

    def _engage(self, state: VehicleState) -> None:
        """After streaming long enough: OFFBOARD, then arm if allowed and needed."""
        t = state.time_boot_ms / 1000.0
        assert self._stream_start_s is not None
        if t - self._stream_start_s < self.cfg.safety.offboard_stream_s:
            return
        if not state.armed and not self.cfg.arm:
            self.safety.to(FlightState.STOPPED, "vehicle is disarmed; pass --arm to arm it",
                           state.time_boot_ms)
            return
        try:
            self.client.set_mode("OFFBOARD")
            if not state.armed:
                self.client.arm()
        except (CommandDenied, CommandTimeout) as exc:
            self._offboard_attempts += 1
            logger.warning("OFFBOARD/arm attempt %d failed: %s", self._offboard_attempts, exc)
            self._stream_start_s = t  # keep streaming and try again a stream period later
            if self._offboard_attempts >= 3:
                self.safety.to(FlightState.STOPPED, f"autopilot refused OFFBOARD: {exc}",
                               state.time_boot_ms)
            return
        self._offboard_since_s = t
        self.safety.to(FlightState.OFFBOARD, "OFFBOARD accepted", state.time_boot_ms)

    def _preempted(self, state: VehicleState) -> str | None:
        """Why the autopilot is no longer in our OFFBOARD, judged on heartbeats after the ACK."""
        if self.safety.state != FlightState.OFFBOARD or self._offboard_since_s is None:
            return None
        if state.mode == "OFFBOARD":
            self._offboard_seen = True
            return None
        if self._offboard_seen:
            return f"autopilot left OFFBOARD (now {state.mode})"
        if state.time_boot_ms / 1000.0 - self._offboard_since_s > _OFFBOARD_CONFIRM_S:
            return f"autopilot accepted OFFBOARD but still reports {state.mode}"
        return None

    # -- the loop --------------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None, *, hold_on_stop: bool = True,
            sim_finished: threading.Event | None = None) -> RunResult:
        stop = stop or threading.Event()
        sf = self.cfg.safety
        hb = None
        deadline = time.monotonic() + self.cfg.link.heartbeat_timeout_s
        while hb is None and time.monotonic() < deadline and not stop.is_set() and not (
                sim_finished is not None and sim_finished.is_set()):
            hb = self.client.wait_heartbeat(min(0.5, max(0.0, deadline - time.monotonic())))
        if hb is None:
            self.safety.to(FlightState.STOPPED, "no autopilot heartbeat")
            if sim_finished is not None and sim_finished.is_set():
                raise LinkError("the simulator exited before its first heartbeat")
            raise LinkError(f"no autopilot heartbeat within {self.cfg.link.heartbeat_timeout_s} s "
                            f"on {self.cfg.link.connect}")
        state = self.client.wait_state_after(-1, self.cfg.link.heartbeat_timeout_s)
        if state is None:
            raise LinkError("autopilot sends heartbeats but no LOCAL_POSITION_NED")
        self.safety.to(FlightState.STREAMING, "vehicle state received", state.time_boot_ms)
        self._stream_start_s = state.time_boot_ms / 1000.0
        last_ms = -1
        next_due_s: float | None = None
        reason = "stopped"
        while True:
            if stop.is_set() or (sim_finished is not None and sim_finished.is_set()):
                reason = "stop requested"
                if hold_on_stop and self.safety.commanding and not (
                        sim_finished is not None and sim_finished.is_set()):
                    self._request_failsafe_mode("stop requested")
                break
            new = self.client.wait_state_after(last_ms, sf.stale_state_s)
            if new is None:
                if stop.is_set() or (sim_finished is not None and sim_finished.is_set()):
                    continue
                reason = f"vehicle state stale for {sf.stale_state_s} s"
                self.safety.to(FlightState.FAILSAFE, reason, last_ms)
                self._hold_after_s = time.monotonic() - state.recv_monotonic_s
                self._request_failsafe_mode(reason)
                break
            state, last_ms = new, new.time_boot_ms
            meas = self.client.drain_obstacles()
            t = state.time_boot_ms / 1000.0
            if next_due_s is not None and t + _DUE_TOLERANCE_S < next_due_s:
                self.ctl.ingest(meas)
                continue
            next_due_s = t + self.ctl.pcfg.ts_s if next_due_s is None or \
                t - next_due_s > self.ctl.pcfg.ts_s else next_due_s + self.ctl.pcfg.ts_s
            rec = self.ctl.step(state, meas,
                                in_control=self.safety.state == FlightState.OFFBOARD)
            preempted = self._preempted(state)
            if preempted is not None:
                self.safety.to(FlightState.PREEMPTED, preempted, state.time_boot_ms)
                reason = preempted
                break
            self._send(rec, state)
            elapsed_ms = (time.monotonic() - state.recv_monotonic_s) * 1000.0
            if rec.plan is not None:
                self._solve_ms.append(rec.plan.solve_ms)
                self._overhead_ms.append(max(0.0, elapsed_ms - rec.plan.solve_ms))
            self._cycles += 1
            if self.log is not None:
                self.log.write(rec, self.safety.state)
            if self.safety.state == FlightState.STREAMING:
                self._engage(state)
                if self.safety.state == FlightState.STOPPED:
                    reason = self.safety.transitions[-1].reason
                    break
        ended_in = self.safety.state
        if ended_in != FlightState.STOPPED:
            self.safety.to(FlightState.STOPPED, reason, last_ms)
        return RunResult(final_state=ended_in, reason=reason, cycles=self._cycles,
                         solve_ms=tuple(self._solve_ms),
                         overhead_ms=tuple(self._overhead_ms),
                         hold_requested_after_s=self._hold_after_s,
                         transitions=tuple(self.safety.transitions))
