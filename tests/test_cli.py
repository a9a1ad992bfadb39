"""The `rig` command line: bad input exits 2 naming file, line and field; good input
runs; the bench prints `name: value unit` lines."""

import json
import os
import re
import subprocess

from conftest import RIG, ROOT


def run(*args, timeout=60):
    return subprocess.run([str(RIG), *args], capture_output=True, text=True, timeout=timeout)


EPHEMERAL = ["--api-bind", "127.0.0.1:0", "--api-peer", "none", "--gcs-bind", "127.0.0.1:0", "--gcs-peer", "none"]


def test_world_file_runs_faster_than_real_time():
    r = run("vehicle", "--world", str(ROOT / "fixtures/worlds/gusty-rover.toml"), *EPHEMERAL, "--speed", "50", "--duration", "20")
    assert r.returncode == 0, r.stderr
    assert "stopped at 20.000 s simulated" in r.stdout


def test_bad_wind_csv_names_file_and_line(tmp_path):
    (tmp_path / "wind.csv").write_text("t,north,east,down\n0,0,0,0\n1,2,oops,0\n")
    world = tmp_path / "world.toml"
    world.write_text('[wind]\ncsv = "wind.csv"\n')
    r = run("vehicle", "--world", str(world), *EPHEMERAL, "--duration", "1")
    assert r.returncode == 2, r
    assert "wind.csv" in r.stderr and "line 3" in r.stderr, r.stderr


def test_malformed_world_file_names_line_and_field(tmp_path):
    world = tmp_path / "world.toml"
    world.write_text("seed = 1\n[platform]\ndeck_height_m = 0.3\nspeed = 2\n")
    r = run("vehicle", "--world", str(world), *EPHEMERAL, "--duration", "1")
    assert r.returncode == 2
    assert "world.toml" in r.stderr and "line 4" in r.stderr and "speed" in r.stderr, r.stderr
    world.write_text("[[platform.path]]\nkind = \"arc\"\nradius_m = -1\nangle_deg = 90\nspeed_mps = 1\n")
    r = run("vehicle", "--world", str(world), *EPHEMERAL, "--duration", "1")
    assert r.returncode == 2 and "platform.path[0].radius_m" in r.stderr, r.stderr
    r = run("vehicle", "--world", str(tmp_path / "missing.toml"), *EPHEMERAL)
    assert r.returncode == 2 and "missing.toml" in r.stderr


def test_bad_flags_exit_2():
    assert run("vehicle", "--speed", "-3", *EPHEMERAL).returncode == 2
    assert run("vehicle", "--api-peer", "nowhere", "--duration", "1").returncode == 2
    assert run("no-such-command").returncode == 2
    # A duration that is not a positive number stopped the vehicle at once, exit 0.
    for duration in ["0", "nan", "-1"]:
        r = run("vehicle", *EPHEMERAL, f"--duration={duration}")
        assert r.returncode == 2 and "--duration" in r.stderr and "positive" in r.stderr, (duration, r.stdout, r.stderr)
    r = run("vehicle", *EPHEMERAL, "--wind-speed", "3", "--wind-from", "nan", "--duration", "1")
    assert r.returncode == 2 and "--wind-from NaN" in r.stderr, r.stderr


def test_bench_prints_name_value_unit():
    r = run("bench", "--seconds", "20", timeout=600)
    assert r.returncode == 0, r.stderr
    lines = [l for l in r.stdout.splitlines() if l.strip()]
    assert lines, r.stdout
    # A figure, or a figure that could not be taken here, saying why.
    for line in lines:
        assert re.fullmatch(r"[a-z0-9_]+: -?[0-9.]+ \S+", line) or re.fullmatch(r"[a-z0-9_]+: skipped \(.+\)", line), line
    [real_px4] = [l for l in lines if l.startswith("px4_sitl_real_flight_realtime_factor:")]
    if os.environ.get("PX4_SITL_BIN"):
        assert float(real_px4.split()[1]) > 0.0, real_px4
    else:
        assert real_px4.startswith("px4_sitl_real_flight_realtime_factor: skipped (PX4_SITL_BIN is not set"), real_px4
    factor = float(next(l for l in lines if l.startswith("builtin_vehicle_realtime_factor")).split()[1])
    assert factor > 0.0
    # The agent's figures: its start-up's CPU and `agent bench`'s, under the rig's names.
    agent = ["agent_startup_cpu_ms", "agent_frame_to_setpoint_roi_median_ms", "agent_frame_to_setpoint_full_frame_median_ms", "agent_roi_over_full_frame_median_ratio", "agent_roi_over_full_frame_mean_ratio"]
    for name in ["review_60s_run_s", "dashboard_list_1000_runs_ms", "dashboard_index_one_60s_run_s", "hil_loop_250hz_realtime_factor", *agent]:
        assert float(next(l for l in lines if l.startswith(name + ":")).split()[1]) > 0.0, name


def test_bench_only_saves_and_compares_against_a_saved_result(tmp_path):
    saved = tmp_path / "before.json"
    r = run("bench", "--only", "builtin_vehicle", "--seconds", "5", "--save", str(saved), timeout=300)
    assert r.returncode == 0, r.stderr
    [line] = [l for l in r.stdout.splitlines() if l.strip()]
    assert re.fullmatch(r"builtin_vehicle_realtime_factor: [0-9.]+ x", line), line
    before = json.loads(saved.read_text())
    [figure] = before["figures"]
    assert figure["name"] == "builtin_vehicle_realtime_factor" and figure["unit"] == "x" and figure["value"] > 0
    # The same figure again, with its ratio to the saved one.
    r = run("bench", "--only", "builtin_vehicle", "--seconds", "5", "--against", str(saved), timeout=300)
    assert r.returncode == 0, r.stderr
    m = re.fullmatch(r"builtin_vehicle_realtime_factor: ([0-9.]+) x \(against ([0-9.]+): ([0-9.]+)x\)", r.stdout.strip())
    assert m, r.stdout
    now, then, ratio = map(float, m.groups())
    assert abs(then - figure["value"]) < 0.05 and abs(ratio - now / then) < 0.01, r.stdout
    # Bad input is refused before anything is measured: exit 2, naming what is wrong.
    r = run("bench", "--only", "no_such_figure")
    assert r.returncode == 2 and "--only no_such_figure" in r.stderr and "render_640x480_mono8_ms" in r.stderr, r.stderr
    bad = tmp_path / "bad.json"
    bad.write_text('{"figures": 3}')
    r = run("bench", "--only", "builtin_vehicle", "--against", str(bad))
    assert r.returncode == 2 and str(bad) in r.stderr and r.stdout == "", (r.stdout, r.stderr)
    r = run("bench", "--only", "builtin_vehicle", "--against", str(tmp_path / "missing.json"))
    assert r.returncode == 2 and "missing.json" in r.stderr, r.stderr
