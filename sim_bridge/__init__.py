"""Built-in Crazyflie-like quadrotor simulator that speaks MAVLink like PX4."""
