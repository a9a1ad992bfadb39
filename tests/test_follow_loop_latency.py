"""scripts/follow_loop_latency.py on a real run of the rig: a follow run on the built-in
vehicle (the figures that need no PX4), checked against what the record holds. The
ULog half runs on real PX4 in tests/test_backends.py (the paper's follow test)."""

import json
import subprocess
import sys

from conftest import RIG, ROOT, records

FIXTURES = ROOT / "fixtures"
SCRIPT = ROOT / "scripts" / "follow_loop_latency.py"


def loop_figures(*paths):
    r = subprocess.run([sys.executable, str(SCRIPT), *map(str, paths), "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_the_loop_of_a_built_in_follow_run_is_measured_from_its_record(tmp_path):
    # The paper's follow test at 0.5 m/s over 8 m, with the 94 deg camera of Table 1.
    text = (FIXTURES / "scenarios" / "paper" / "follow-0.50.toml").read_text().replace('"../../', f'"{FIXTURES}/').replace("length_m = 20.0", "length_m = 8.0")
    scenario = tmp_path / "follow.toml"
    scenario.write_text(text)
    r = subprocess.run([str(RIG), "run", str(scenario), "--logs", str(tmp_path / "logs"), "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    [path] = list((tmp_path / "logs").glob("*.mcap"))
    [result] = json.loads(r.stdout)

    [figures] = loop_figures(path)
    assert figures["backend"] == "builtin" and "estimator_velocity_lag_s" not in figures, figures
    # The drive: from the fixed 6 s start to the run's end (the platform stopped).
    assert figures["drive_s"][0] == 6.0, figures
    # The built-in cascade follows a velocity setpoint with a lag of a few tenths of a
    # second, closely, and the pure PID trails the pad by about speed/kp = 1 m.
    assert 0.2 < figures["setpoint_to_velocity_lag_s"] < 1.0 and figures["setpoint_to_velocity_rms_mps"] < 0.1, figures
    assert 0.7 < figures["along_track_gap_rms_m"] < 1.5, figures
    assert abs(figures["tracking_efficiency"] - result["metrics"]["tracking_efficiency"]) < 1e-9, (figures, result["metrics"])

    # The delay measure finds a known delay in this record's own signal: the true
    # velocity against itself 0.30 s later.
    import importlib.util

    import numpy as np

    spec = importlib.util.spec_from_file_location("follow_loop_latency", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    truth = records(path, "/truth/state")
    t = np.array([s["time_s"] for s in truth])
    vx = np.array([s["drone_vel_ned"][0] for s in truth])
    lag, residual = module.best_lag(t, vx, t + 0.30, vx, figures["drive_s"][0], figures["drive_s"][1])
    assert abs(lag - 0.30) < 0.015 and residual < 0.01, (lag, residual)


def test_a_file_that_is_not_a_record_is_refused_with_exit_2(tmp_path):
    bad = tmp_path / "not-a-record.mcap"
    bad.write_text("hello")
    r = subprocess.run([sys.executable, str(SCRIPT), str(bad)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not-a-record.mcap" in r.stderr, r.stderr
