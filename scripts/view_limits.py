#!/usr/bin/env python3
"""Where a fixed downward camera loses a moving pad, from a run's record alone.

A camera fixed to the body looks along the body's down axis. A multirotor accelerates by
tilting, by atan(a / g) from the vertical; in a turn of radius r at speed v that
acceleration is v^2 / r. Tilted by that much, a camera h above the pad looks
h * tan(tilt) beside the vehicle, and a pad under the vehicle is out of the view once
the tilt (plus the pad's own angle off the vehicle) passes the camera's half field of
view. For each run file (MCAP) this prints:

- the camera's half field of view along and across the body's heading (from the
  recorded camera model and the body-to-camera transform on /tf);
- for each segment of the rover's path (the recorded scenario: its speed, turn radius,
  `max_accel_mps2`, `max_decel_mps2`, `max_lateral_accel_mps2`), the acceleration a
  vehicle riding over the pad needs and the tilt that takes, against the half field of
  view;
- the vehicle's largest tilt and acceleration measured (/truth/state) while it followed
  the rover, and its lean at a steady speed over a steady rover (its drag, the wind), and the rover's speed when the pad was first seen (a pad passing under a
  vehicle at rest: at the vehicle's acceleration a it takes v / a seconds and
  v^2 / (2 a) metres to match it, against a view of 2 h tan(half FOV));
- each loss of the pad after its first detection (/camera/frames `detected`, the gaps
  `rig eval` counts: over 0.25 s), with what the rover was doing (speeding up, slowing,
  turning, steady), the vehicle's tilt and the pad's angle off the camera's axis in the
  image's two directions (the truth projected into the camera) when it was lost;
- the tracking efficiency (as `rig eval`: from the first detection, the share of frames
  with the pad detected).

    .venv/bin/python scripts/view_limits.py RUN.mcap [RUN.mcap ...] [--json]

Errors (an unreadable file, a record without truth or frames) name the file and exit 2.
"""

import argparse
import json
import math
import struct
import sys
import tomllib

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

GRAVITY_MPS2 = 9.80665
# As rig/src/eval.rs: a gap between detections longer than this is a loss.
LOSS_GAP_S = 0.25
# The rover's acceleration (m/s^2) under which it is taken as steady.
STEADY_ACCEL_MPS2 = 0.3


class RecordError(Exception):
    pass


def quat_to_matrix(w, x, y, z):
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def read_record(path):
    truth, frames = [], []
    body_from_camera = None
    attachments = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for _, channel, message in reader.iter_messages(topics=["/truth/state", "/camera/frames", "/tf"]):
                data = json.loads(message.data)
                if channel.topic == "/truth/state":
                    truth.append(data)
                elif channel.topic == "/camera/frames":
                    frames.append(data)
                elif body_from_camera is None:
                    for t in data["transforms"]:
                        if t["parent_frame_id"] == "drone" and t["child_frame_id"] == "camera":
                            q, p = t["rotation"], t["translation"]
                            body_from_camera = (quat_to_matrix(q["w"], q["x"], q["y"], q["z"]), np.array([p["x"], p["y"], p["z"]]))
            for a in reader.iter_attachments():
                attachments[a.name] = a.data.decode()
    except (OSError, McapError, ValueError, KeyError, struct.error) as e:
        raise RecordError(f"{path}: not a readable run record ({e})")
    for what, have in [("/truth/state", truth), ("/camera/frames", frames), ("the drone->camera transform on /tf", body_from_camera), ("the scenario.toml attachment", attachments.get("scenario.toml")), ("the camera.toml attachment", attachments.get("camera.toml"))]:
        if not have:
            raise RecordError(f"{path}: the record has no {what}")
    try:
        scenario = tomllib.loads(attachments["scenario.toml"])
        camera = tomllib.loads(attachments["camera.toml"])
    except tomllib.TOMLDecodeError as e:
        raise RecordError(f"{path}: an attached TOML file does not parse ({e})")
    return truth, frames, body_from_camera, scenario, camera


def half_fov_deg(camera, camera_rotation_in_body):
    """Half field of view (deg) along the body's forward axis and across it: the image
    axis each body axis lies along (the mount may turn the image)."""
    half_x = math.degrees(math.atan((camera["width"] / 2) / camera["fx"]))
    half_y = math.degrees(math.atan((camera["height"] / 2) / camera["fy"]))
    camera_from_body = camera_rotation_in_body.T
    forward_in_camera = camera_from_body @ np.array([1.0, 0.0, 0.0])
    along_is_image_x = abs(forward_in_camera[0]) > abs(forward_in_camera[1])
    return (half_x, half_y) if along_is_image_x else (half_y, half_x)


def tilt_deg(accel_mps2):
    return math.degrees(math.atan2(accel_mps2, GRAVITY_MPS2))


def path_needs(platform):
    """The acceleration each segment of the rover's path asks of a vehicle over it."""
    # The world's defaults (rig/src/world/platform.rs) where the scenario sets none.
    max_accel = platform.get("max_accel_mps2", 1.0)
    max_decel = platform.get("max_decel_mps2", 1.5)
    max_lateral = platform.get("max_lateral_accel_mps2", 1.5)
    rows = []
    speed_before = 0.0
    for i, seg in enumerate(platform.get("path", [])):
        speed = seg.get("speed_mps", speed_before)
        radius = seg.get("radius_m")
        if radius:
            # The world slows the rover so that v^2 / r stays within its lateral limit.
            speed = min(speed, math.sqrt(max_lateral * radius))
        change = speed - speed_before
        if abs(change) > 1e-9:
            a = max_accel if change > 0 else max_decel
            rows.append({"segment": i, "phase": "speeding up" if change > 0 else "slowing", "speed_mps": speed, "radius_m": None, "accel_mps2": a, "tilt_deg": tilt_deg(a)})
        if radius:
            a = speed * speed / radius
            rows.append({"segment": i, "phase": "turning", "speed_mps": speed, "radius_m": radius, "accel_mps2": a, "tilt_deg": tilt_deg(a)})
        speed_before = speed
    if speed_before > 0:
        rows.append({"segment": len(platform.get("path", [])), "phase": "stopping", "speed_mps": 0.0, "radius_m": None, "accel_mps2": max_decel, "tilt_deg": tilt_deg(max_decel)})
    return rows


def analyse(path):
    truth, frames, (camera_rotation, mount), scenario, camera = read_record(path)
    along_deg, across_deg = half_fov_deg(camera, camera_rotation)
    t = np.array([s["time_s"] for s in truth])
    platform_vel = np.array([s["platform_vel_ned"][:2] for s in truth])
    drone_vel = np.array([s["drone_vel_ned"][:2] for s in truth])
    platform_accel = np.gradient(platform_vel, t, axis=0)
    # The vehicle's acceleration over 0.1 s (its velocity is smooth; the rover's path
    # changes its acceleration in steps, which a wider window would smear).
    drone_accel = np.gradient(drone_vel, t, axis=0)

    def rover_phase(i):
        v = platform_vel[i]
        speed = np.linalg.norm(v)
        a = platform_accel[i]
        if speed < 1e-3:
            along, across = np.linalg.norm(a), 0.0
        else:
            u = v / speed
            along, across = float(a @ u), float(abs(u[0] * a[1] - u[1] * a[0]))
        if across > STEADY_ACCEL_MPS2 and across >= abs(along):
            name = "turning"
        elif along > STEADY_ACCEL_MPS2:
            name = "speeding up"
        elif along < -STEADY_ACCEL_MPS2:
            name = "slowing"
        else:
            name = "steady"
        return name, along, across

    def view(i):
        """The vehicle's tilt and the pad centre's angle off the camera's axis (deg,
        along the image's two axes: x, y), from the truth."""
        s = truth[i]
        ned_from_body = quat_to_matrix(*s["drone_quat_wxyz"])
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, ned_from_body[2, 2]))))
        camera_in_ned = np.array(s["drone_pos_ned"]) + ned_from_body @ mount
        pad_in_camera = camera_rotation.T @ (ned_from_body.T @ (np.array(s["platform_pos_ned"]) - camera_in_ned))
        if pad_in_camera[2] <= 1e-6:
            return tilt, None, None, s["platform_pos_ned"][2] - s["drone_pos_ned"][2]
        off_x = math.degrees(math.atan2(pad_in_camera[0], pad_in_camera[2]))
        off_y = math.degrees(math.atan2(pad_in_camera[1], pad_in_camera[2]))
        return tilt, off_x, off_y, s["platform_pos_ned"][2] - s["drone_pos_ned"][2]

    detected = [f["detected"] for f in frames]
    if not any(detected):
        raise RecordError(f"{path}: the pad was never detected (no frame on /camera/frames has `detected`)")
    first = detected.index(True)
    window = detected[first:]
    efficiency = sum(window) / len(window)
    capture = [f["capture_time_s"] for f in frames]
    first_s = capture[first]
    i_first = min(int(np.searchsorted(t, first_s)), len(t) - 1)
    pass_speed = float(np.linalg.norm(platform_vel[i_first]))
    drone_speed_at_first = float(np.linalg.norm(drone_vel[i_first]))

    losses = []
    seen = [capture[i] for i in range(first, len(frames)) if detected[i]]
    gaps = [(a, b) for a, b in zip(seen, seen[1:]) if b - a > LOSS_GAP_S]
    if capture[-1] - seen[-1] > LOSS_GAP_S:
        gaps.append((seen[-1], None))
    for start, end in gaps:
        i = min(int(np.searchsorted(t, start)), len(t) - 1)
        phase, along, across = rover_phase(i)
        # A pad first seen passing under a vehicle much slower than itself and lost
        # straight after (within a second), before the vehicle could match it.
        if not losses and drone_speed_at_first < 0.5 * pass_speed and start - first_s < 1.0:
            phase = "passing under"
        # The first truth sample after the last frame with the pad: where it went.
        j = min(int(np.searchsorted(t, start + 1.0 / camera.get("fps", 30.0))), len(t) - 1)
        tilt, off_x, off_y, height = view(j)
        losses.append({
            "from_s": round(start, 3),
            "to_s": None if end is None else round(end, 3),
            "lost_s": round((end if end is not None else capture[-1]) - start, 3),
            "rover": phase,
            "rover_speed_mps": round(float(np.linalg.norm(platform_vel[i])), 2),
            "rover_accel_along_mps2": round(along, 2),
            "rover_accel_across_mps2": round(across, 2),
            "vehicle_tilt_deg": round(tilt, 1),
            "pad_off_axis_image_x_deg": None if off_x is None else round(off_x, 1),
            "pad_off_axis_image_y_deg": None if off_y is None else round(off_y, 1),
            "camera_height_m": round(height, 2),
        })

    following = t >= first_s
    tilts = [view(i)[0] for i in range(len(t)) if following[i]]
    drone_accel_norm = np.linalg.norm(drone_accel[following], axis=1)
    # The fastest the vehicle sped up over a 0.5 s window while it followed: what its
    # flight stack gives (MPC_ACC_HOR, MPC_TILTMAX_AIR), not a single sample's spike.
    speed = np.linalg.norm(drone_vel, axis=1)
    k = max(1, int(round(0.5 / max(np.median(np.diff(t)), 1e-3))))
    sustained = [(speed[i + k] - speed[i]) / (t[i + k] - t[i]) for i in range(len(t) - k) if following[i]]
    vehicle_accel = max(sustained) if sustained else float("nan")
    # The vehicle's own lean at a steady speed over a steady rover (its drag, and the
    # wind's): what a fixed camera must see past even when nothing accelerates.
    steady = {}
    for i in range(len(t)):
        rover_speed = float(np.linalg.norm(platform_vel[i]))
        if following[i] and rover_speed > 0.5 and rover_phase(i)[0] == "steady" and abs(float(np.linalg.norm(drone_vel[i])) - rover_speed) < 0.1 * rover_speed:
            steady.setdefault(round(rover_speed), []).append(view(i)[0])
    steady_tilt = {f"{v:g}": round(float(np.median(tilts_at)), 1) for v, tilts_at in sorted(steady.items()) if len(tilts_at) >= 10}
    fov_height_m = 2 * abs(truth[i_first]["platform_pos_ned"][2] - truth[i_first]["drone_pos_ned"][2]) * math.tan(math.radians(along_deg))
    return {
        "file": str(path),
        "scenario": scenario.get("name"),
        "half_fov_along_deg": round(along_deg, 1),
        "half_fov_across_deg": round(across_deg, 1),
        "path": [{**r, "accel_mps2": round(r["accel_mps2"], 2), "tilt_deg": round(r["tilt_deg"], 1), "over_half_fov_along": r["tilt_deg"] > along_deg, "over_half_fov_across": r["tilt_deg"] > across_deg} for r in path_needs(scenario.get("platform", {}))],
        "first_detection_s": round(first_s, 3),
        "rover_speed_at_first_detection_mps": round(pass_speed, 2),
        "vehicle_speed_at_first_detection_mps": round(drone_speed_at_first, 2),
        "view_along_at_first_detection_m": round(fov_height_m, 2),
        "vehicle_max_tilt_deg": round(max(tilts), 1),
        "steady_tilt_deg_by_speed_mps": steady_tilt,
        "vehicle_peak_accel_mps2": round(float(drone_accel_norm.max()), 2),
        "vehicle_sustained_accel_mps2": round(float(vehicle_accel), 2),
        # A pad passing under a vehicle at rest: the time and distance to match its
        # speed at the vehicle's sustained acceleration, and the least time to be back
        # over it (a double integrator's minimum-time intercept: v (1 + sqrt 2) / a).
        "match_time_s": round(pass_speed / vehicle_accel, 2) if vehicle_accel > 0 else None,
        "match_distance_m": round(pass_speed ** 2 / (2 * vehicle_accel), 2) if vehicle_accel > 0 else None,
        "least_time_back_over_s": round(pass_speed * (1 + math.sqrt(2)) / vehicle_accel, 2) if vehicle_accel > 0 else None,
        "losses": losses,
        "time_lost_s": round(sum(loss["lost_s"] for loss in losses), 3),
        "tracked_s": round(capture[-1] - first_s, 3),
        "tracking_efficiency": efficiency,
    }


def print_text(r):
    print(f"{r['file']}: {r['scenario']}")
    print(f"  camera half FOV: {r['half_fov_along_deg']} deg along the heading, {r['half_fov_across_deg']} deg across")
    print("  rover path: phase, speed, radius, acceleration needed, tilt needed")
    for p in r["path"]:
        radius = "-" if p["radius_m"] is None else f"{p['radius_m']:g} m"
        over = "over both" if p["over_half_fov_along"] and p["over_half_fov_across"] else ("over along" if p["over_half_fov_along"] else "within")
        print(f"    {p['phase']:<12} {p['speed_mps']:5.2f} m/s  r {radius:<6} {p['accel_mps2']:5.2f} m/s^2  tilt {p['tilt_deg']:5.1f} deg ({over})")
    print(f"  first seen at {r['first_detection_s']} s, rover {r['rover_speed_at_first_detection_mps']} m/s, vehicle {r['vehicle_speed_at_first_detection_mps']} m/s; view along {r['view_along_at_first_detection_m']} m")
    print(f"  vehicle: tilt up to {r['vehicle_max_tilt_deg']} deg, sustained acceleration {r['vehicle_sustained_accel_mps2']} m/s^2: matches the rover in {r['match_time_s']} s over {r['match_distance_m']} m, back over it in {r['least_time_back_over_s']} s at best")
    if r["steady_tilt_deg_by_speed_mps"]:
        print("  vehicle's lean over the rover at a steady speed: " + ", ".join(f"{v} m/s {d} deg" for v, d in r["steady_tilt_deg_by_speed_mps"].items()))
    for loss in r["losses"]:
        to = "end" if loss["to_s"] is None else f"{loss['to_s']:.2f}"
        print(f"    lost {loss['from_s']:6.2f}-{to:>6} s ({loss['lost_s']:.2f} s): rover {loss['rover']} at {loss['rover_speed_mps']} m/s (along {loss['rover_accel_along_mps2']}, across {loss['rover_accel_across_mps2']} m/s^2), tilt {loss['vehicle_tilt_deg']} deg, pad off axis x {loss['pad_off_axis_image_x_deg']} y {loss['pad_off_axis_image_y_deg']} deg at {loss['camera_height_m']} m")
    print(f"  lost {r['time_lost_s']} s of {r['tracked_s']} s; tracking efficiency {r['tracking_efficiency']:.3f}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    try:
        results = [analyse(p) for p in args.runs]
    except RecordError as e:
        print(f"view_limits: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        for r in results:
            print_text(r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
