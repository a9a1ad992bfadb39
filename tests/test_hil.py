"""The rig as PX4's simulator (`rig hil`), against a scripted stand-in that behaves
as `../shared/PX4.md` describes (tests/px4_standin.py): over TCP as PX4 SITL connects,
and over a pty pair as a Pixhawk's serial link. Message order, timestamps, rates,
units, field bits and lockstep are checked on the stand-in's side; the record is
read back with the independent `mcap` reader. A real PX4 SITL runs when PX4_SITL_BIN
names one."""

import json
import os
import subprocess
import sys
import time
import tty

import pytest

from conftest import RIG, ROOT, RigProcess, free_px4_instance, records, run_end

STANDIN = ROOT / "tests" / "px4_standin.py"



def hil(tmp_path, *args):
    return RigProcess(["hil", "--out", str(tmp_path / "hil.mcap"), *map(str, args)], tmp_path)


def standin(*args, **kwargs):
    return subprocess.run([sys.executable, str(STANDIN), *map(str, args)], capture_output=True, text=True, timeout=120, **kwargs)


def port_of(rig):
    return int(rig.wait_for_line("listening ").split(":")[-1])


def test_the_hil_stream_over_tcp_is_what_px4_expects(tmp_path):
    rig = hil(tmp_path, "--listen", "127.0.0.1:0", "--duration", "2")
    s = standin("tcp", port_of(rig), "--sensors", "100000", "--hold-ms", "30", "--throttle", "0.62")
    assert s.returncode == 0, s.stderr
    summary = json.loads(s.stdout)
    assert rig.proc.wait(timeout=60) == 0, rig.report()
    assert summary["problems"] == [], summary["problems"]
    assert summary["closed_by_simulator"], "the rig ends the link at the end of its duration"
    # Timestamps and rates: PX4's clock in 4 ms steps; GPS 10 Hz; ground truth as asked.
    assert summary["first_time_usec"] == 4000 and summary["last_time_usec"] == 2_000_000
    assert summary["sensors"] == 500 and summary["sensor_hz"] == pytest.approx(250.0)
    assert summary["gps_hz"] == pytest.approx(10.0, rel=0.01)
    assert summary["state_hz"] == pytest.approx(200.0, rel=0.02)
    assert summary["mag"] == summary["baro"] == 100, "magnetometer and barometer at 50 Hz"
    assert summary["first_sensor_before_gps"] and summary["acks"] == 1
    # Units: SI, body FRD, gauss, hPa, degC; GPS in 1e7 degrees and millimetres.
    sample = summary["sample"]
    assert sample["accel"][2] == pytest.approx(-9.81, abs=0.3) and max(abs(v) for v in sample["gyro"]) < 0.05
    assert 950 < sample["baro"]["abs_pressure"] < 960 and sample["baro"]["temperature"] == pytest.approx(11.8, abs=0.5)
    assert sum(v * v for v in sample["mag"]) ** 0.5 == pytest.approx(0.482, abs=0.01)
    gps = sample["gps"]
    assert gps["fix_type"] >= 3 and gps["satellites"] >= 6 and gps["eph"] < 300 and gps["epv"] < 500
    # The last fix: a few metres of climb above the 488 m home, metres of GPS error at most.
    assert gps["lat"] == pytest.approx(473977420, abs=500) and 486_000 < gps["alt"] < 500_000

    # The record: PX4's hello first, every HIL message both ways, the world flew on the controls.
    path = tmp_path / "hil.mcap"
    assert run_end(path)["cause"] == "duration_reached"
    mav = records(path, "/mavlink")
    from_px4 = [m["name"] for m in mav if m["source"] == "px4"]
    assert from_px4[:2] == ["HEARTBEAT", "COMMAND_LONG"], from_px4[:5]
    sent = [m for m in mav if m["source"] == "simulator" and m["name"] == "HIL_SENSOR"]
    answers = [m for m in mav if m["source"] == "px4" and m["name"] == "HIL_ACTUATOR_CONTROLS"]
    assert len(sent) == 500 and len(answers) >= 499
    assert [a["fields"]["time_usec"] for a in answers[:50]] == [s["fields"]["time_usec"] for s in sent[:50]], "each answer carries its sensors' time"
    truth = records(path, "/truth/state")
    assert truth[-1]["armed"] and truth[-1]["drone_pos_ned"][2] < -0.3, truth[-1]


def test_px4_that_dies_freezes_or_never_connects_ends_the_run_with_its_cause(tmp_path):
    cases = [
        ("dies", ["--die-after", "100"], "px4_disconnected"),
        ("freezes", ["--silent-after", "100"], "px4_unresponsive"),
        # Never answers at all: the free run before the first reply must not go on forever.
        ("freezes-at-boot", ["--silent-after", "1"], "px4_unresponsive"),
    ]
    for name, extra, cause in cases:
        d = tmp_path / name
        d.mkdir()
        rig = hil(d, "--listen", "127.0.0.1:0", "--duration", "60", "--reply-timeout", "1")
        started = time.monotonic()
        standin("tcp", port_of(rig), "--sensors", "100000", *extra)
        assert rig.proc.wait(timeout=30) == 1, rig.report()
        assert time.monotonic() - started < 15, "the rig must not hang"
        assert run_end(d / "hil.mcap")["cause"] == cause
    d = tmp_path / "never"
    d.mkdir()
    rig = hil(d, "--listen", "127.0.0.1:0", "--duration", "60", "--connect-timeout", "1")
    assert rig.proc.wait(timeout=30) == 1, rig.report()
    end = run_end(d / "hil.mcap")
    assert end["cause"] == "px4_never_connected" and "did not connect" in end["detail"]


def pty_pair():
    """A pty pair standing in for a USB serial cable: the rig opens the slave by name;
    the test keeps only the master, so the rig's close reaches the stand-in."""
    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    os.close(slave)
    return master, name


def test_the_serial_path_over_a_pty_is_paced_by_the_wall_clock(tmp_path):
    master, name = pty_pair()
    try:
        rig = hil(tmp_path, "--serial", name, "--baud", "921600", "--duration", "2")
        rig.wait_for_line("serial ")
        started = time.monotonic()
        s = standin("fd", master, "--sensors", "100000", "--mode-when-armed", "4.2", pass_fds=[master])
        assert rig.proc.wait(timeout=60) == 0, rig.report()
        summary = json.loads(s.stdout)
        assert summary["problems"] == [], summary["problems"]
        assert summary["sensors"] == 500 and summary["sensor_hz"] == pytest.approx(250.0)
        assert 0.7 < summary["realtime_factor"] < 1.3, summary["realtime_factor"]
        assert time.monotonic() - started > 1.5
        ended = rig.wait_for_line("ended ")
        assert "serial link load" in ended and "overruns" in ended
        assert run_end(tmp_path / "hil.mcap")["hil"]["link_load"] > 0
        # A board's heartbeat carries its flight mode, and the record follows it: what
        # the actuator controls say until then, AUTO.TAKEOFF from its armed heartbeat.
        modes = [s["mode"] for s in records(tmp_path / "hil.mcap", "/truth/state")]
        assert modes[0] == "DISARMED" and modes[-1] == "AUTO.TAKEOFF", sorted(set(modes))
    finally:
        os.close(master)


def test_a_board_not_in_hitl_mode_is_named_and_a_vanished_port_ends_the_run(tmp_path):
    master, name = pty_pair()
    try:
        rig = hil(tmp_path, "--serial", name, "--duration", "10")
        rig.wait_for_line("serial ")
        standin("fd", master, "--sensors", "100000", "--no-hitl", pass_fds=[master])
        assert rig.proc.wait(timeout=30) == 1, rig.report()
        end = run_end(tmp_path / "hil.mcap")
        assert end["cause"] == "not_in_hitl_mode" and "SYS_HITL" in end["detail"], end
    finally:
        os.close(master)

    d = tmp_path / "vanish"
    d.mkdir()
    master, name = pty_pair()
    rig = hil(d, "--serial", name, "--duration", "60", "--reply-timeout", "2")
    rig.wait_for_line("serial ")
    p = subprocess.Popen([sys.executable, str(STANDIN), "fd", str(master), "--sensors", "100000"], pass_fds=[master], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    time.sleep(1.0)
    p.kill()
    p.wait()
    os.close(master)  # the cable is pulled
    started = time.monotonic()
    assert rig.proc.wait(timeout=30) == 1, rig.report()
    assert time.monotonic() - started < 10, "the rig must not hang"
    assert run_end(d / "hil.mcap")["cause"] in ("link_error", "px4_disconnected", "px4_unresponsive")


@pytest.mark.skipif(not os.environ.get("PX4_SITL_BIN"), reason="PX4_SITL_BIN is not set: no PX4 SITL binary on this machine, so PX4 itself does not fly here (the stand-in tests above cover the interface)")
def test_real_px4_sitl_boots_on_the_rigs_sensors(tmp_path):
    # PX4 started by the rig, 20 simulated seconds on the rig's sensors.
    r = subprocess.run([str(RIG), "hil", "--px4-from-env", "--instance", "7", "--duration", "20", "--out", str(tmp_path / "hil.mcap")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    console = "\n".join(m["message"] for m in records(tmp_path / "hil.mcap", "/px4/log"))
    assert "ready for takeoff" in console.lower(), console[-3000:]
    for bad in ["Preflight Fail", "Compass 0 fault", "heading estimate not stable", "High Accelerometer Bias", "barometer 0 missing", "STALE"]:
        assert bad not in console, (bad, console[-3000:])


FAKE_PX4 = ROOT / "tests" / "fake-px4"


def test_rig_starts_px4_in_its_own_folder_and_records_its_console(tmp_path):
    # An instance of its own, so that parallel runs (and a real PX4) do not collide.
    instance = free_px4_instance()
    rig = hil(tmp_path, "--px4", FAKE_PX4, "--instance", instance, "--duration", "2")
    assert rig.wait_for_line("listening ").endswith(f":{4560 + instance}")
    assert rig.proc.wait(timeout=60) == 0, rig.report()
    started = (tmp_path / "hil-px4" / "started").read_text()
    assert started.split() == ["model=none_iris", "autostart=10016", f"instance={instance}"], started
    # Daemon mode (no pxh> shell), the rig's px4-rc.mavlink first in PATH (only PX4's API
    # link), the DDS client pointed at a port the rig holds.
    command = dict(line.split("=", 1) for line in (tmp_path / "hil-px4" / "command").read_text().splitlines())
    assert command["args"].split()[:3] == ["-d", "-i", str(instance)], command
    assert command["path_first"] == str(tmp_path / "hil-px4" / "rig-rc") and command["rc_mavlink"] == "yes", command
    assert 0 < int(command["dds_port"]) != 8888, command
    path = tmp_path / "hil.mcap"
    logs = records(path, "/px4/log")
    console = [m["message"] for m in logs]
    assert any("fake PX4 instance" in line for line in console), console
    # PX4's levels as foxglove.Log levels; no terminal escapes, no prompts.
    levels = {m["message"]: m["level"] for m in logs}
    assert levels["WARN  [fake] a warning in colour"] == 3, levels
    assert levels["ERROR [fake] an error after a prompt"] == 4, levels
    assert levels[next(line for line in console if "fake PX4 instance" in line)] == 2, levels
    assert not any("\x1b" in line or "pxh>" in line or not line.strip() for line in console), console
    summary = json.loads(next(line for line in console if line.startswith("{")))
    assert summary["problems"] == [] and summary["sensors"] == 500
    assert run_end(path)["cause"] == "duration_reached"

    for name, env, cause, words in [
        ("dies", {"FAKE_PX4_ARGS": "--die-after 100"}, "px4_disconnected", "PX4 exit status: 3"),
        # The link's close reaching the rig well before PX4's exit: the end still says how PX4 exited.
        ("closes-then-dies", {"FAKE_PX4_ARGS": "--die-after 100 --close-before-death-s 1.5"}, "px4_disconnected", "PX4 exit status: 3"),
        ("exits", {"FAKE_PX4_EXIT": "4"}, "px4_never_connected", "exited before it connected"),
    ]:
        d = tmp_path / name
        d.mkdir()
        r = subprocess.run([str(RIG), "hil", "--px4", str(FAKE_PX4), "--instance", str(instance), "--duration", "60", "--out", str(d / "hil.mcap")], capture_output=True, text=True, timeout=60, env={**os.environ, **env})
        assert r.returncode == 1, r.stdout + r.stderr
        end = run_end(d / "hil.mcap")
        assert end["cause"] == cause and words in end["detail"], end


def test_a_flight_stack_flies_through_the_rigs_simulator(tmp_path):
    """`rig hil-client` (the built-in flight stack as a HIL client, a PX4 stand-in that
    flies) against `rig hil`, in real time; pymavlink arms it and takes off over its
    MAVLink API, as it would PX4 SITL; the simulator's record shows the climb."""
    from pymavlink import mavutil

    sim = hil(tmp_path, "--listen", "127.0.0.1:0", "--realtime", "--duration", "12")
    client = RigProcess(["hil-client", "--sim", f"127.0.0.1:{port_of(sim)}", "--api-bind", "127.0.0.1:0"], tmp_path)
    try:
        api = int(client.wait_for_line("link api ").split()[2].rsplit(":", 1)[1])
        client.wait_for_line("connected ")
        m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{api}", source_system=255)
        heartbeat = None
        deadline = time.monotonic() + 10
        while heartbeat is None and time.monotonic() < deadline:
            m.mav.heartbeat_send(6, 8, 0, 0, 0)
            heartbeat = m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        assert heartbeat is not None and heartbeat.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
        time.sleep(2.5)  # STANDBY about 2 s after boot, as PX4
        # As a ground station does: what piled up while it slept is read first (a full
        # socket buffer would drop the answer), and the command is retried.
        ack = None
        for _ in range(3):
            while m.recv_match(blocking=False) is not None:
                pass
            m.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=1)
            if ack is not None:
                break
        assert ack is not None and ack.result == 0, ack
        m.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, float("nan"), float("nan"), 493.0)
        highest, deadline = 0.0, time.monotonic() + 6
        while time.monotonic() < deadline:
            p = m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1)
            if p:
                highest = max(highest, -p.z)
        assert highest > 3.0, highest
        assert sim.proc.wait(timeout=30) == 0, sim.report()
    finally:
        client.stop()
        sim.stop()
    truth = records(tmp_path / "hil.mcap", "/truth/state")
    assert max(-t["drone_pos_ned"][2] for t in truth) > 3.0
    assert any(t["armed"] for t in truth)
