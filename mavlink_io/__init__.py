"""The MAVLink wire: connections, typed decoding, command encoding, NED <-> NWU frames."""
