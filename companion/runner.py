"""The offboard loop on a live link: handshake, cycles on the autopilot clock, failsafes."""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from companion.controller import Controller, CycleRecord
from companion.flightlog import FlightLog
from companion.safety import FlightState, SafetyStateMachine, command_problem
from mavlink_io import AutopilotClient, CommandDenied, CommandTimeout, frames
from mavlink_io.records import VehicleState
from planner.planner import PREWARM_LEAD_S

logger = logging.getLogger(__name__)

_DUE_TOLERANCE_S = 0.006
_OFFBOARD_CONFIRM_S = 3.0  # heartbeats come at 1 Hz
_STEP_COMPLETE_WAIT_S = 1.0  # vehicle clock: the longest wait for a step's last message
_POSITION_PATTERN_STEPS = 10  # ... and the steps over which "position with every step" is told
# On the wall clock the interpreter hands the GIL between threads this often (Python's
# default is 5 ms): the cycle waits at most this long for a reader or ingest thread busy
# with a flood of samples.
GIL_SWITCH_INTERVAL_S = 0.0005
POWER_OFF_REASON = "autopilot powering off"  # its heartbeat said MAV_STATE_POWEROFF
_INGEST_WAIT_S = 0.1  # the ingest worker's longest wait for samples (its stop latency)
OFFBOARD_ATTEMPTS = 3  # OFFBOARD/arm refusals (or lost ACKs) before the run is refused


# How a run ended, and the exit code `companion run` gives it (2 is a usage error).
OUTCOMES = {
    "stopped": 0,  # a requested stop; the autopilot took the hold (or was never commanded)
    "preempted": 3,  # the autopilot or pilot left our OFFBOARD
    "refused": 4,  # OFFBOARD or arming refused, or disarmed without --arm
    "failsafe": 5,  # stale state / attitude / heartbeat, geofence: HOLD was requested
    "link_lost": 6,  # no autopilot (heartbeat or state) to fly
    "reboot": 7,  # the autopilot's clock went back
    "internal_error": 8,  # an exception in the cycle: HOLD was requested
    "hold_failed": 9,  # HOLD and LAND both refused or unanswered after a stop or failsafe
}


@dataclass(frozen=True)
class _End:
    """How a run ends: the one-line reason and a key of OUTCOMES."""

    reason: str
    outcome: str


@dataclass
class _Loop:
    """What one cycle hands the next."""

    state: VehicleState
    reboots: int
    due_mono_s: float  # wall clock: when the next cycle is due (time.monotonic)
    last_ms: int = -1  # newest autopilot stamp flown on
    next_due_s: float | None = None  # vehicle clock: when the next cycle is due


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
    cycle_period_ms: tuple[float, ...] = ()  # autopilot-clock time between cycles
    state_rates_hz: dict[str, float] = field(default_factory=dict)  # what the autopilot sent
    outcome: str = "stopped"  # a key of OUTCOMES

    @property
    def exit_code(self) -> int:
        return OUTCOMES[self.outcome]


class Runner:
    """Drives one vehicle: stream, engage OFFBOARD, run the NMPC, fall back safely."""

    def __init__(self, controller: Controller, client: AutopilotClient,
                 log: FlightLog | None = None) -> None:
        self.ctl = controller
        self.client = client
        self.log = log
        self.cfg = controller.cfg
        self._wall = self.cfg.link.cycle_clock == "wall"
        if hasattr(controller.planner, "deterministic"):  # lockstep: no plan depends on
            controller.planner.deterministic = not self._wall  # how far the loading got
        self.safety = SafetyStateMachine()
        self._solve_ms: list[float] = []
        self._overhead_ms: list[float] = []
        self._cycles = 0
        self._stream_start_s: float | None = None
        self._planner_wait_logged = False
        self._offboard_since_s: float | None = None
        self._offboard_attempts = 0
        self._offboard_seen = False
        self._hold_after_s: float | None = None
        self._engaging: Future | None = None
        self._commands: ThreadPoolExecutor | None = None
        self._log_failed = False
        self._hold_failed = False
        self._pos_hits: list[bool] = []
        self._cycle_times_s: list[float] = []
        self._stop = threading.Event()
        self._ended: Callable[[], bool] = lambda: False
        self._ingest_thread: threading.Thread | None = None
        self._ingest_done = threading.Event()
        self._ingest_error: BaseException | None = None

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
        self._hold_failed = True

    def _send(self, rec: CycleRecord, state: VehicleState) -> None:
        cmd = rec.command
        problem = command_problem(cmd.q_wxyz, cmd.thrust_norm, rec.u_world,
                                  np.asarray(self.ctl.pcfg.u_min), np.asarray(self.ctl.pcfg.u_max))
        if problem is not None:
            logger.error("command refused by the safety gate (%s); sending hover", problem)
            cmd = self.ctl.hover_command(state)
        self.client.send_attitude_target(state.newest_ms, cmd.q_wxyz, cmd.thrust_norm)

    def _engage_commands(self, arm: bool) -> None:
        self.client.set_mode("OFFBOARD")
        if arm:
            self.client.arm()

    def _planner_ready(self) -> bool:
        """Every part of the planner loaded (it loads in the background after its first
        variants), so that no solve in OFFBOARD waits for one: on the wall clock the loop
        streams on until it is. In lockstep the flight goes on while it loads: a solve
        that needs a part waits for it (``Planner.deterministic``), so a run stays
        deterministic."""
        planner = self.ctl.planner
        if not self._wall or getattr(planner, "ready", True):
            return True
        if not self._planner_wait_logged:
            logger.info("planner still loading: OFFBOARD waits for it")
            self._planner_wait_logged = True
        return False

    def _engage(self, state: VehicleState) -> None:
        """After streaming long enough: OFFBOARD, then arm if allowed and needed.

        On the wall clock the commands run on a worker thread and the loop keeps streaming
        while they wait for their ACKs; in lockstep (the simulator answers at once) they run
        in the cycle, so a run stays deterministic.
        """
        t = state.time_boot_ms / 1000.0
        assert self._stream_start_s is not None
        if self._engaging is None:
            if t - self._stream_start_s < self.cfg.safety.offboard_stream_s:
                return
            if not state.armed and not self.cfg.arm:
                self.safety.to(FlightState.STOPPED, "vehicle is disarmed; pass --arm to arm it",
                               state.time_boot_ms)
                return
            if not self._planner_ready():
                return
            if self._wall:
                if self._commands is None:
                    self._commands = ThreadPoolExecutor(1, thread_name_prefix="commands")
                self._engaging = self._commands.submit(self._engage_commands, not state.armed)
                return
            done: Future = Future()
            try:
                self._engage_commands(not state.armed)
                done.set_result(None)
            except Exception as exc:
                done.set_exception(exc)
            self._engaging = done
        if not self._engaging.done():
            return
        attempt, self._engaging = self._engaging, None
        try:
            attempt.result()
        except (CommandDenied, CommandTimeout) as exc:
            self._offboard_attempts += 1
            logger.warning("OFFBOARD/arm attempt %d failed: %s", self._offboard_attempts, exc)
            self._stream_start_s = t  # keep streaming and try again a stream period later
            if self._offboard_attempts >= OFFBOARD_ATTEMPTS:
                self.safety.to(FlightState.STOPPED, f"autopilot refused OFFBOARD: {exc}",
                               state.time_boot_ms)
            return
        self._offboard_since_s = t
        self.safety.to(FlightState.OFFBOARD, "OFFBOARD accepted", state.time_boot_ms)

    def _write_log(self, rec: CycleRecord) -> None:
        """A failing log (full disk, ...) stops logging, not flying."""
        if self.log is None or self._log_failed:
            return
        try:
            self.log.write(rec, self.safety.state)
        except (OSError, ValueError) as exc:
            self._log_failed = True
            logger.error("flight log write failed (%s): logging stopped, flight goes on", exc)

    def _unsafe(self, state: VehicleState) -> str | None:
        """Why the state cannot be flown on: stale attitude or heartbeat, outside the fence."""
        sf = self.cfg.safety
        att = state.attitude_time_boot_ms
        if att is None:
            if self._cycles * self.ctl.pcfg.ts_s > sf.stale_state_s:
                return "no attitude from the autopilot"
        elif state.time_boot_ms - att > 1000.0 * sf.stale_state_s:
            return f"attitude stale by {(state.time_boot_ms - att) / 1000.0:.2f} s"
        hb = self.client.last_heartbeat_monotonic_s
        if hb is not None and time.monotonic() - hb > sf.stale_heartbeat_s:
            return f"no autopilot heartbeat for {time.monotonic() - hb:.1f} s"
        pos_ned = frames.nwu_to_ned(np.asarray(state.pos_nwu_m, dtype=float))
        lo, hi = np.asarray(sf.geofence_min_ned_m), np.asarray(sf.geofence_max_ned_m)
        if np.any(pos_ned < lo) or np.any(pos_ned > hi):
            return f"vehicle outside the geofence at {np.round(pos_ned, 2).tolist()} (NED)"
        return None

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

    def _request_rates(self) -> None:
        """SET_MESSAGE_INTERVAL for the state messages the cycle needs (ACK checked)."""
        lk = self.cfg.link
        for name, msg_id, rate in (("LOCAL_POSITION_NED", 32, lk.position_rate_hz),
                                   ("ATTITUDE_QUATERNION", 31, lk.attitude_rate_hz),
                                   ("ATTITUDE", 30, lk.attitude_rate_hz),
                                   ("ATTITUDE_TARGET", 83, lk.attitude_target_rate_hz)):
            if rate <= 0.0:
                continue
            try:
                self.client.set_message_interval(msg_id, rate)
                logger.info("asked for %s at %.0f Hz: accepted", name, rate)
            except (CommandDenied, CommandTimeout) as exc:
                logger.warning("asked for %s at %.0f Hz: %s (flying with what it sends)",
                               name, rate, exc)

    def _next_vehicle_cycle(self, last_ms: int, stale_s: float, due_s: float | None
                            ) -> VehicleState | None:
        """Vehicle clock (lockstep): the next step's state, once the step's telemetry is
        complete (its ATTITUDE_TARGET, the last message of a step, arrived; an autopilot
        that sends none is taken as it comes). When the position comes with every step, a
        step whose position was lost is skipped, as the simulator skips waiting for it.
        A state before the cycle is due (``due_s``: a message at its own rate within the
        step) is returned as it comes, for its samples only."""
        deadline = time.monotonic() + stale_s
        while True:
            new = self.client.wait_state_after(last_ms, max(0.0, deadline - time.monotonic()),
                                               newest=True)
            if new is None or self.client.attitude_target_ms is None:
                return new
            if due_s is not None and new.newest_ms / 1000.0 + _DUE_TOLERANCE_S < due_s:
                return new
            if not self.client.wait_attitude_target(new.newest_ms, _STEP_COMPLETE_WAIT_S):
                logger.debug("no ATTITUDE_TARGET for %d ms: cycling without it", new.newest_ms)
            new = self.client.latest_state() or new
            has_position = new.time_boot_ms >= new.newest_ms
            self._pos_hits.append(has_position)
            del self._pos_hits[:-_POSITION_PATTERN_STEPS]
            per_step = sum(self._pos_hits) >= 0.7 * _POSITION_PATTERN_STEPS
            if has_position or not per_step:
                return new
            last_ms = new.newest_ms  # this step's position was lost: wait for the next

    def _next_wall_cycle(self, due_mono_s: float, stop: threading.Event
                         ) -> tuple[VehicleState | None, float]:
        """Wall clock: sleep to PREWARM_LEAD_S before the due time, pre-warm the planner,
        sleep to the due time, then the newest state and the autopilot-clock time the
        cycle stands for (newest stamp plus the time since it arrived)."""
        wait = due_mono_s - PREWARM_LEAD_S - time.monotonic()
        if wait > 0 and not stop.wait(wait):
            self.ctl.prewarm()
        wait = due_mono_s - time.monotonic()
        if wait > 0:
            stop.wait(wait)
        state = self.client.latest_state()
        now = time.monotonic()
        if state is None:
            return None, 0.0
        recv = state.newest_recv_monotonic_s or state.recv_monotonic_s
        return state, state.newest_ms / 1000.0 + max(0.0, now - recv)

    # -- the loop --------------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None, *, hold_on_stop: bool = True,
            ended: Callable[[], bool] | None = None) -> RunResult:
        """Fly until ``stop`` is set or a failsafe ends the run.

        ``ended``: the caller's own end of the run (the demo: its simulator finished); once
        it returns True the loop stops without asking the autopilot for anything.
        """
        self._stop = stop or threading.Event()
        self._ended = ended or (lambda: False)
        loop = self._wait_for_autopilot()
        end = _End("stopped", "stopped")
        switch_s = sys.getswitchinterval()
        if self._wall:
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        try:
            self._start_ingest()
            while (cycle_end := self._cycle(loop, hold_on_stop)) is None:
                pass
            end = cycle_end
        except Exception as exc:  # never a silent stop: hold, then say why
            logger.exception("control loop failed")
            end = self._fail_safe(f"internal error: {type(exc).__name__}: {exc}", loop.last_ms,
                                  "internal_error", hold=hold_on_stop)
        finally:
            self._stop_workers()
            sys.setswitchinterval(switch_s)
        return self._finish(end, loop.last_ms)

    def _last_step_before_power_off(self, loop: _Loop) -> bool:
        """The autopilot is powering off (and nothing else ends the run) but a state it
        sent before saying so is not flown yet: fly it, so that the log ends with the
        autopilot's last step however the reader and the cycle interleave."""
        if not self.client.powering_off or self._stop.is_set() or self._ended():
            return False
        st = self.client.latest_state()
        return st is not None and st.newest_ms > loop.last_ms

    def _quit(self) -> bool:
        return self._stop.is_set() or self._ended() or self.client.powering_off

    def _wait_for_autopilot(self) -> _Loop:
        """The first heartbeat, the state rates asked for, the first state: streaming."""
        hb = None
        timeout_s = self.cfg.link.heartbeat_timeout_s
        deadline = time.monotonic() + timeout_s
        while hb is None and time.monotonic() < deadline and not self._quit():
            hb = self.client.wait_heartbeat(min(0.5, max(0.0, deadline - time.monotonic())))
        if hb is None:
            self.safety.to(FlightState.STOPPED, "no autopilot heartbeat")
            if self._ended():
                raise LinkError("the run ended before the autopilot's first heartbeat")
            if self._stop.is_set():
                raise LinkError("stopped before the autopilot's first heartbeat")
            raise LinkError(f"no autopilot heartbeat within {timeout_s} s "
                            f"on {self.cfg.link.connect}")
        self._request_rates()
        reboots = self.client.reboots
        state = self.client.wait_state_after(-1, timeout_s)
        if state is None:
            raise LinkError("autopilot sends heartbeats but no LOCAL_POSITION_NED")
        self.safety.to(FlightState.STREAMING, "vehicle state received", state.time_boot_ms)
        self._stream_start_s = state.time_boot_ms / 1000.0
        return _Loop(state=state, reboots=reboots, due_mono_s=time.monotonic())

    def _start_ingest(self) -> None:
        """On the wall clock obstacle samples reach the tracker as they arrive, on a worker
        thread, so the cycle only predicts; in lockstep the cycle ingests them at once."""
        if not self._wall:
            return
        self._ingest_thread = threading.Thread(target=self._ingest_loop, name="track-ingest",
                                               daemon=True)
        self._ingest_thread.start()

    def _ingest_loop(self) -> None:
        try:
            while not self._ingest_done.is_set():
                batch = self.client.wait_obstacles(_INGEST_WAIT_S)
                if batch:
                    self.ctl.ingest(batch)
        except Exception as exc:  # the cycle sees it and fails safe
            logger.exception("obstacle ingest failed")
            self._ingest_error = exc

    def _stop_workers(self) -> None:
        self._ingest_done.set()
        if self._ingest_thread is not None:
            self._ingest_thread.join(timeout=1.0)
        if self._commands is not None:
            self._commands.shutdown(wait=False, cancel_futures=True)

    def _next_state(self, loop: _Loop) -> tuple[VehicleState | None, float]:
        """The state this cycle flies on (None: stale) and the autopilot-clock time it
        stands for."""
        sf = self.cfg.safety
        if self._wall:
            new, cycle_t = self._next_wall_cycle(loop.due_mono_s, self._stop)
            loop.due_mono_s = max(loop.due_mono_s + self.ctl.pcfg.ts_s,
                                  time.monotonic() + 0.2 * self.ctl.pcfg.ts_s)
            if new is not None and time.monotonic() - new.recv_monotonic_s > sf.stale_state_s:
                new = None
            return new, cycle_t
        new = self._next_vehicle_cycle(loop.last_ms, sf.stale_state_s, loop.next_due_s)
        return new, 0.0 if new is None else new.newest_ms / 1000.0

    def _fail_safe(self, reason: str, time_boot_ms: int, outcome: str = "failsafe", *,
                   hold: bool = True) -> _End:
        """FAILSAFE with ``reason``; HOLD is asked for (with ``hold``) only if we were
        commanding."""
        was_flying = self.safety.state == FlightState.OFFBOARD
        self.safety.to(FlightState.FAILSAFE, reason, time_boot_ms)
        if hold and was_flying:  # a vehicle we never commanded stays in its mode
            self._request_failsafe_mode(reason)
        return _End(reason, outcome)

    def _cycle(self, loop: _Loop, hold_on_stop: bool) -> _End | None:
        """One cycle: the next state, its checks, the controller, the command, the log.
        Returns how the run ends, or None to go on."""
        if self._quit() and not self._last_step_before_power_off(loop):
            if self.client.powering_off:  # nothing to hold: it is shutting down
                return _End(POWER_OFF_REASON, "stopped")
            if hold_on_stop and self.safety.state == FlightState.OFFBOARD and not self._ended():
                self._request_failsafe_mode("stop requested")
            return _End("stop requested", "stopped")
        if self._ingest_error is not None:
            raise RuntimeError(f"obstacle ingest failed: {self._ingest_error}")
        new, cycle_t = self._next_state(loop)
        if self._quit() and (new is None or self._stop.is_set() or self._ended()):
            return None  # the next call says how it ends
        if new is None:
            self._hold_after_s = time.monotonic() - loop.state.recv_monotonic_s
            return self._fail_safe(f"vehicle state stale for {self.cfg.safety.stale_state_s} s",
                                   loop.last_ms)
        if self.client.reboots != loop.reboots:
            reason = ("autopilot rebooted (its clock went back to "
                      f"{new.time_boot_ms} ms): stopped commanding")
            logger.error("%s", reason)
            return _End(reason, "reboot")
        unsafe = self._unsafe(new)
        if unsafe is not None:
            return self._fail_safe(unsafe, new.time_boot_ms)
        state, loop.state, loop.last_ms = new, new, new.newest_ms
        started = time.monotonic() if self._wall else (
            state.newest_recv_monotonic_s or state.recv_monotonic_s)
        meas = () if self._wall else self.client.drain_obstacles()
        t = cycle_t
        if not self._wall:
            ts = self.ctl.pcfg.ts_s
            if loop.next_due_s is not None and t + _DUE_TOLERANCE_S < loop.next_due_s:
                self.ctl.ingest(meas)
                return None
            loop.next_due_s = t + ts if loop.next_due_s is None or t - loop.next_due_s > ts \
                else loop.next_due_s + ts
        self._cycle_times_s.append(t)
        self.ctl.observe_echoes(self.client.drain_attitude_targets())
        rec = self.ctl.step(state, meas, cycle_time_s=t,
                            in_control=self.safety.state == FlightState.OFFBOARD)
        preempted = self._preempted(state)
        if preempted is not None:
            self.safety.to(FlightState.PREEMPTED, preempted, state.time_boot_ms)
            return _End(preempted, "preempted")
        self._send(rec, state)
        elapsed_ms = (time.monotonic() - started) * 1000.0
        if rec.plan is not None:
            self._solve_ms.append(rec.plan.solve_ms)
            self._overhead_ms.append(max(0.0, elapsed_ms - rec.plan.solve_ms))
        self._cycles += 1
        self.ctl.after_command()
        self._write_log(rec)
        if self.safety.state == FlightState.STREAMING:
            self._engage(state)
            if self.safety.state == FlightState.STOPPED:
                return _End(self.safety.transitions[-1].reason, "refused")
        return None

    def _finish(self, end: _End, last_ms: int) -> RunResult:
        """STOPPED, and what the run did."""
        ended_in = self.safety.state
        if ended_in != FlightState.STOPPED:
            self.safety.to(FlightState.STOPPED, end.reason, last_ms)
        periods = tuple(np.round(1000.0 * np.diff(self._cycle_times_s), 2).tolist())
        rates = self.client.message_rates_hz()
        logger.info("state messages received (Hz): %s", rates)
        return RunResult(final_state=ended_in, reason=end.reason, cycles=self._cycles,
                         solve_ms=tuple(self._solve_ms),
                         overhead_ms=tuple(self._overhead_ms),
                         hold_requested_after_s=self._hold_after_s,
                         transitions=tuple(self.safety.transitions),
                         cycle_period_ms=periods, state_rates_hz=rates,
                         outcome="hold_failed" if self._hold_failed else end.outcome)
