#!/usr/bin/env python3
"""Where a follow run's control loop spends its time, from its records alone.

For each run file (MCAP) of a follow test, over the platform's drive (from the rover's
start to the end of the run):

- `sp->vel lag`: the delay that best aligns the vehicle's true north velocity (the
  rig's /truth/state) with the agent's north velocity setpoint (SET_POSITION_TARGET_
  LOCAL_NED on /mavlink, BODY_NED rotated by the true yaw), and the RMS of the
  difference at that delay: how long the flight stack takes to fly what the agent asks.
- `err`: the RMS along-track gap between the drone and the pad (the pure PID's lag is
  speed/kp) and the share of frames with the marker detected after the first.

For a px4-sitl run, from PX4's own ULog (named in the record's `px4` metadata; the
ULog's clock is the rig's simulated time, PX4 being in lockstep):

- `est lag`: the delay that best aligns EKF2's north velocity (vehicle_local_position)
  with the ground truth PX4 logs from the rig's HIL_STATE_QUATERNION
  (vehicle_local_position_groundtruth), the RMS velocity error at zero delay and the
  horizontal position error's RMS about its mean (the EKF's origin is its first GPS
  fix, not the rig's origin);
- `ts lag`: the delay from the agent's setpoint (MCAP) to PX4's trajectory_setpoint
  (ULog, logged at about 5 Hz by the default logger profile);
- `innov`: the RMS of EKF2's GPS velocity and position innovations and the largest
  innovation test ratio of the GPS velocity (above 1 means a rejected measurement).

    .venv/bin/python scripts/follow_loop_latency.py RUN.mcap [RUN.mcap ...] [--json]

Prints one line per run (or JSON). Runs on the built-in vehicle give the first part.
"""

import argparse
import json
import math
import struct
import sys
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

GRID_S = 0.01
MAX_LAG_S = 1.5


def read_record(path):
    truth, setpoints, frames, events = [], [], [], []
    metadata = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _, channel, message in reader.iter_messages(topics=["/truth/state", "/mavlink", "/camera/frames", "/events"]):
            data = json.loads(message.data)
            t = message.log_time * 1e-9
            if channel.topic == "/truth/state":
                truth.append(data)
            elif channel.topic == "/camera/frames":
                frames.append(data)
            elif channel.topic == "/events":
                events.append(data["message"])
            elif data["source"] == "agent" and data["name"] == "SET_POSITION_TARGET_LOCAL_NED":
                setpoints.append((t, data["fields"]))
        f.seek(0)
        for m in make_reader(f).iter_metadata():
            metadata[m.name] = m.metadata
    return truth, setpoints, frames, events, metadata


def yaw_of(quat_wxyz):
    w, x, y, z = quat_wxyz
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def north_setpoints(setpoints, truth_t, truth_yaw):
    """The agent's velocity setpoints in NED: BODY_NED (PX4's reading: body axes rotated
    by the current yaw only) rotated by the true yaw at the time it was sent."""
    out_t, out_v = [], []
    for t, f in setpoints:
        if "VX_IGNORE" in f["type_mask"]:
            continue
        vx, vy = f["vx"], f["vy"]
        if f["coordinate_frame"]["type"] == "MAV_FRAME_BODY_NED":
            yaw = np.interp(t, truth_t, truth_yaw)
            vx, vy = vx * math.cos(yaw) - vy * math.sin(yaw), vx * math.sin(yaw) + vy * math.cos(yaw)
        out_t.append(t)
        out_v.append(vx)
    return np.array(out_t), np.array(out_v)


def best_lag(cause_t, cause_v, effect_t, effect_v, start, stop):
    """The delay d in [0, MAX_LAG_S] minimising the RMS of effect(t + d) - cause(t) over
    [start, stop - d], on a GRID_S grid (cause held between its samples), and that RMS."""
    grid = np.arange(start, stop - MAX_LAG_S, GRID_S)
    if len(grid) < 100 or len(cause_t) < 2 or len(effect_t) < 2:
        return None, None
    index = np.clip(np.searchsorted(cause_t, grid, side="right") - 1, 0, len(cause_t) - 1)
    cause = cause_v[index]
    best = (None, math.inf)
    for step in range(int(MAX_LAG_S / GRID_S) + 1):
        d = step * GRID_S
        rms = float(np.sqrt(np.mean((np.interp(grid + d, effect_t, effect_v) - cause) ** 2)))
        if rms < best[1]:
            best = (d, rms)
    return best


def rms(values):
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    return float(np.sqrt(np.mean(values**2))) if len(values) else None


def analyse(path):
    path = Path(path)
    truth, setpoints, frames, events, metadata = read_record(path)
    result = {"file": str(path), "scenario": metadata.get("run", {}).get("scenario"), "backend": metadata.get("run", {}).get("backend")}
    starts = [e for e in events if e.startswith("platform start:")]
    t = np.array([s["time_s"] for s in truth])
    moving = [s["time_s"] for s in truth if abs(s["platform_vel_ned"][0]) > 1e-6]
    start = float(starts[0].split("drives off at ")[1].split()[0]) if starts else (moving[0] if moving else t[0])
    stop = float(t[-1])
    result["drive_s"] = [round(start, 3), round(stop, 3)]
    vel_n = np.array([s["drone_vel_ned"][0] for s in truth])
    yaw = np.array([yaw_of(s["drone_quat_wxyz"]) for s in truth])
    sp_t, sp_v = north_setpoints(setpoints, t, yaw)
    lag, lag_rms = best_lag(sp_t, sp_v, t, vel_n, start, stop)
    result["setpoint_to_velocity_lag_s"] = lag
    result["setpoint_to_velocity_rms_mps"] = lag_rms
    driving = [s for s in truth if s["time_s"] >= start]
    result["along_track_gap_rms_m"] = rms([s["drone_pos_ned"][0] - s["platform_pos_ned"][0] for s in driving])
    detected = [bool(f.get("detected")) for f in frames]
    if True in detected:
        window = detected[detected.index(True):]
        result["tracking_efficiency"] = sum(window) / len(window)

    px4 = metadata.get("px4")
    if px4 and px4.get("ulog"):
        from pyulog import ULog

        ulog = ULog(str(path.parent / px4["ulog"]), ["vehicle_local_position", "vehicle_local_position_groundtruth", "trajectory_setpoint", "estimator_innovations", "estimator_innovation_test_ratios"])
        topics = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
        est, gt = topics["vehicle_local_position"], topics["vehicle_local_position_groundtruth"]
        # timestamp_sample: when the IMU sample the estimate is for was taken; the
        # estimate is published at `timestamp`. Ground truth is stamped on arrival.
        est_t, gt_t = est["timestamp"] * 1e-6, gt["timestamp"] * 1e-6
        lag_est, _ = best_lag(gt_t, gt["vx"], est_t, est["vx"], start, stop)
        result["estimator_velocity_lag_s"] = lag_est
        in_drive = (est_t >= start) & (est_t <= stop)
        result["estimator_velocity_error_rms_mps"] = rms(est["vx"][in_drive] - np.interp(est_t[in_drive], gt_t, gt["vx"]))
        dx = est["x"][in_drive] - np.interp(est_t[in_drive], gt_t, gt["x"])
        dy = est["y"][in_drive] - np.interp(est_t[in_drive], gt_t, gt["y"])
        result["estimator_position_offset_m"] = [round(float(np.mean(dx)), 3), round(float(np.mean(dy)), 3)]
        result["estimator_position_error_rms_m"] = rms(np.hypot(dx - np.mean(dx), dy - np.mean(dy)))
        result["estimator_sample_to_publish_s"] = float(np.median((est["timestamp"] - est["timestamp_sample"])[in_drive])) * 1e-6
        ts = topics.get("trajectory_setpoint")
        if ts is not None:
            ts_t = ts["timestamp"] * 1e-6
            ok = np.isfinite(ts["velocity[0]"])
            lag_ts, _ = best_lag(sp_t, sp_v, ts_t[ok], ts["velocity[0]"][ok], start, stop)
            result["setpoint_to_trajectory_setpoint_lag_s"] = lag_ts
        innov = topics["estimator_innovations"]
        in_t = (innov["timestamp"] * 1e-6 >= start) & (innov["timestamp"] * 1e-6 <= stop)
        result["gps_velocity_innovation_rms_mps"] = rms(np.hypot(innov["gps_hvel[0]"][in_t], innov["gps_hvel[1]"][in_t]))
        result["gps_position_innovation_rms_m"] = rms(np.hypot(innov["gps_hpos[0]"][in_t], innov["gps_hpos[1]"][in_t]))
        ratios = topics["estimator_innovation_test_ratios"]
        r_t = (ratios["timestamp"] * 1e-6 >= start) & (ratios["timestamp"] * 1e-6 <= stop)
        hvel = np.maximum(ratios["gps_hvel[0]"][r_t], ratios["gps_hvel[1]"][r_t])
        result["gps_velocity_test_ratio_max"] = float(np.nanmax(hvel)) if len(hvel) else None
    return result


def fmt(v, digits=3):
    return "-" if v is None else f"{v:.{digits}f}"


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("records", nargs="+", help="run files (MCAP)")
    parser.add_argument("--json", action="store_true", help="print JSON, one object per run")
    args = parser.parse_args()
    results = []
    for p in args.records:
        try:
            results.append(analyse(p))
        except (OSError, KeyError, ValueError, struct.error, McapError) as e:
            print(f"{p}: cannot analyse: {e}", file=sys.stderr)
            sys.exit(2)
    if args.json:
        print(json.dumps(results, indent=1))
        return
    for r in results:
        line = f"{Path(r['file']).name}: sp->vel lag {fmt(r['setpoint_to_velocity_lag_s'], 2)} s (rms {fmt(r['setpoint_to_velocity_rms_mps'])} m/s), gap rms {fmt(r['along_track_gap_rms_m'], 2)} m, eff {fmt(r.get('tracking_efficiency'))}"
        if "estimator_velocity_lag_s" in r:
            line += (
                f"; est lag {fmt(r['estimator_velocity_lag_s'], 2)} s, vel err {fmt(r['estimator_velocity_error_rms_mps'])} m/s, pos err {fmt(r['estimator_position_error_rms_m'])} m"
                f" (offset {r['estimator_position_offset_m']}), ts lag {fmt(r.get('setpoint_to_trajectory_setpoint_lag_s'), 2)} s,"
                f" innov vel {fmt(r['gps_velocity_innovation_rms_mps'])} m/s pos {fmt(r['gps_position_innovation_rms_m'])} m, test ratio max {fmt(r['gps_velocity_test_ratio_max'], 2)}"
            )
        print(line)


if __name__ == "__main__":
    main()
