"""Signed flights: companion and simulator with one key; unsigned frames refused by both."""

import hashlib
import socket
import time

from pymavlink.dialects.v20 import common as mavlink2

from companion import config as cfgmod
from companion.config import CompanionConfig
from companion.demo import fly, load_scenario
from mavlink_io import AutopilotClient
from mavlink_io.signing import SigningKey
from tests.integration.test_sim_lockstep import ServerThread

PASSPHRASE = "signed flights only"


def test_a_signed_flight_flies_as_an_unsigned_one(tmp_path, shared_planner):
    key = tmp_path / "vehicle.key"
    key.write_text(PASSPHRASE)
    base = fly(load_scenario("projectile"), CompanionConfig(), out_dir=tmp_path / "plain",
               planner=shared_planner)
    cfg = cfgmod.replace(CompanionConfig(), link={"signing_key_file": str(key)})
    signed = fly(load_scenario("projectile"), cfg, out_dir=tmp_path / "signed",
                 planner=shared_planner)
    assert signed["obstacles"] == base["obstacles"]  # same flight, bit for bit
    frames = signed["sim"]["frames"]
    assert frames["rejected"] == 0 and frames["setpoints_applied"] > 50
    assert (key.parent / "vehicle.key.timestamp").is_file()  # the signing clock was kept


def test_the_simulator_refuses_unsigned_and_wrong_key_commands(tmp_path):
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.2)
    secret = hashlib.sha256(PASSPHRASE.encode()).digest()
    with ServerThread("hover", rx.getsockname()[1], signing_secret=secret) as sim:
        addr = ("127.0.0.1", sim.server.port)
        plain = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        wrong = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        wrong.signing.secret_key = hashlib.sha256(b"not the key").digest()
        wrong.signing.sign_outgoing = True
        arm = mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)
        for mav in (plain, wrong):
            rx.sendto(arm.pack(mav), addr)
        acks = []
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            try:
                data, _ = rx.recvfrom(65535)
            except TimeoutError:
                continue
            parser = mavlink2.MAVLink(None)
            parser.robust_parsing = True
            acks += [m for m in parser.parse_buffer(data) or [] if m.get_type() == "COMMAND_ACK"]
            assert data[2] & 0x01, "every frame from the simulator is signed"
        assert acks == []  # neither command was answered
        reasons = sim.server.stats.rejected_reasons
        assert reasons.get("bad_signature", 0) == 2, reasons
    rx.close()


def test_a_companion_with_a_key_ignores_an_unsigned_autopilot(tmp_path):
    key = tmp_path / "vehicle.key"
    key.write_text(PASSPHRASE)
    client = AutopilotClient.connect("udpin:127.0.0.1:0", signing=SigningKey.from_file(key))
    try:
        with ServerThread("hover", client.link.local_address[1]):
            assert client.wait_heartbeat(1.5) is None  # its heartbeats never count
            assert client.link.stats().bad_signatures > 0
            assert client.latest_state() is None
    finally:
        client.close()
