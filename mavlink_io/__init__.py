"""The MAVLink wire: connections (UDP, TCP, serial), typed decoding, command encoding,
NED <-> NWU frames."""

from .autopilot import AutopilotClient
from .link import LinkUrl, MavlinkLink
from .px4 import CommandDenied, CommandError, CommandTimeout, px4_mode_name, px4_mode_numbers
from .records import ClientStats, LinkStats, ObstacleMeasurement, TransportStats, VehicleState

__all__ = [
    "AutopilotClient",
    "ClientStats",
    "CommandDenied",
    "CommandError",
    "CommandTimeout",
    "LinkStats",
    "LinkUrl",
    "MavlinkLink",
    "ObstacleMeasurement",
    "TransportStats",
    "VehicleState",
    "px4_mode_name",
    "px4_mode_numbers",
]
