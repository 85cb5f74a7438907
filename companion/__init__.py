"""The offboard companion application: config, CLI, control loop, safety, flight log."""
