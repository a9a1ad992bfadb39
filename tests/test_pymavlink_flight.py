"""pymavlink flies `rig vehicle` as it flies PX4 SITL: arm, take off, offboard in the
body frame, Hold, land, disarm; the offboard rules; bad input."""

import math
import os
import random
import struct
import threading
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

OFFBOARD = (6, 0)
HOLD = (4, 3)
VELOCITY_ONLY = 0x0DC7


def custom_mode(main, sub):
    return (main << 16) | (sub << 24)


class Client:
    """A pymavlink ground station with a 1 Hz heartbeat and an optional 20 Hz setpoint
    stream, sent from one thread."""

    def __init__(self, port):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        self.lock = threading.Lock()
        self.setpoint = None
        self.stop = threading.Event()
        self.sender = threading.Thread(target=self._send_loop, daemon=True)
        self.sender.start()
        self.conn.wait_heartbeat(timeout=10)
        assert self.conn.target_system == 1, "no heartbeat from the vehicle"

    def _send_loop(self):
        last_hb = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            with self.lock:
                if now - last_hb >= 1.0:
                    self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                    last_hb = now
                if self.setpoint is not None:
                    frame, mask, vel = self.setpoint
                    self.conn.mav.set_position_target_local_ned_send(
                        0, 1, 1, frame, mask, 0, 0, 0, vel[0], vel[1], vel[2], 0, 0, 0, 0, 0
                    )
            time.sleep(0.05)

    def close(self):
        self.stop.set()
        self.sender.join(timeout=2)

    def send(self, fn, *args):
        with self.lock:
            getattr(self.conn.mav, fn)(*args)

    def recv(self, types, timeout=5.0, condition=None):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.conn.recv_match(type=types, blocking=True, timeout=0.2)
            if m is not None and (condition is None or condition(m)):
                return m
        return None

    def command(self, command, *params, expect=mavutil.mavlink.MAV_RESULT_ACCEPTED):
        """COMMAND_LONG with the usual retries (confirmation counts up), as a GCS does."""
        p = list(params) + [0.0] * (7 - len(params))
        ack = None
        for confirmation in range(3):
            self.send("command_long_send", 1, 1, command, confirmation, *p)
            ack = self.recv("COMMAND_ACK", timeout=1.5, condition=lambda m: m.command == command)
            if ack is not None:
                break
        assert ack is not None, f"no COMMAND_ACK for {command}"
        if expect is not None:
            assert ack.result == expect, f"command {command}: result {ack.result}, expected {expect}"
        return ack

    def set_mode(self, main, sub, expect=mavutil.mavlink.MAV_RESULT_ACCEPTED):
        return self.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, 1, main, sub, expect=expect)

    def wait_mode(self, main, sub, timeout=5.0):
        hb = self.recv("HEARTBEAT", timeout=timeout, condition=lambda m: m.custom_mode == custom_mode(main, sub))
        assert hb is not None, f"mode never became {main}.{sub}"

    def wait_armable(self):
        m = self.recv(
            "SYS_STATUS",
            timeout=10,
            condition=lambda m: m.onboard_control_sensors_health & mavutil.mavlink.MAV_SYS_STATUS_PREARM_CHECK,
        )
        assert m is not None, "never became armable"

    def arm_and_take_off(self, altitude):
        self.wait_armable()
        home = self.recv("HOME_POSITION", timeout=5)
        assert home is not None, "no HOME_POSITION"
        self.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self.command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, home.altitude / 1000 + altitude)
        up = self.recv("GLOBAL_POSITION_INT", timeout=20, condition=lambda m: m.relative_alt > (altitude - 0.3) * 1000)
        assert up is not None, "did not climb to the take-off altitude"
        self.wait_mode(*HOLD, timeout=10)

    def latest(self, kind):
        """The newest message of a kind: reads everything queued, then one more."""
        while self.conn.recv_match(blocking=False) is not None:
            pass
        m = self.recv(kind, timeout=2)
        assert m is not None, f"no {kind}"
        return m

    def local_position(self):
        return self.latest("LOCAL_POSITION_NED")


def test_pymavlink_flies_the_builtin_vehicle(vehicle):
    proc, api, _ = vehicle()
    c = Client(api)
    try:
        c.arm_and_take_off(5.0)
        # Offboard: the stream first (the 2 Hz rule), then the mode.
        c.setpoint = (mavutil.mavlink.MAV_FRAME_BODY_NED, VELOCITY_ONLY, (0, 0, 0))
        time.sleep(1.0)
        c.set_mode(*OFFBOARD)
        c.wait_mode(*OFFBOARD)
        att = c.latest("ATTITUDE")
        start = c.local_position()
        c.setpoint = (mavutil.mavlink.MAV_FRAME_BODY_NED, VELOCITY_ONLY, (2.0, 0, 0))
        time.sleep(4.0)
        end = c.local_position()
        along = (end.x - start.x) * math.cos(att.yaw) + (end.y - start.y) * math.sin(att.yaw)
        assert along > 4.0, f"moved {along:.2f} m along the heading"
        c.set_mode(*HOLD)
        c.wait_mode(*HOLD)
        c.setpoint = None
        c.command(mavutil.mavlink.MAV_CMD_NAV_LAND)
        disarmed = c.recv(
            "HEARTBEAT",
            timeout=40,
            condition=lambda m: not (m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
        )
        assert disarmed is not None, "never disarmed after LAND"
        ext = c.latest("EXTENDED_SYS_STATE")
        assert ext.landed_state == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND
        assert c.local_position().z > -0.2
    finally:
        c.close()


def test_offboard_is_refused_without_a_stream_and_fails_safe_when_it_stops(vehicle):
    proc, api, _ = vehicle()
    c = Client(api)
    try:
        c.arm_and_take_off(4.0)
        c.set_mode(*OFFBOARD, expect=mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
        c.wait_mode(*HOLD)
        c.setpoint = (mavutil.mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY, (0, 0, 0))
        time.sleep(1.0)
        c.set_mode(*OFFBOARD)
        c.wait_mode(*OFFBOARD)
        c.setpoint = None
        stopped = time.monotonic()
        text = c.recv("STATUSTEXT", timeout=5, condition=lambda m: "Failsafe activated" in m.text)
        assert text is not None, "no failsafe after the stream stopped"
        elapsed = time.monotonic() - stopped
        assert 0.8 < elapsed < 2.0, f"failsafe after {elapsed:.2f} s (COM_OF_LOSS_T is 1 s)"
        c.wait_mode(3, 0)  # POSCTL, holding position, as PX4 does without RC
        hb = c.latest("HEARTBEAT")
        assert hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    finally:
        c.close()


def test_parameters_read_and_set(vehicle):
    proc, api, _ = vehicle()
    c = Client(api)
    try:
        c.send("param_request_read_send", 1, 1, b"MPC_XY_VEL_P_ACC", -1)
        v = c.recv("PARAM_VALUE", condition=lambda m: m.param_id == "MPC_XY_VEL_P_ACC")
        assert v is not None and abs(v.param_value - 1.8) < 1e-6
        c.send("param_set_send", 1, 1, b"MPC_XY_VEL_P_ACC", 2.5, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        v = c.recv("PARAM_VALUE", condition=lambda m: m.param_id == "MPC_XY_VEL_P_ACC")
        assert v is not None and abs(v.param_value - 2.5) < 1e-6
        # Integers travel byte-wise, as PX4 sends them.
        c.send("param_request_read_send", 1, 1, b"COM_OBL_RC_ACT", -1)
        v = c.recv("PARAM_VALUE", condition=lambda m: m.param_id == "COM_OBL_RC_ACT")
        assert v.param_type == mavutil.mavlink.MAV_PARAM_TYPE_INT32
        assert struct.unpack("<i", struct.pack("<f", v.param_value))[0] == 0
        c.send("param_request_list_send", 1, 1)
        names = set()
        while True:
            m = c.recv("PARAM_VALUE", timeout=2)
            if m is None:
                break
            names.add(m.param_id)
            if len(names) == m.param_count:
                break
        assert {"MC_ROLL_P", "MPC_Z_VEL_P_ACC", "COM_OF_LOSS_T"} <= names
        # A message interval change is acknowledged and takes effect.
        c.command(mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 200_000)
        c.latest("HEARTBEAT")
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 2.0:
            if c.recv("ATTITUDE", timeout=0.5):
                n += 1
        assert 6 <= n <= 14, f"{n} ATTITUDE in 2 s at 5 Hz"
    finally:
        c.close()


def test_bad_input_leaves_the_vehicle_in_control(vehicle):
    proc, api, _ = vehicle()
    c = Client(api)
    try:
        c.arm_and_take_off(4.0)
        before = c.local_position()
        sock = c.conn.port
        rng = random.Random(5)
        # Random bytes, truncated frames and a frame of a message the dialect lacks.
        for _ in range(200):
            sock.sendto(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))), ("127.0.0.1", api))
        frame = c.conn.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(c.conn.mav)
        for cut in range(1, len(frame)):
            sock.sendto(frame[:cut], ("127.0.0.1", api))
        from pymavlink.dialects.v20 import ardupilotmega as apm

        foreign = apm.MAVLink(None, srcSystem=255, srcComponent=190)
        sock.sendto(apm.MAVLink_ahrs_message(0, 0, 0, 0, 0, 0, 0).pack(foreign), ("127.0.0.1", api))
        # An unknown command gets UNSUPPORTED with its own number.
        ack = c.command(31999, expect=mavutil.mavlink.MAV_RESULT_UNSUPPORTED)
        assert ack.command == 31999
        # NaN and huge setpoints are refused, not flown.
        c.send("set_position_target_local_ned_send", 0, 1, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY, 0, 0, 0, math.nan, 0, 0, 0, 0, 0, 0, 0)
        text = c.recv("STATUSTEXT", timeout=3, condition=lambda m: "rejected" in m.text)
        assert text is not None
        c.send("set_position_target_local_ned_send", 0, 1, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8, 1e30, 1e30, -1e30, 0, 0, 0, 0, 0, 0, 0, 0)
        c.send("set_position_target_local_ned_send", 0, 1, 1, 99, VELOCITY_ONLY, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0)
        time.sleep(2.0)
        after = c.local_position()
        drift = math.dist((before.x, before.y, before.z), (after.x, after.y, after.z))
        assert drift < 0.5, f"drifted {drift:.2f} m after bad input"
        assert c.recv("HEARTBEAT", timeout=2) is not None
        assert proc.proc.poll() is None, "rig died"
    finally:
        c.close()
