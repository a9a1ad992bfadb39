"""The project's pymavlink client: a ground station or offboard computer as a test
script, for the built-in vehicle (`rig vehicle`) and for real PX4 SITL."""

import math
import os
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
    stream, sent from one thread. `port` is the vehicle's API port (udpout), or
    `address` a pymavlink connection string (PX4 SITL's API link sends to
    `udpin:127.0.0.1:14540+N`); `system` the vehicle's MAVLink system (PX4 instance N
    is system N + 1)."""

    def __init__(self, port=None, address=None, system=1, heartbeat_timeout=10):
        address = address or f"udpout:127.0.0.1:{port}"
        self.system = system
        self.conn = mavutil.mavlink_connection(address, source_system=255, source_component=190)
        self.lock = threading.Lock()
        self.setpoint = None
        self.stop = threading.Event()
        self.sender = threading.Thread(target=self._send_loop, daemon=True)
        self.sender.start()
        # Listening (udpin), the vehicle's first message also says where it is.
        hb = self.recv("HEARTBEAT", timeout=heartbeat_timeout, condition=lambda m: m.get_srcSystem() == system and m.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID)
        assert hb is not None, f"no heartbeat from vehicle system {system} on {address}"

    def _send_loop(self):
        last_hb = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            with self.lock:
                if now - last_hb >= 1.0:
                    self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                    last_hb = now
                if self.setpoint is not None:
                    frame, mask, vel = self.setpoint[:3]
                    pos = self.setpoint[3] if len(self.setpoint) > 3 else (0, 0, 0)
                    self.conn.mav.set_position_target_local_ned_send(
                        0, self.system, 1, frame, mask, pos[0], pos[1], pos[2], vel[0], vel[1], vel[2], 0, 0, 0, 0, 0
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
            self.send("command_long_send", self.system, 1, command, confirmation, *p)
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

    def param_set(self, name, value):
        """PARAM_SET of an INT32 parameter (PX4 sends integers byte-wise in the float),
        read back from the PARAM_VALUE PX4 answers with."""
        as_float = struct.unpack("<f", struct.pack("<i", value))[0]
        for _ in range(3):
            self.send("param_set_send", self.system, 1, name.encode(), as_float, mavutil.mavlink.MAV_PARAM_TYPE_INT32)
            v = self.recv("PARAM_VALUE", timeout=2, condition=lambda m: m.param_id == name)
            if v is not None:
                return struct.unpack("<i", struct.pack("<f", v.param_value))[0]
        raise AssertionError(f"no PARAM_VALUE for {name}")

    def param_get(self, name):
        """An INT32 parameter's value, read with PARAM_REQUEST_READ."""
        for _ in range(3):
            self.send("param_request_read_send", self.system, 1, name.encode(), -1)
            v = self.recv("PARAM_VALUE", timeout=2, condition=lambda m: m.param_id == name)
            if v is not None:
                return struct.unpack("<i", struct.pack("<f", v.param_value))[0]
        raise AssertionError(f"no PARAM_VALUE for {name}")
