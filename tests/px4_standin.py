"""A scripted stand-in for PX4's simulator side, as `../shared/PX4.md` describes it:
it connects to the simulator port (or opens a serial device), sends HEARTBEAT and
SET_MESSAGE_INTERVAL (HIL_STATE_QUATERNION at 5000 us), blocks until the first
HIL_SENSOR, and answers each HIL_SENSOR with HIL_ACTUATOR_CONTROLS stamped with its
time_usec. It checks what it receives as it goes and prints one JSON summary line.

    python px4_standin.py tcp PORT [--sensors N] [--hold-ms MS] [--die-after N] [--hitl/--no-hitl]
    python px4_standin.py fd FD ...      (a pty master already open)
"""

import argparse
import json
import os
import socket
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

ACCEL, GYRO, MAG, BARO = 0x7, 0x38, 0x1C0, 0x1A00


def main():
    p = argparse.ArgumentParser()
    p.add_argument("kind", choices=["tcp", "fd"])
    p.add_argument("where")
    p.add_argument("--sensors", type=int, default=500, help="answer this many HIL_SENSOR, then close")
    p.add_argument("--hold-ms", type=float, default=0.0, help="wait this long before answering one in 50, checking nothing new arrives")
    p.add_argument("--die-after", type=int, default=0, help="exit abruptly after this many sensors (PX4 crashing)")
    p.add_argument("--close-before-death-s", type=float, default=0.0, help="with --die-after: close the link first, and exit this long after (the close reaching the rig before the exit)")
    p.add_argument("--silent-after", type=int, default=0, help="stop answering after this many sensors (PX4 frozen)")
    p.add_argument("--hitl", action=argparse.BooleanOptionalAction, default=True, help="heartbeat says HIL_ENABLED")
    p.add_argument("--throttle", type=float, default=0.5, help="motor command once armed")
    p.add_argument("--mode-when-armed", default="", help="MAIN.SUB: once armed, the heartbeat's custom_mode (a Pixhawk's serial link carries one; PX4 SITL's simulator link does not)")
    args = p.parse_args()

    if args.kind == "tcp":
        deadline = time.monotonic() + 10
        while True:
            try:
                sock = socket.create_connection(("127.0.0.1", int(args.where)), timeout=10)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.0005)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        send, recv = sock.sendall, lambda: sock.recv(65536)
    else:
        fd = int(args.where)
        send = lambda b: os.write(fd, b)
        recv = lambda: os.read(fd, 65536)

    main_mode, _, sub_mode = args.mode_when_armed.partition(".")
    armed_custom_mode = (int(main_mode) << 16 | int(sub_mode or 0) << 24) if main_mode else 0
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.robust_parsing = True
    base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink2.MAV_MODE_FLAG_HIL_ENABLED if args.hitl else 0)
    send(mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, base_mode, 0, mavlink2.MAV_STATE_STANDBY).pack(mav))
    send(mav.command_long_encode(0, 0, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 115, 5000, 0, 0, 0, 0, 0).pack(mav))

    seen = {"sensors": 0, "gps": 0, "states": 0, "acks": 0, "mag": 0, "baro": 0, "problems": []}
    times, gps_times, state_times = [], [], []
    first_sensor_before_gps = None
    sample = {}

    def problem(text):
        if len(seen["problems"]) < 20:
            seen["problems"].append(text)

    answered = 0
    t_wall0 = time.monotonic()
    closed_by_simulator = False
    while answered < args.sensors:
        try:
            data = recv()
        except OSError:
            data = b""
        if not data:
            closed_by_simulator = True
            break
        for m in mav.parse_buffer(data) or []:
            kind = m.get_type()
            if kind == "COMMAND_ACK":
                seen["acks"] += 1
            elif kind == "HIL_GPS":
                seen["gps"] += 1
                gps_times.append(m.time_usec)
                if first_sensor_before_gps is None:
                    first_sensor_before_gps = bool(times)
                if m.fix_type < 3 or m.satellites_visible < 6 or m.eph >= 300 or m.epv >= 500:
                    problem(f"GPS EKF2 would not use: {m}")
                sample["gps"] = {"lat": m.lat, "lon": m.lon, "alt": m.alt, "eph": m.eph, "epv": m.epv, "fix_type": m.fix_type, "satellites": m.satellites_visible}
            elif kind == "HIL_STATE_QUATERNION":
                seen["states"] += 1
                state_times.append(m.time_usec)
                q = m.attitude_quaternion
                if abs(sum(x * x for x in q) - 1.0) > 1e-3:
                    problem(f"quaternion not unit: {q}")
            elif kind == "HIL_SENSOR":
                seen["sensors"] += 1
                if times and m.time_usec != times[-1] + 4000:
                    problem(f"time_usec {m.time_usec} after {times[-1]}: not 4000 us on")
                times.append(m.time_usec)
                bits = m.fields_updated
                if bits & (ACCEL | GYRO) != ACCEL | GYRO:
                    problem(f"accel/gyro group incomplete: {bits:#x}")
                for name, group in (("mag", MAG), ("baro", BARO)):
                    if bits & group not in (0, group):
                        problem(f"{name} group partial: {bits:#x}")
                    if bits & group:
                        seen[name] += 1
                if m.id != 0:
                    problem(f"HIL_SENSOR id {m.id}")
                if bits & BARO:
                    sample["baro"] = {"abs_pressure": m.abs_pressure, "pressure_alt": m.pressure_alt, "temperature": m.temperature}
                if bits & MAG:
                    sample["mag"] = [m.xmag, m.ymag, m.zmag]
                if seen["sensors"] == 1:
                    sample["accel"] = [m.xacc, m.yacc, m.zacc]
                    sample["gyro"] = [m.xgyro, m.ygyro, m.zgyro]
                if args.die_after and seen["sensors"] >= args.die_after:
                    if args.close_before_death_s:
                        sock.close() if args.kind == "tcp" else os.close(fd)
                        time.sleep(args.close_before_death_s)
                    os._exit(3)
                if args.silent_after and seen["sensors"] >= args.silent_after:
                    continue
                if args.hold_ms and seen["sensors"] % 50 == 0:
                    # Lockstep: nothing new may come while this one is unanswered.
                    time.sleep(args.hold_ms / 1000.0)
                    sock_or_fd_has = []
                    if args.kind == "tcp":
                        sock.setblocking(False)
                        try:
                            extra = sock.recv(65536)
                        except BlockingIOError:
                            extra = b""
                        sock.setblocking(True)
                    else:
                        import select
                        extra = os.read(fd, 65536) if select.select([fd], [], [], 0)[0] else b""
                    for e in mav.parse_buffer(extra) or []:
                        if e.get_type() == "HIL_SENSOR":
                            problem(f"HIL_SENSOR {e.time_usec} came before {m.time_usec} was answered")
                armed = seen["sensors"] > 20
                controls = [args.throttle if armed else 0.0] * 4 + [0.0] * 12
                mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
                send(mav.hil_actuator_controls_encode(m.time_usec, controls, mode, 1).pack(mav))
                answered += 1
                if answered % 250 == 0:
                    custom = armed_custom_mode if armed else 0
                    send(mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, base_mode | (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0), custom, mavlink2.MAV_STATE_ACTIVE).pack(mav))
    wall = time.monotonic() - t_wall0
    span_s = (times[-1] - times[0]) * 1e-6 if len(times) > 1 else 0.0
    summary = {
        **{k: v for k, v in seen.items()},
        "first_time_usec": times[0] if times else None,
        "last_time_usec": times[-1] if times else None,
        "gps_hz": (len(gps_times) - 1) / ((gps_times[-1] - gps_times[0]) * 1e-6) if len(gps_times) > 1 else None,
        "state_hz": (len(state_times) - 1) / ((state_times[-1] - state_times[0]) * 1e-6) if len(state_times) > 1 else None,
        "sensor_hz": (len(times) - 1) / span_s if span_s else None,
        "realtime_factor": span_s / wall if wall else None,
        "first_sensor_before_gps": first_sensor_before_gps,
        "closed_by_simulator": closed_by_simulator,
        "sample": sample,
    }
    print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
