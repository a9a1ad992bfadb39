"""Sensor faults through the rig's sensor models, end to end: a px4-sitl run whose
`px4` is the stand-in (`tests/px4-hil-client`, which flies on the simulator's ground
truth, so the faults change what PX4 is told and not the flight). Each fault is
checked in the record where PX4 would see it: the simulator's HIL_SENSOR and HIL_GPS
against the ground truth it sends beside them (HIL_STATE_QUATERNION), inside and
outside the fault's window. PX4's own failure injection goes to PX4 as a ground
station's MAV_CMD_INJECT_FAILURE. With PX4_SITL_BIN set, real PX4 reacts to a lost
GPS and to its own GPS-off failure."""

import json
import math
import os

import numpy as np
import pytest

from conftest import ROOT, records, run_end
from test_backends import rig_run, scenario

FIXTURES = ROOT / "fixtures"
PX4_HIL_CLIENT = ROOT / "tests" / "px4-hil-client"
PX4_SITL_BIN = os.environ.get("PX4_SITL_BIN")
G = 9.80665
METRES_PER_E7_DEG_LAT = 6_378_137.0 * math.pi / 180 * 1e-7

FAULTS = """
[[faults]]
kind = "gps_glitch"
target = "gps"
at_s = 3.0
duration_s = 2.0
params = { north_m = 20.0 }

[[faults]]
kind = "mag_interference"
target = "mag"
at_s = 3.0
duration_s = 2.0
params = { gauss = 0.3 }

[[faults]]
kind = "imu_bias"
target = "imu"
at_s = 3.0
duration_s = 2.0
params = { accel_z_mps2 = 0.8, gyro_z_rads = 0.2 }

[[faults]]
kind = "gps_degraded"
target = "gps"
at_s = 5.5
duration_s = 2.0
params = { eph_m = 8.0, satellites = 4 }

[[faults]]
kind = "baro_drift"
target = "baro"
at_s = 5.5
duration_s = 2.0
params = { rate_mps = 1.0 }

[[faults]]
kind = "gps_loss"
target = "gps"
at_s = 8.0
duration_s = 2.0

[[faults]]
kind = "baro_freeze"
target = "baro"
at_s = 8.0
duration_s = 2.0

[[faults]]
kind = "loss"
target = "agent<->vehicle"
at_s = 1.0
duration_s = 1.0
params = { probability = 0.3 }

[[faults]]
kind = "px4_failure"
target = "px4"
at_s = 10.0
duration_s = 1.0
params = { unit = "SENSOR_GPS", failure = "OFF" }
"""


def simulator_messages(path):
    """HIL_SENSOR, HIL_GPS and HIL_STATE_QUATERNION as the simulator sent them, each
    with its time (seconds)."""
    out = {"HIL_SENSOR": [], "HIL_GPS": [], "HIL_STATE_QUATERNION": []}
    for m in records(path, "/mavlink"):
        if m["source"] == "simulator" and m["name"] in out:
            f = m["fields"]
            out[m["name"]].append((f["time_usec"] * 1e-6, f))
    return out


@pytest.fixture(scope="module")
def faulted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sensor-faults")
    # The still-pad landing of the backend tests, flown long enough for the faults.
    r, logs = rig_run(tmp, scenario(tmp, "sensor-faults", f'kind = "px4-sitl"\npx4 = "{PX4_HIL_CLIENT}"', extra=FAULTS), timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    [path] = list(logs.glob("sensor-faults-*.mcap"))
    return path, simulator_messages(path)


def nearest_truth(truth, t):
    times = np.array([s for s, _ in truth])
    return truth[int(np.argmin(np.abs(times - t)))][1]


def in_window(samples, start, end):
    return [(t, f) for t, f in samples if start <= t < end]


def rotate(q, v, inverse=False):
    """v rotated by the unit quaternion q (w, x, y, z): NED from body, or back."""
    w, x, y, z = q
    if inverse:
        x, y, z = -x, -y, -z
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return r @ np.asarray(v)


def test_every_sensor_fault_starts_and_ends_on_time(faulted):
    path, _ = faulted
    events = [(e["kind"], e["event"], round(e["time_s"], 3)) for e in records(path, "/faults")]
    for kind, start, end in [("gps_glitch", 3.0, 5.0), ("mag_interference", 3.0, 5.0), ("imu_bias", 3.0, 5.0), ("gps_degraded", 5.5, 7.5), ("baro_drift", 5.5, 7.5), ("gps_loss", 8.0, 10.0), ("baro_freeze", 8.0, 10.0), ("px4_failure", 10.0, 11.0), ("loss", 1.0, 2.0)]:
        assert (kind, "start", start) in events and (kind, "end", end) in events, (kind, events)
    assert run_end(path)["time_s"] > 11.5, "the flight outlasts the faults"


def test_gps_faults_move_degrade_and_lose_the_fix_px4_is_sent(faulted):
    _, m = faulted
    truth = m["HIL_STATE_QUATERNION"]
    # A fix leaves the receiver 100 ms after it was taken: a fault's fixes leave from
    # 0.1 s after its start to 0.1 s after its end.

    def north_error(t, f):
        return (f["lat"] - nearest_truth(truth, t - 0.1)["lat"]) * METRES_PER_E7_DEG_LAT

    clean = [north_error(t, f) for t, f in in_window(m["HIL_GPS"], 1.0, 3.0)]
    glitched = [north_error(t, f) for t, f in in_window(m["HIL_GPS"], 3.11, 5.09)]
    after = [north_error(t, f) for t, f in in_window(m["HIL_GPS"], 5.11, 5.5)]
    assert clean and glitched and after
    assert max(map(abs, clean)) < 2.0 and max(map(abs, after)) < 2.0, (clean, after)
    assert all(abs(e - 20.0) < 2.0 for e in glitched), glitched
    degraded = in_window(m["HIL_GPS"], 5.61, 7.59)
    assert degraded and all(f["eph"] == 800 and f["satellites_visible"] == 4 and f["fix_type"] == 3 for _, f in degraded)
    assert np.std([north_error(t, f) for t, f in degraded]) > 3.0, "a degraded fix scatters"
    assert all(f["eph"] < 200 and f["satellites_visible"] == 12 for _, f in in_window(m["HIL_GPS"], 1.0, 3.0))
    lost = in_window(m["HIL_GPS"], 8.11, 10.09)
    assert lost and all(f["fix_type"] == 1 and f["satellites_visible"] == 0 for _, f in lost)
    assert all(f["fix_type"] == 3 for _, f in in_window(m["HIL_GPS"], 10.11, 11.0)), "back at the end"


def test_magnetometer_interference_and_an_imu_bias_step_show_against_the_truth(faulted):
    _, m = faulted
    truth = m["HIL_STATE_QUATERNION"]
    with_mag = [(t, f) for t, f in m["HIL_SENSOR"] if abs(f["xmag"]) + abs(f["ymag"]) + abs(f["zmag"]) > 0]
    q_of = lambda t: nearest_truth(truth, t)["attitude_quaternion"]
    body = lambda f: np.array([f["xmag"], f["ymag"], f["zmag"]])
    field_ned = np.mean([rotate(q_of(t), body(f)) for t, f in in_window(with_mag, 1.0, 3.0)], axis=0)
    residual = lambda lo, hi: np.mean([body(f) - rotate(q_of(t), field_ned, inverse=True) for t, f in in_window(with_mag, lo, hi)], axis=0)
    assert np.allclose(residual(3.02, 5.0), [0.0, 0.3, 0.0], atol=0.03), residual(3.02, 5.0)
    assert np.allclose(residual(5.02, 7.0), [0.0, 0.0, 0.0], atol=0.03), residual(5.02, 7.0)

    def imu_error(lo, hi):
        rows = []
        for t, f in in_window(m["HIL_SENSOR"], lo, hi):
            s = nearest_truth(truth, t)
            rows.append([f["zacc"] - s["zacc"] * G / 1000, f["zgyro"] - s["yawspeed"]])
        return np.mean(rows, axis=0)

    assert np.allclose(imu_error(3.02, 5.0), [0.8, 0.2], atol=[0.15, 0.02]), imu_error(3.02, 5.0)
    assert np.allclose(imu_error(1.0, 3.0), [0.0, 0.0], atol=[0.15, 0.02]), imu_error(1.0, 3.0)


def test_the_barometer_drifts_then_freezes(faulted):
    _, m = faulted
    truth = m["HIL_STATE_QUATERNION"]
    with_baro = [(t, f) for t, f in m["HIL_SENSOR"] if f["abs_pressure"] > 0]
    error = lambda t, f: f["pressure_alt"] - nearest_truth(truth, t)["alt"] / 1000
    baseline = np.mean([error(t, f) for t, f in in_window(with_baro, 4.5, 5.5)])
    for t, f in in_window(with_baro, 5.6, 7.5):
        assert abs(error(t, f) - baseline - (t - 5.5)) < 0.5, (t, error(t, f) - baseline)
    assert abs(np.mean([error(t, f) for t, f in in_window(with_baro, 7.6, 8.0)]) - baseline) < 0.3, "the drift is gone at its end"
    frozen = {f["pressure_alt"] for _, f in in_window(with_baro, 8.01, 10.0)}
    assert len(frozen) == 1, "the same reading again"
    assert len({f["pressure_alt"] for _, f in in_window(with_baro, 10.01, 11.0)}) > 5


def test_px4s_own_failure_injection_goes_to_px4_as_a_ground_stations_command(faulted):
    path, _ = faulted
    commands = [m for m in records(path, "/mavlink") if m["name"] == "COMMAND_LONG" and m["fields"]["command"]["type"] == "MAV_CMD_INJECT_FAILURE"]
    assert [(c["source"], c["destination"], c["system_id"], c["fields"]["param1"], c["fields"]["param2"]) for c in commands] == [("gcs", "px4", 255, 4.0, 1.0), ("gcs", "px4", 255, 4.0, 0.0)]
    # The stand-in is the built-in flight stack, which does not inject failures: it
    # says so, and its answer comes back through the router.
    acks = [m for m in records(path, "/mavlink") if m["name"] == "COMMAND_ACK" and m["source"] == "px4" and m["fields"]["command"]["type"] == "MAV_CMD_INJECT_FAILURE"]
    assert acks, "PX4's side answered"


@pytest.mark.skipif(not PX4_SITL_BIN, reason="needs a PX4 SITL build: set PX4_SITL_BIN (see README)")
@pytest.mark.parametrize("fixture", ["gps-loss-descent", "inject-gps-off"])
def test_real_px4_reacts_to_a_lost_gps(tmp_path, fixture):
    r, logs = rig_run(tmp_path, FIXTURES / "px4" / "faults" / f"{fixture}.toml", timeout=1200)
    [evaluation] = json.loads(r.stdout)
    path = evaluation["file"]
    [start] = [e for e in records(path, "/faults") if e["event"] == "start"]
    assert "DESCEND" in start["reason"]
    console = [line["message"] for line in records(path, "/px4/log")]
    texts = [m["fields"]["text"] for m in records(path, "/mavlink") if m["name"] == "STATUSTEXT" and m["source"] == "px4"]
    if fixture == "inject-gps-off":
        acks = [m for m in records(path, "/mavlink") if m["name"] == "COMMAND_ACK" and m["source"] == "px4" and m["fields"]["command"]["type"] == "MAV_CMD_INJECT_FAILURE"]
        assert acks and all(a["fields"]["result"]["type"] == "MAV_RESULT_ACCEPTED" for a in acks), acks
        assert any("CMD_INJECT_FAILURE, GPS off" in line for line in console), console[-40:]
    else:
        lost = [m for m in records(path, "/mavlink") if m["name"] == "HIL_GPS" and m["source"] == "simulator" and m["fields"]["time_usec"] * 1e-6 > start["time_s"] + 0.11]
        assert lost and all(m["fields"]["fix_type"] == 1 for m in lost)
    assert not evaluation["metrics"]["crashed"], (evaluation, texts)


def test_link_faults_act_on_px4s_legs_as_on_the_built_in_vehicles(faulted):
    """The router is every backend's: here "vehicle" is PX4, and the loss shows in the
    messages' fates and in /run/end's counts of both directions."""
    path, _ = faulted
    [loss] = {e["index"] for e in records(path, "/faults") if e["kind"] == "loss"}
    links = {(c["source"], c["destination"]): c for c in run_end(path)["links"]}
    for direction in [("agent", "px4"), ("px4", "agent")]:
        counts = links[direction]
        fates = [m["fault"] for m in records(path, "/mavlink") if (m["source"], m["destination"]) == direction and m.get("fault")]
        dropped = sum(f["outcome"] == "dropped" for f in fates)
        assert counts["dropped"] == dropped > 0, (direction, counts, dropped)
        assert all(f["faults"] == [loss] for f in fates), "the loss and nothing else"


def test_a_pixhawk_in_hitl_gets_the_same_sensor_faults_over_its_serial_cable(tmp_path):
    """The pixhawk backend shares the simulator side with px4-sitl: a GPS glitch and a
    frozen barometer reach the board (the stand-in on a pty pair) in its HIL_GPS and
    HIL_SENSOR, in the fault's window of the board's paced flight."""
    from conftest import RigProcess
    from test_backends import SerialCable

    cable = SerialCable()
    board = RigProcess(["hil-client", "--serial", cable.names[1], "--hitl"], tmp_path)
    faults = """
[[faults]]
kind = "gps_glitch"
target = "gps"
at_s = 4.0
duration_s = 2.0
params = { east_m = -15.0 }

[[faults]]
kind = "baro_freeze"
target = "baro"
at_s = 4.0
duration_s = 2.0
"""
    try:
        board.wait_for_line("connected ")
        path_scenario = scenario(tmp_path, "pixhawk-faults", f'kind = "pixhawk"\nserial = "{cable.names[0]}"\nbaud = 921600', duration_s=30, extra=faults)
        r, logs = rig_run(tmp_path, path_scenario, timeout=180)
        assert r.returncode == 0, r.stdout + r.stderr + board.report()
    finally:
        board.stop()
        cable.pull()
    [path] = list(logs.glob("pixhawk-faults-*.mcap"))
    m = simulator_messages(path)
    truth = m["HIL_STATE_QUATERNION"]
    metres_per_e7_deg_lon = METRES_PER_E7_DEG_LAT * math.cos(math.radians(truth[0][1]["lat"] * 1e-7))
    east_error = lambda t, f: (f["lon"] - nearest_truth(truth, t - 0.1)["lon"]) * metres_per_e7_deg_lon
    glitched = [east_error(t, f) for t, f in in_window(m["HIL_GPS"], 4.11, 6.09)]
    clean = [east_error(t, f) for t, f in in_window(m["HIL_GPS"], 1.0, 4.0) + in_window(m["HIL_GPS"], 6.11, 8.0)]
    assert glitched and clean and all(abs(e + 15.0) < 2.0 for e in glitched) and max(map(abs, clean)) < 2.0, (glitched, clean)
    with_baro = [(t, f) for t, f in m["HIL_SENSOR"] if f["abs_pressure"] > 0]
    assert len({f["pressure_alt"] for _, f in in_window(with_baro, 4.01, 6.0)}) == 1
    assert len({f["pressure_alt"] for _, f in in_window(with_baro, 6.01, 8.0)}) > 5
