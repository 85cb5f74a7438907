"""MAVSDK (4.x native binding) flies the simulator in real time like a PX4 SITL."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mavsdk.asyncio import Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync
from mavsdk.component_type import ComponentType

from tests.helpers import free_udp_port

ROOT = Path(__file__).resolve().parents[2]



async def first(agen, timeout_s: float = 5.0):
    try:
        return await asyncio.wait_for(agen.__anext__(), timeout_s)
    finally:
        await agen.aclose()


async def wait_mode(tel: TelemetryAsync, mode: FlightMode, timeout_s: float) -> float:
    """Poll the latest flight mode (plain getters return the newest value)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if await tel.flight_mode() == mode:
            return time.monotonic() - t0
        await asyncio.sleep(0.05)
    raise TimeoutError(f"flight mode {mode.name} not seen within {timeout_s} s")


async def fly(port: int) -> dict:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    out: dict = {}
    async with Mavsdk(cfg) as mavsdk:
        handle = await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=10.0)
        assert system is not None
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        pv = await first(tel.subscribe_position_velocity_ned())
        att = await first(tel.subscribe_attitude_euler())
        out["pos0"] = (pv.position.north_m, pv.position.east_m, pv.position.down_m)
        out["att0"] = (att.roll_deg, att.pitch_deg, att.yaw_deg)
        out["mode0"] = await first(tel.subscribe_flight_mode())
        out["armed0"] = await first(tel.subscribe_armed())
        out["landed0"] = await first(tel.subscribe_landed_state())
        home = await first(tel.subscribe_home(), 8.0)
        pos = await first(tel.subscribe_position())
        out["home"] = (home.latitude_deg, home.longitude_deg)
        out["rel_alt0"] = pos.relative_altitude_m

        await action.arm()
        pitch_deg, yaw_deg = -8.0, 20.0
        level = 0.5 / math.sqrt(math.cos(math.radians(pitch_deg)))  # keeps the height
        await offboard.set_attitude(Attitude(0.0, pitch_deg, yaw_deg, level))
        await offboard.start()
        await wait_mode(tel, FlightMode.OFFBOARD, 3.0)
        await asyncio.sleep(2.0)
        att = await first(tel.subscribe_attitude_euler())
        pv = await first(tel.subscribe_position_velocity_ned())
        out["att1"] = (att.roll_deg, att.pitch_deg, att.yaw_deg)
        out["vel1"] = (pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s)
        out["pos1"] = (pv.position.north_m, pv.position.east_m, pv.position.down_m)

        # Stop streaming by dropping the link (MAVSDK resumes its setpoint stream on any
        # live link), wait past the 1 s loss timeout, then look again from a new link.
        await mavsdk.remove_connection(handle)
        t_drop = time.monotonic()
        await asyncio.sleep(1.6)
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        await wait_mode(tel, FlightMode.HOLD, 3.0)
        out["hold_seen_after_s"] = time.monotonic() - t_drop
        await wait_mode(tel, FlightMode.LAND, 8.0)
        out["land_seen_after_s"] = time.monotonic() - t_drop
    return out


def test_mavsdk_connects_arms_flies_offboard_and_sees_the_failsafe(tmp_path):
    port = free_udp_port()
    summary_path = tmp_path / "summary.json"
    env = dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1")
    sim = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge", "--scenario", "hover", "--bind", "127.0.0.1:0",
         "--target", f"127.0.0.1:{port}", "--duration", "30", "--max-wall-s", "40",
         "--summary-json", str(summary_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        out = asyncio.run(asyncio.wait_for(fly(port), 40.0))
        sim.send_signal(signal.SIGTERM)  # stops cleanly and still writes its summary
        stdout, stderr = sim.communicate(timeout=30)
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.communicate()
    assert sim.returncode == 0, stderr

    # Connected and read PX4-like telemetry: hovering at the hold point, level, in hold.
    n, e, d = out["pos0"]
    assert abs(n) < 0.05 and abs(e) < 0.05 and abs(d + 1.0) < 0.05
    assert all(abs(a) < 1.0 for a in out["att0"])
    assert out["mode0"] == FlightMode.HOLD and out["armed0"] is True
    assert out["landed0"] == LandedState.IN_AIR
    assert out["home"] == (pytest.approx(47.397742), pytest.approx(8.545594))
    assert abs(out["rel_alt0"] - 1.0) < 0.05  # 1 m above home, from GLOBAL_POSITION_INT

    # Responded as commanded: the attitude, and the motion that follows from it in NED.
    roll, pitch, yaw = out["att1"]
    assert abs(roll) < 1.0 and abs(pitch + 8.0) < 1.0 and abs(yaw - 20.0) < 1.0
    vn, ve, vd = out["vel1"]
    speed = math.hypot(vn, ve)
    assert speed > 1.0
    assert abs(math.degrees(math.atan2(ve, vn)) - 20.0) < 5.0  # along the nose
    assert abs(out["pos1"][2] + 1.0) < 0.2 and abs(vd) < 0.3  # level thrust kept the height

    # Setpoint loss: hold after 1 s, then land after the hold time.
    assert out["hold_seen_after_s"] < 3.5
    assert 3.5 < out["land_seen_after_s"] < 6.0

    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary == json.loads(summary_path.read_text())
    assert not summary["lockstep"] and summary["offboard_engaged"]
    assert summary["frames"]["setpoints_applied"] > 20
    assert summary["frames"]["setpoints_rejected"] == 0 and summary["frames"]["rejected"] == 0
    events = {e.split(" ", 1)[1]: float(e.split(" ", 1)[0]) for e in summary["events"]}
    t_on = events["mode AUTO.LOITER -> OFFBOARD (commanded)"]
    t_hold = events["mode OFFBOARD -> AUTO.LOITER (failsafe: offboard setpoints lost)"]
    t_land = events["mode AUTO.LOITER -> AUTO.LAND (failsafe: hold timeout)"]
    assert 3.0 < t_hold - t_on < 5.5  # streamed 2-4 s, then 1 s without setpoints
    assert abs(t_land - t_hold - 3.0) < 0.02
