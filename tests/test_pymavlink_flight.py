"""pymavlink flies `rig vehicle` as it flies PX4 SITL: arm, take off, offboard in the
body frame, Hold, land, disarm; the offboard rules; bad input."""

import math
import random
import struct
import time

from pymavlink import mavutil

from pymavlink_client import HOLD, OFFBOARD, VELOCITY_ONLY, Client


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
