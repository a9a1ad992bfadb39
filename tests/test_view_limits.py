"""scripts/view_limits.py on a real run of the rig (the fast follow test at 2 m/s with
its turn, on the built-in vehicle), checked against what the record holds and what
`rig eval` says of it; and its arithmetic of the rover's path on its own."""

import importlib.util
import json
import math
import subprocess
import sys

from conftest import RIG, ROOT, records

FIXTURES = ROOT / "fixtures"
SCRIPT = ROOT / "scripts" / "view_limits.py"


def load_script():
    spec = importlib.util.spec_from_file_location("view_limits", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def limits(*paths):
    r = subprocess.run([sys.executable, str(SCRIPT), *map(str, paths), "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_the_losses_of_a_fast_follow_run_are_found_and_explained_from_its_record(tmp_path):
    text = (FIXTURES / "scenarios" / "fast" / "follow-2mps-turn.toml").read_text().replace('"../../', f'"{FIXTURES}/')
    scenario = tmp_path / "follow.toml"
    scenario.write_text(text)
    # The fixture fails its 0.99 (exit 1): the figures are what this test is after.
    r = subprocess.run([str(RIG), "run", str(scenario), "--logs", str(tmp_path / "logs"), "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode in (0, 1), r.stdout + r.stderr
    [path] = list((tmp_path / "logs").glob("*.mcap"))
    [result] = json.loads(r.stdout)
    metrics = result["metrics"]

    [figures] = limits(path)
    # The fixture webcam: 640x480 at fx = fy = 600, its image's y along the heading.
    assert figures["half_fov_along_deg"] == round(math.degrees(math.atan(240 / 600)), 1) == 21.8, figures
    assert figures["half_fov_across_deg"] == round(math.degrees(math.atan(320 / 600)), 1) == 28.1, figures
    # The rover's path: up to 2 m/s at 2 m/s^2, a 10 m turn at 2 m/s (0.4 m/s^2), the
    # stop at the world's default 1.5 m/s^2.
    phases = [(p["phase"], p["speed_mps"], p["accel_mps2"]) for p in figures["path"]]
    assert phases == [("speeding up", 2.0, 2.0), ("turning", 2.0, 0.4), ("stopping", 0.0, 1.5)], phases
    assert figures["path"][0]["tilt_deg"] == round(math.degrees(math.atan2(2.0, 9.80665)), 1), figures["path"]

    # The same efficiency and losses as `rig eval`'s.
    assert abs(figures["tracking_efficiency"] - metrics["tracking_efficiency"]) < 1e-9, (figures, metrics)
    assert len(figures["losses"]) == metrics["pad_losses"] >= 1, (figures["losses"], metrics)
    frames = records(path, "/camera/frames")
    for loss in figures["losses"]:
        # The times are rounded to the millisecond; frames are 33 ms apart.
        inside = [f for f in frames if loss["from_s"] + 0.001 < f["capture_time_s"] and (loss["to_s"] is None or f["capture_time_s"] < loss["to_s"] - 0.001)]
        assert inside and not any(f["detected"] for f in inside), loss
    # The rover passes under the vehicle at rest: the first loss, and the truth puts
    # the pad outside the camera's view when it happens.
    first = figures["losses"][0]
    assert first["rover"] == "passing under" and figures["vehicle_speed_at_first_detection_mps"] < 0.5, figures
    assert abs(first["pad_off_axis_image_y_deg"]) > figures["half_fov_along_deg"] or abs(first["pad_off_axis_image_x_deg"]) > figures["half_fov_across_deg"], first
    # The truth's tilt: a vehicle matching a 2 m/s rover leans more than the rover's
    # 2 m/s^2 needs.
    assert figures["vehicle_max_tilt_deg"] > figures["path"][0]["tilt_deg"], figures


def test_the_path_arithmetic_follows_the_worlds_limits():
    view_limits = load_script()
    platform = {
        "max_accel_mps2": 2.0,
        "max_lateral_accel_mps2": 3.0,
        "path": [
            {"kind": "straight", "length_m": 20.0, "speed_mps": 8.0},
            {"kind": "arc", "radius_m": 10.0, "angle_deg": 90.0, "speed_mps": 8.0},
        ],
    }
    rows = view_limits.path_needs(platform)
    # The world slows the rover in the turn to sqrt(3 * 10) = 5.48 m/s, 3 m/s^2 across.
    assert [r["phase"] for r in rows] == ["speeding up", "slowing", "turning", "stopping"], rows
    turn = rows[2]
    assert abs(turn["speed_mps"] - math.sqrt(30.0)) < 1e-9 and abs(turn["accel_mps2"] - 3.0) < 1e-9, turn
    assert abs(turn["tilt_deg"] - math.degrees(math.atan(3.0 / 9.80665))) < 1e-9, turn
    # The slowing into the turn and the stop take the world's default 1.5 m/s^2.
    assert rows[1]["accel_mps2"] == rows[3]["accel_mps2"] == 1.5, rows


def test_a_file_that_is_no_record_is_refused_by_name(tmp_path):
    bad = tmp_path / "not-a-run.mcap"
    bad.write_text("hello")
    r = subprocess.run([sys.executable, str(SCRIPT), str(bad)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and str(bad) in r.stderr and not r.stdout, (r.returncode, r.stdout, r.stderr)
