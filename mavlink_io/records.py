"""Typed records decoded from the wire (planner frame NWU) and link counters."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)


def _frozen_vec3(value: object, name: str) -> np.ndarray:
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.shape != (3,):
        raise ValueError(f"{name}: expected 3 values, got shape {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class VehicleState:
    """Vehicle state at the autopilot's ``time_boot_ms``, in the planner frame (NWU).

    ``roll_rad``/``pitch_rad``/``yaw_rad`` follow the planner convention (pitch and yaw have
    the opposite sign of PX4's). ``attitude_time_boot_ms`` is the stamp of the attitude
    message used (None before any attitude arrived; the angles are then zero).
    ``autopilot_thrust_norm`` is the throttle of the autopilot's latest ATTITUDE_TARGET
    (what its own controller applies outside OFFBOARD; None if it sends none).
    """

    time_boot_ms: int
    pos_nwu_m: np.ndarray
    vel_nwu_m_s: np.ndarray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    armed: bool
    mode: str
    landed: bool
    recv_monotonic_s: float
    attitude_time_boot_ms: int | None = None
    system_id: int = 1
    autopilot_thrust_norm: float | None = None
    newest_recv_monotonic_s: float | None = None  # receipt of the message behind newest_ms

    def __post_init__(self) -> None:
        object.__setattr__(self, "pos_nwu_m", _frozen_vec3(self.pos_nwu_m, "pos_nwu_m"))
        object.__setattr__(self, "vel_nwu_m_s", _frozen_vec3(self.vel_nwu_m_s, "vel_nwu_m_s"))

    @property
    def t_s(self) -> float:
        """Stamp in seconds on the autopilot's clock."""
        return self.time_boot_ms / 1000.0

    @property
    def newest_ms(self) -> int:
        """The newer of the position's and the attitude's stamp (autopilot clock)."""
        att = self.attitude_time_boot_ms
        return self.time_boot_ms if att is None else max(self.time_boot_ms, att)


@dataclass(frozen=True, eq=False)
class ObstacleMeasurement:
    """One obstacle position sample, planner frame (NWU).

    ``stamp_s`` is the sender's ``time_boot_ms`` in seconds. ``t_vehicle_s`` is the same
    instant on the vehicle's clock: equal to ``stamp_s`` when the tracker shares the
    autopilot's clock (the default), else ``stamp_s`` plus the per-system offset.
    """

    obstacle_id: int
    stamp_s: float
    pos_nwu_m: np.ndarray
    recv_monotonic_s: float
    t_vehicle_s: float = float("nan")
    from_tracks_link: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "pos_nwu_m", _frozen_vec3(self.pos_nwu_m, "pos_nwu_m"))
        if np.isnan(self.t_vehicle_s):
            object.__setattr__(self, "t_vehicle_s", float(self.stamp_s))


@dataclass(frozen=True)
class AttitudeTargetEcho:
    """An ATTITUDE_TARGET: the setpoint the autopilot tracks, at its ``time_boot_ms``
    (q w-x-y-z FRD->NED as on the wire, throttle 0..1)."""

    time_boot_ms: int
    q_wxyz: tuple[float, float, float, float]
    thrust_norm: float


@dataclass(frozen=True)
class LinkStats:
    """Counters of one MavlinkLink."""

    datagrams_rx: int = 0
    bytes_rx: int = 0
    frames_rx: int = 0
    bad_frames: int = 0
    unknown_frames: int = 0
    frames_tx: int = 0
    tx_no_peer: int = 0
    tx_errors: int = 0
    callback_errors: int = 0
    spoofed_frames: int = 0  # claimed the pinned autopilot's ids from another address
    bad_signatures: int = 0  # signing on: unsigned, wrong key, old or replayed timestamp


@dataclass(frozen=True)
class TransportStats:
    """Connection counters of a stream transport (all zero for UDP)."""

    connects: int = 0  # connections made, the first one included
    outages: int = 0  # connections lost (closed, reset, device gone)
    connect_failures: int = 0  # attempts that failed while down
    refused_peers: int = 0  # tcpin: connections refused (a second peer, or another host)


# ClientStats fields that hold a link's or transport's record, not a counter
CLIENT_RECORD_FIELDS = ("link", "tracks_link", "transport", "tracks_transport")


@dataclass(frozen=True)
class ClientStats:
    """Counters of an AutopilotClient (and its links)."""

    link: LinkStats
    tracks_link: LinkStats | None = None
    transport: TransportStats | None = None  # connections of a stream link (None for UDP)
    tracks_transport: TransportStats | None = None
    heartbeats_rx: int = 0
    states: int = 0
    obstacles: int = 0
    obstacles_dropped: int = 0
    ignored_messages: int = 0
    setpoints_sent: int = 0
    setpoints_unsent: int = 0
    heartbeats_sent: int = 0
    commands_sent: int = 0
    command_retries: int = 0
    acks_rx: int = 0
    acks_foreign: int = 0  # addressed to another system or component: dropped
    implausible_states: int = 0  # absurd values or a stamp leap: dropped
    autopilot_reboots: int = 0  # time_boot_ms went back
    obstacles_wrong_component: int = 0  # obstacle ids from another component: dropped
    obstacles_future: int = 0  # stamped beyond the vehicle's clock: dropped
    obstacles_coalesced: int = 0  # closer to the id's previous sample than its rate allows
    state_jumps: int = 0  # position or velocity beyond what the vehicle can do: dropped
