"""Built-in Crazyflie-like quadrotor simulator that speaks MAVLink like PX4.

Run it with ``python -m sim_bridge`` (console script ``sim-bridge``). It binds
UDP 14580 and sends to 127.0.0.1:14540 like PX4 SITL, starts armed and
hovering in AUTO.LOITER at the scenario's hold point, and plays the scenario's
obstacles (each its own MAVLink system, component 25) from OFFBOARD engagement.

With ``--lockstep`` the clock advances one control period (50 ms) per
SET_ATTITUDE_TARGET stamped with the newest vehicle ``time_boot_ms``: each step
sends the obstacle samples stamped <= t_k, then ATTITUDE_QUATERNION, ATTITUDE
and LOCAL_POSITION_NED stamped t_k (then ATTITUDE_TARGET). Commands are
answered at once: one sent before the step's setpoint is handled at t_k, one
sent after it at t_k+1, either way deterministically.

``--vehicle px4_sih`` (a preset in ``presets/``, or any vehicle TOML file) is a
PX4 SIH-like vehicle: PX4's cascaded attitude loops behind a command delay, and
PX4's stream rates (ATTITUDE 100 Hz, LOCAL_POSITION_NED 30 Hz). In lockstep its
position keeps its own 30 Hz schedule and stamps; the step ends with
ATTITUDE_QUATERNION and ATTITUDE stamped t_k.

This package imports nothing from the rest of the project: it is an
independent plant with its own NED/FRD math.
"""
