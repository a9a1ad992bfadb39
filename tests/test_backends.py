"""Scenario backends other than the built-in vehicle, end to end with `rig run`:
`px4-sitl` (the rig starts a `px4` binary and is its simulator), `pixhawk` (the same
stream over a serial cable, paced by the wall clock) and `attach` (a vehicle already
flying in its own simulator).

PX4 itself is not on this machine. Its place is taken by `rig hil-client`, the built-in
flight stack as a client of the simulator API (it answers every HIL_SENSOR with its
motors and serves its MAVLink API as PX4 does, flying on the simulator's ground truth):
`tests/px4-hil-client` is it behind PX4's command line and ports, and
`rig hil-client --serial` is it as a Pixhawk on a serial cable. The agent under test
is the real one. With PX4_SITL_BIN set, the last test flies real PX4."""

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import tty

import pytest

from conftest import RIG, ROOT, RigProcess, free_px4_instance, records, run_end
from record_contract import check_record

FIXTURES = ROOT / "fixtures"
PX4_HIL_CLIENT = ROOT / "tests" / "px4-hil-client"
FAKE_PX4 = ROOT / "tests" / "fake-px4"



def scenario(tmp_path, name, backend, duration_s=40, extra=""):
    """A still-pad landing (the pad 1.5 m ahead on a 0.3 m deck) on the backend given."""
    text = f"""
name = "{name}"
duration_s = {duration_s}
seed = 3
{extra}
[backend]
{backend}

[platform]
start_north_m = 1.5
start_east_m = 0.4
deck_height_m = 0.3

[camera]
model = "{FIXTURES / 'cameras' / 'logitech-640x480.toml'}"
pad = "{FIXTURES / 'pads' / 'paper-pad.toml'}"

[criteria]
landed_on_pad = true
touchdown_error_m = "< 0.15"
"""
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def rig_run(tmp_path, *args, env=None, timeout=180):
    logs = tmp_path / "logs"
    r = subprocess.run([str(RIG), "run", *map(str, args), "--logs", str(logs), "--json"], capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})}, cwd=tmp_path)
    return r, logs


def the_record(logs, name):
    [path] = [p for p in logs.glob(f"{name}-*.mcap")]
    return path


def mavlink_counts(path):
    counts = {}
    for m in records(path, "/mavlink"):
        key = (m["source"], m["destination"], m["name"])
        counts[key] = counts.get(key, 0) + 1
    return counts


def test_px4_sitl_backend_lands_the_agent_through_the_simulator_api(tmp_path):
    """The rig starts the `px4` binary (the stand-in), is its simulator in lockstep,
    routes its offboard port to the agent, records all of it and stops it."""
    path_scenario = scenario(tmp_path, "sitl", f'kind = "px4-sitl"\npx4 = "{PX4_HIL_CLIENT}"')
    r, logs = rig_run(tmp_path, path_scenario)
    assert r.returncode == 0, r.stdout + r.stderr
    path = the_record(logs, "sitl")
    end = run_end(path)
    assert end["backend"] == "px4-sitl" and end["cause"] == "agent_finished", end
    # Every message fits its schema, PX4's and the simulator's MAVLink too.
    check_record(path)
    counts = mavlink_counts(path)
    # The simulator link: one actuator answer per sensor message, in lockstep.
    sensors = counts[("simulator", "px4", "HIL_SENSOR")]
    assert sensors > 2000 and counts[("px4", "simulator", "HIL_ACTUATOR_CONTROLS")] == sensors
    assert end["hil"]["stats"]["actuators_out_of_step"] == 0
    assert counts[("simulator", "px4", "HIL_GPS")] > 0
    # The offboard link, both ways through the rig.
    for message in ["HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "COMMAND_ACK"]:
        assert counts.get(("px4", "agent", message), 0) > 0, (message, counts)
    for message in ["SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG", "LANDING_TARGET"]:
        assert counts.get(("agent", "px4", message), 0) > 0, (message, counts)
    # PX4's own folder beside the record, its console in the record.
    assert (logs / (path.stem + "-px4")).is_dir()
    console = [m["message"] for m in records(path, "/px4/log")]
    assert any("standing in for PX4 instance" in line and "none_iris" in line for line in console), console
    # The verdict comes from the record alone, as for the built-in vehicle.
    [result] = json.loads(r.stdout)
    assert result["verdict"]["passed"] and result["metrics"]["landed_on_pad"], result


def test_two_px4_sitl_runs_at_once_take_different_instances(tmp_path):
    """Two runs at once: one of them is on instance 1 or higher, where PX4 (and the
    stand-in, which follows PX4's rule) is MAVLink system instance + 1. Both land: the
    agent flies the autopilot it hears, and the rig's barrier follows that system."""
    a = scenario(tmp_path, "sitl-a", f'kind = "px4-sitl"\npx4 = "{PX4_HIL_CLIENT}"')
    b = scenario(tmp_path, "sitl-b", f'kind = "px4-sitl"\npx4 = "{PX4_HIL_CLIENT}"')
    r, logs = rig_run(tmp_path, a, b, "--jobs", "2")
    assert r.returncode == 0, r.stdout + r.stderr
    instances = set()
    for name in ["sitl-a", "sitl-b"]:
        path = the_record(logs, name)
        events = [e["message"] for e in records(path, "/events")]
        started = [e for e in events if e.startswith("starting PX4 SITL")]
        assert started, events
        instance = int(started[0].split(" as instance ")[1].split()[0])
        instances.add(instance)
        system = instance + 1
        heartbeats = {(m["system_id"], m["component_id"]) for m in records(path, "/mavlink") if m["source"] == "px4" and m["destination"] == "agent" and m["name"] == "HEARTBEAT"}
        assert heartbeats == {(system, 1)}, (instance, heartbeats)
        assert f"the vehicle is MAVLink system {system} component 1 (MAV_AUTOPILOT_PX4)" in events, events
        assert run_end(path)["cause"] == "agent_finished"
        agent = "\n".join(m["message"] for m in records(path, "/agent/log"))
        assert f"flying system {system} (component 1)" in agent, agent[-2000:]
    assert len(instances) == 2 and max(instances) >= 1, instances
    for result in json.loads(r.stdout):
        assert result["verdict"]["passed"] and result["metrics"]["landed_on_pad"], result


def test_the_agent_flies_a_vehicle_whose_system_id_is_not_1(tmp_path):
    """The built-in vehicle as system 3 (MAV_SYS_ID, as PX4 SITL instance 2 or a
    Pixhawk configured so): the agent finds it by its heartbeat and lands it; with
    --vehicle-system 3 too; with --vehicle-system 2 it waits for a system that never
    speaks, and the vehicle never arms."""
    agent = ROOT / "target" / "release" / "agent"
    cases = [("sysid3", [], "agent_finished"), ("sysid3-given", ["--vehicle-system", "3"], "agent_finished"), ("sysid3-other", ["--vehicle-system", "2"], "never_armed")]
    for name, agent_args, cause in cases:
        command = json.dumps([str(agent), *agent_args])
        extra = f"[vehicle.params]\nMAV_SYS_ID = 3\n[agent]\ncommand = {command}\n"
        (tmp_path / name).mkdir()
        r, logs = rig_run(tmp_path / name, scenario(tmp_path, name, 'kind = "builtin"', duration_s=30, extra=extra))
        path = the_record(logs, name)
        end = run_end(path)
        assert end["cause"] == cause, (name, end, r.stderr[-2000:])
        heartbeats = {m["system_id"] for m in records(path, "/mavlink") if m["source"] == "vehicle" and m["name"] == "HEARTBEAT"}
        assert heartbeats == {3}, heartbeats
        commands = [m["fields"] for m in records(path, "/mavlink") if m["source"] == "agent" and m["name"] == "COMMAND_LONG"]
        if cause == "agent_finished":
            assert r.returncode == 0, r.stdout + r.stderr
            assert commands and all(c["target_system"] == 3 for c in commands), commands
        else:
            assert r.returncode == 1 and not commands, commands


def test_the_px4_follow_fixture_meets_the_platform_as_its_built_in_twin_does(tmp_path):
    """`fixtures/px4/paper-follow-0.50.toml` through the stand-in (the built-in flight
    stack behind PX4's command line): its rover, started 0.79 s after the agent reaches
    SEARCH, drives off when the built-in twin's fixed 6 s start does, with the drone at
    the same height, and the follow test's figures are the twin's."""
    runs = {}
    for name, scenario_path, env in [
        ("twin", FIXTURES / "scenarios" / "paper" / "follow-0.50.toml", {}),
        ("px4", FIXTURES / "px4" / "paper-follow-0.50.toml", {"PX4_SITL_BIN": str(PX4_HIL_CLIENT)}),
    ]:
        (tmp_path / name).mkdir()
        r, logs = rig_run(tmp_path / name, scenario_path, env=env, timeout=300)
        assert r.returncode == 0, r.stdout + r.stderr
        [result] = json.loads(r.stdout)
        [path] = list(logs.glob("*.mcap"))
        truth = records(path, "/truth/state")
        moved = next(s for s in truth if abs(s["platform_vel_ned"][0]) > 1e-6)
        runs[name] = (result["metrics"], moved)
    (twin, twin_moved), (px4, px4_moved) = runs["twin"], runs["px4"]
    assert abs(px4_moved["time_s"] - twin_moved["time_s"]) < 0.1, (twin_moved, px4_moved)
    assert abs(px4_moved["drone_pos_ned"][2] - twin_moved["drone_pos_ned"][2]) < 0.1, (twin_moved, px4_moved)
    assert abs(px4["tracking_efficiency"] - twin["tracking_efficiency"]) < 0.05, (twin, px4)
    assert abs(px4["tracking_rmse_m"] - twin["tracking_rmse_m"]) < 0.1, (twin, px4)


def test_px4_that_dies_or_never_connects_ends_the_run_with_that_cause(tmp_path):
    silent = tmp_path / "silent-px4"
    silent.write_text("#!/bin/sh\n# A px4 that starts and never connects.\nexec sleep 600\n")
    silent.chmod(0o755)
    cases = [
        # PX4 killed mid-flight.
        ("dies", f'kind = "px4-sitl"\npx4 = "{PX4_HIL_CLIENT}"', {"PX4_HIL_CLIENT_DIE_AFTER": "1.5"}, "px4_disconnected", "PX4 closed the link"),
        # PX4 exits before it connects.
        ("exits", f'kind = "px4-sitl"\npx4 = "{FAKE_PX4}"', {"FAKE_PX4_EXIT": "4"}, "px4_never_connected", "exited before it connected"),
        # PX4 that never connects at all.
        ("silent", f'kind = "px4-sitl"\npx4 = "{silent}"\nconnect_timeout_s = 2', {}, "px4_never_connected", "did not connect"),
    ]
    for name, backend, env, cause, words in cases:
        started = time.monotonic()
        r, logs = rig_run(tmp_path, scenario(tmp_path, name, backend), env=env, timeout=120)
        assert r.returncode == 1, (name, r.stdout + r.stderr)
        assert time.monotonic() - started < 60, f"{name}: the rig must not hang"
        end = run_end(the_record(logs, name))
        assert end["cause"] == cause and words in end["detail"], (name, end)
        [result] = json.loads(r.stdout)
        assert not result["verdict"]["passed"], result


def test_the_px4_fixture_flies_its_moving_pad_in_wind_through_the_stand_in(tmp_path):
    """`fixtures/px4/moving-pad-wind.toml` (the real-PX4 scenario) with the stand-in as
    PX4_SITL_BIN: the backend carries the rig's wind and moving pad to the flight stack."""
    r, logs = rig_run(tmp_path, FIXTURES / "px4" / "moving-pad-wind.toml", env={"PX4_SITL_BIN": str(PX4_HIL_CLIENT)}, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    [result] = json.loads(r.stdout)
    assert result["verdict"]["passed"], result
    path = the_record(logs, "px4-moving-pad-wind")
    winds = [w["air_vel_ned"] for w in records(path, "/wind")]
    assert max(abs(w[1]) for w in winds) > 1.0, "the wind blows in the px4-sitl world"
    pads = [m["pose"]["position"]["x"] for m in records(path, "/truth/platform")]
    assert pads[-1] - pads[0] > 2.0, "the pad moves"


def test_an_interrupted_px4_sitl_run_stops_px4_and_leaves_a_readable_record(tmp_path):
    instance = free_px4_instance()
    path_scenario = scenario(tmp_path, "stopped", f'kind = "px4-sitl"\npx4 = "{PX4_HIL_CLIENT}"\ninstance = {instance}', duration_s=60)
    proc = subprocess.Popen([str(RIG), "run", str(path_scenario), "--logs", str(tmp_path / "logs"), "--realtime"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 1, out + err
    end = run_end(the_record(tmp_path / "logs", "stopped"))
    assert end["cause"] == "interrupted", end
    left = subprocess.run(["pgrep", "-f", f"hil-client --instance {instance}$"], capture_output=True, text=True)
    assert left.stdout.strip() == "", "PX4 (the stand-in) is still running: " + left.stdout


def test_a_px4_sitl_scenario_without_a_binary_is_bad_input(tmp_path):
    path = scenario(tmp_path, "nobin", 'kind = "px4-sitl"')
    env = {k: v for k, v in os.environ.items() if k != "PX4_SITL_BIN"}
    r = subprocess.run([str(RIG), "run", str(path), "--logs", str(tmp_path / "logs")], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "nobin.toml" in r.stderr and "backend.px4" in r.stderr and "PX4_SITL_BIN" in r.stderr, r.stderr
    bad = scenario(tmp_path, "badaddr", 'kind = "attach"\naddress = "serial:/dev/ttyUSB0"')
    r = subprocess.run([str(RIG), "run", str(bad), "--logs", str(tmp_path / "logs")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "backend.address" in r.stderr and "udpin:HOST:PORT" in r.stderr, r.stderr
    # PX4 makes instance N system N + 1, and MAV_SYS_ID stops at 250.
    high = scenario(tmp_path, "highinstance", f'kind = "px4-sitl"\npx4 = "{PX4_HIL_CLIENT}"\ninstance = 250')
    r = subprocess.run([str(RIG), "run", str(high), "--logs", str(tmp_path / "logs")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "backend.instance" in r.stderr and "0 to 249" in r.stderr, r.stderr
    assert not (tmp_path / "logs").exists() or not list((tmp_path / "logs").glob("highinstance-*")), "a bad scenario left a record"


class SerialCable:
    """Two pty pairs joined by a thread: a serial cable with a named port at each end
    (the rig opens one, the Pixhawk stand-in the other). `pull()` cuts it: both ends
    see the other side vanish."""

    def __init__(self):
        self.masters, self.names = [], []
        for _ in range(2):
            master, slave = os.openpty()
            tty.setraw(slave)
            self.masters.append(master)
            self.names.append(os.ttyname(slave))
            os.close(slave)
        self.bytes = [0, 0]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self):
        a, b = self.masters
        while not self._stop.is_set():
            ready, _, _ = select.select([a, b], [], [], 0.05)
            for fd in ready:
                try:
                    data = os.read(fd, 65536)
                except OSError:
                    time.sleep(0.01)  # this end's port is not open (yet, or any more)
                    continue
                other = b if fd == a else a
                self.bytes[0 if fd == a else 1] += len(data)
                try:
                    os.write(other, data)
                except OSError:
                    pass

    def pull(self):
        self._stop.set()
        self._thread.join()
        for m in self.masters:
            os.close(m)


def test_pixhawk_backend_flies_a_hitl_board_over_a_serial_cable(tmp_path):
    """The simulator API and the board's MAVLink share the one link; the rig separates
    them, paces the world by the wall clock and reports overruns and the link's load."""
    cable = SerialCable()
    # A board powered on a minute before the run: its telemetry's clock is its own, and
    # the frames must carry that clock's time for the agent to look its poses up.
    board = RigProcess(["hil-client", "--serial", cable.names[1], "--hitl", "--clock-ahead-s", "60"], tmp_path)
    try:
        board.wait_for_line("connected ")
        path_scenario = scenario(tmp_path, "pixhawk", f'kind = "pixhawk"\nserial = "{cable.names[0]}"\nbaud = 921600', duration_s=30)
        started = time.monotonic()
        r, logs = rig_run(tmp_path, path_scenario, timeout=120)
        wall = time.monotonic() - started
        assert r.returncode == 0, r.stdout + r.stderr + board.report()
        path = the_record(logs, "pixhawk")
        end = run_end(path)
        assert end["backend"] == "pixhawk" and end["cause"] == "agent_finished", end
        # Paced by the wall clock: a flight of t simulated seconds takes about t seconds.
        assert wall > 0.8 * end["time_s"], (wall, end["time_s"])
        hil = end["hil"]
        assert 0 < hil["link_load"] and hil["overruns"] >= 0 and "max_overrun_us" in hil
        # A stand-in asking for ground truth every 4 ms loads 921600 baud heavily: said.
        events = [e["message"] for e in records(path, "/events")]
        assert any(e.startswith("simulator link: ") and "link load" in e for e in events), events
        if hil["link_load"] > 0.8:
            assert any("of its capacity" in e for e in events), events
        counts = mavlink_counts(path)
        assert counts[("simulator", "px4", "HIL_SENSOR")] > 1000
        assert counts.get(("px4", "agent", "LOCAL_POSITION_NED"), 0) > 0 and counts.get(("agent", "px4", "SET_POSITION_TARGET_LOCAL_NED"), 0) > 0
        # The board's telemetry is not the simulator's.
        assert ("px4", "simulator", "LOCAL_POSITION_NED") not in counts
        [result] = json.loads(r.stdout)
        # Paced by the wall clock, so the share of frames with the pad in them moves
        # with the machine's load and the agent's search (the fast agent's 0.75-0.95
        # here); the landing criteria judge the flight, this that it tracked throughout.
        assert result["verdict"]["passed"] and result["metrics"]["tracking_efficiency"] > 0.6, result
    finally:
        board.stop()
        cable.pull()


def test_a_board_not_in_hitl_mode_or_a_pulled_cable_ends_a_pixhawk_run(tmp_path):
    cable = SerialCable()
    board = RigProcess(["hil-client", "--serial", cable.names[1]], tmp_path)  # no --hitl
    try:
        board.wait_for_line("connected ")
        r, logs = rig_run(tmp_path, scenario(tmp_path, "nohitl", f'kind = "pixhawk"\nserial = "{cable.names[0]}"'), timeout=60)
        assert r.returncode == 1, r.stdout + r.stderr
        end = run_end(the_record(logs, "nohitl"))
        assert end["cause"] == "not_in_hitl_mode" and "SYS_HITL" in end["detail"], end
    finally:
        board.stop()
        cable.pull()

    cable = SerialCable()
    board = RigProcess(["hil-client", "--serial", cable.names[1], "--hitl"], tmp_path)
    board.wait_for_line("connected ")
    path_scenario = scenario(tmp_path, "pulled", f'kind = "pixhawk"\nserial = "{cable.names[0]}"\nreply_timeout_s = 2', duration_s=60)
    proc = subprocess.Popen([str(RIG), "run", str(path_scenario), "--logs", str(tmp_path / "logs")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(4.0)
    cable.pull()
    board.stop()
    started = time.monotonic()
    out, err = proc.communicate(timeout=60)
    assert time.monotonic() - started < 20, "the rig must not hang"
    assert proc.returncode == 1, out + err
    end = run_end(the_record(tmp_path / "logs", "pulled"))
    assert end["cause"] in ("px4_disconnected", "px4_unresponsive", "link_error"), end


def test_attach_flies_a_vehicle_already_running_and_says_wind_cannot_be_set(tmp_path):
    """A vehicle flying in its own simulator (`rig hil` with the flight stack as its
    client, standing in for PX4 with Gazebo): the rig renders the camera from its
    telemetry, the agent lands it, and the scenario's wind is refused in words."""
    world = tmp_path / "world.toml"
    world.write_text("seed = 3\n[platform]\nstart_north_m = 1.5\nstart_east_m = 0.4\ndeck_height_m = 0.3\n")
    sim = RigProcess(["hil", "--world", str(world), "--listen", "127.0.0.1:0", "--realtime", "--duration", "120", "--out", str(tmp_path / "own-sim.mcap")], tmp_path)
    port = int(sim.wait_for_line("listening ").split(":")[-1])
    vehicle = RigProcess(["hil-client", "--world", str(world), "--sim", f"127.0.0.1:{port}", "--api-bind", "127.0.0.1:0"], tmp_path)
    try:
        api = int(vehicle.wait_for_line("link api ").split()[2].rsplit(":", 1)[1])
        vehicle.wait_for_line("connected ")
        # The vehicle's clock runs ahead of the run's (it booted earlier): longer than
        # the agent's 2 s of pose history, so frames must carry the vehicle's time.
        time.sleep(3.0)
        wind = "[wind]\nsteady = { speed_mps = 3.0, from_deg = 90.0 }\n"
        path_scenario = scenario(tmp_path, "attached", f'kind = "attach"\naddress = "udpout:127.0.0.1:{api}"', duration_s=45, extra=wind)
        r, logs = rig_run(tmp_path, path_scenario, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr + sim.report()
        path = the_record(logs, "attached")
        end = run_end(path)
        assert end["backend"] == "attach" and end["cause"] == "agent_finished", end
        events = [e for e in records(path, "/events")]
        assert any("wind is NOT applied" in e["message"] and e["level"] == 3 for e in events), events
        assert "wind is NOT applied" in r.stderr
        counts = mavlink_counts(path)
        assert counts.get(("vehicle", "agent", "LOCAL_POSITION_NED"), 0) > 0 and counts.get(("agent", "vehicle", "SET_POSITION_TARGET_LOCAL_NED"), 0) > 0
        [result] = json.loads(r.stdout)
        # Paced by the wall clock, so the share of frames with the pad in them moves
        # with the machine's load and the agent's search (the fast agent's 0.75-0.95
        # here); the landing criteria judge the flight, this that it tracked throughout.
        assert result["verdict"]["passed"] and result["metrics"]["tracking_efficiency"] > 0.6, result
        # Its telemetry gone, the run ends so.
        vehicle.stop()
        sim.stop()
        lost = scenario(tmp_path, "lost", f'kind = "attach"\naddress = "udpout:127.0.0.1:{api}"\ntelemetry_timeout_s = 2', duration_s=30)
        r, logs = rig_run(tmp_path, lost, timeout=60)
        assert r.returncode == 1, r.stdout + r.stderr
        assert run_end(the_record(logs, "lost"))["cause"] == "vehicle_lost"
    finally:
        vehicle.stop()
        sim.stop()


def free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_attach_listens_where_the_vehicle_sends(tmp_path):
    """`udpin:` (the default, where PX4 SITL's offboard link sends): the vehicle speaks
    first, the rig learns where it is and the agent's messages go back there."""
    port = free_udp_port()
    sim = RigProcess(["hil", "--listen", "127.0.0.1:0", "--realtime", "--duration", "60", "--out", str(tmp_path / "own-sim.mcap")], tmp_path)
    sim_port = int(sim.wait_for_line("listening ").split(":")[-1])
    vehicle = RigProcess(["hil-client", "--sim", f"127.0.0.1:{sim_port}", "--api-bind", "127.0.0.1:0", "--api-peer", f"127.0.0.1:{port}"], tmp_path)
    try:
        vehicle.wait_for_line("connected ")
        r, logs = rig_run(tmp_path, scenario(tmp_path, "listening", f'kind = "attach"\naddress = "udpin:127.0.0.1:{port}"', duration_s=4), timeout=60)
        path = the_record(logs, "listening")
        end = run_end(path)
        assert end["backend"] == "attach" and end["cause"] in ("duration_reached", "never_armed"), end
        counts = mavlink_counts(path)
        assert counts.get(("vehicle", "agent", "HEARTBEAT"), 0) > 0, counts
        assert counts.get(("agent", "vehicle", "HEARTBEAT"), 0) > 0, counts
        # The agent's commands reached the vehicle: it answered them.
        assert counts.get(("vehicle", "agent", "COMMAND_ACK"), 0) > 0, counts
        events = [e["message"] for e in records(path, "/events")]
        assert any("cannot set wind" in e for e in events), events
    finally:
        vehicle.stop()
        sim.stop()


@pytest.mark.skipif(not os.environ.get("PX4_SITL_BIN"), reason="PX4_SITL_BIN is not set: no PX4 SITL binary on this machine, so real PX4 does not fly here (the stand-in tests above cover the backend)")
def test_real_px4_sitl_lands_the_agent_on_a_moving_pad_in_wind(tmp_path):
    r, logs = rig_run(tmp_path, FIXTURES / "px4" / "moving-pad-wind.toml", timeout=1200)
    assert r.returncode == 0, r.stdout + r.stderr
    path = next(logs.glob("*.mcap"))
    console = "\n".join(m["message"] for m in records(path, "/px4/log"))
    for bad in ["Preflight Fail", "Compass 0 fault", "heading estimate not stable", "High Accelerometer Bias"]:
        assert bad not in console, (bad, console[-3000:])
    [result] = json.loads(r.stdout)
    assert result["verdict"]["passed"] and result["metrics"]["landed_on_pad"], result


def test_a_platform_that_starts_on_arming_gives_the_same_encounter_on_every_backend(tmp_path):
    """`platform.start = { on = "armed", delay_s = 1.0 }`: the rover drives off 1 s after
    the vehicle arms, on the built-in vehicle (ready at once) and on px4-sitl (the
    stand-in, which boots first as PX4 does); the record says when."""
    extra_platform = '\nstart = { on = "armed", delay_s = 1.0 }\npath = [{ kind = "straight", length_m = 30.0, speed_mps = 0.3 }]\n'
    offsets = {}
    for name, backend in [("on-arm-builtin", 'kind = "builtin"'), ("on-arm-sitl", f'kind = "px4-sitl"\npx4 = "{PX4_HIL_CLIENT}"')]:
        path_scenario = scenario(tmp_path, name, backend)
        text = path_scenario.read_text().replace("deck_height_m = 0.3\n", "deck_height_m = 0.3" + extra_platform)
        path_scenario.write_text(text)
        (tmp_path / name).mkdir()
        r, logs = rig_run(tmp_path / name, path_scenario)
        # Whether it lands is not the question here (the pad drives away from the start).
        path = the_record(logs, name)
        assert run_end(path)["cause"] in ("duration_reached", "agent_finished"), r.stdout + r.stderr
        armed_at = next(s["time_s"] for s in records(path, "/truth/state") if s["armed"])
        [event] = [e["message"] for e in records(path, "/events") if e["message"].startswith("platform start:")]
        assert "the vehicle armed" in event, event
        departs = float(event.split("drives off at ")[1].split()[0])
        poses = [(p["timestamp"]["sec"] + p["timestamp"]["nsec"] * 1e-9, p["pose"]["position"]["x"]) for p in records(path, "/truth/platform")]
        moved_at = next(t for t, x in poses if x - poses[0][1] > 1e-4)
        assert departs - 0.05 <= moved_at <= departs + 0.2, (departs, moved_at)
        offsets[name] = departs - armed_at
    assert all(abs(o - 1.0) < 0.1 for o in offsets.values()), offsets


@pytest.mark.skipif(not os.environ.get("PX4_SITL_BIN"), reason="PX4_SITL_BIN is not set: no PX4 SITL binary on this machine, so real PX4 does not fly here (the stand-in tests above cover the backend)")
def test_real_px4_on_two_instances_at_once_lands_both_and_keeps_its_ulog(tmp_path):
    """`rig run fixtures/px4 --jobs 2`, the folder itself: every scenario passes its
    criteria, two at once, one of them on instance 1 or higher, where PX4 is MAVLink
    system instance + 1. PX4 runs without its shell (no prompts or escapes in /px4/log,
    its levels kept), starts only its API link, and its ULog, named in the record's
    `px4` metadata and linked from the review, opens in pyulog."""
    import tomllib

    from mcap.reader import make_reader
    from pyulog import ULog

    fixtures = sorted((FIXTURES / "px4").rglob("*.toml"))
    names = {tomllib.loads(p.read_text())["name"]: tomllib.loads(p.read_text()) for p in fixtures}
    assert len(names) >= 2, names
    r, logs = rig_run(tmp_path, FIXTURES / "px4", "--jobs", "2", "--review", timeout=3600)
    assert r.returncode == 0, r.stdout + r.stderr
    by_scenario = {}
    for path in logs.glob("*.mcap"):
        with open(path, "rb") as f:
            [run] = [m.metadata for m in make_reader(f).iter_metadata() if m.name == "run"]
        by_scenario[run["scenario"]] = path
    assert set(by_scenario) == set(names), (by_scenario, names.keys())
    instances = set()
    spans = []
    for name, path in by_scenario.items():
        events = [e["message"] for e in records(path, "/events")]
        instance = int(next(e for e in events if e.startswith("starting PX4 SITL")).split(" as instance ")[1].split()[0])
        instances.add(instance)
        assert f"the vehicle is MAVLink system {instance + 1} component 1 (MAV_AUTOPILOT_PX4)" in events, events
        logs_px4 = records(path, "/px4/log")
        console = [m["message"] for m in logs_px4]
        assert not any("\x1b" in line or "pxh>" in line for line in console), console
        assert any(m["level"] == 2 and "Ready for takeoff" in m["message"] for m in logs_px4), console
        # Only the API link: PX4's GCS, payload and gimbal links are not started.
        links = [line for line in console if line.startswith("INFO  [mavlink] mode:")]
        assert len(links) == 1 and f"udp port {14580 + instance}" in links[0], links
        with open(path, "rb") as f:
            metadata = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
        px4 = metadata["px4"]
        assert px4["system_id"] == str(instance + 1), px4
        ulog = ULog(str(path.parent / px4["ulog"]))
        assert "vehicle_local_position" in {d.name for d in ulog.data_list}
        review = (logs / (path.stem + "-review") / "index.html").read_text()
        assert f'href="../{px4["ulog"]}"' in review
        # When the run flew on the wall clock: its start (UTC) and its length.
        started = metadata["run"]["start_time_utc"]
        spans.append((started, run_end(path)["wall_s"], name))
    # Two instances at once: distinct instances, one of them past 0 ...
    assert len(instances) == 2 and max(instances) >= 1, instances
    # ... and the first two runs overlapped on the wall clock.
    from datetime import datetime

    (a_start, a_wall, _), (b_start, _, _) = sorted(spans)[:2]
    a_t, b_t = (datetime.fromisoformat(s.replace("Z", "+00:00")).timestamp() for s in (a_start, b_start))
    assert b_t < a_t + a_wall + 1.0, spans  # the starts are whole seconds
    results = {result["scenario"]: result for result in json.loads(r.stdout)}
    assert set(results) == set(names), (results.keys(), names.keys())
    for name, result in results.items():
        assert result["verdict"]["passed"], result
        if names[name].get("criteria", {}).get("landed_on_pad"):
            assert result["metrics"]["landed_on_pad"], result


@pytest.mark.skipif(not os.environ.get("PX4_SITL_BIN"), reason="PX4_SITL_BIN is not set: no PX4 SITL binary on this machine, so real PX4 does not fly here (the stand-in tests above cover the backend)")
def test_real_px4_follows_the_papers_platform_at_one_metre(tmp_path):
    """The paper's follow test on real PX4 (fixtures/px4/paper-follow-0.50.toml): the
    rover drives off 0.79 s after the agent reaches SEARCH (the built-in twin's fixed
    6 s start), with the drone at its follow height; the drone follows it along its
    20 m, about speed/kp = 1 m behind (the paper's pure PID), and the tracking
    efficiency recomputed from the record's frames is the rig's and passes. PX4's
    ULog, read by scripts/follow_loop_latency.py, shows its side of the loop."""
    r, logs = rig_run(tmp_path, FIXTURES / "px4" / "paper-follow-0.50.toml", timeout=1200)
    assert r.returncode == 0, r.stdout + r.stderr
    [result] = json.loads(r.stdout)
    assert result["verdict"]["passed"], result
    path = the_record(logs, "px4-paper-follow-0-50")
    assert run_end(path)["cause"] == "platform_stopped", run_end(path)

    # The encounter: the rover starts on SEARCH, with the drone at about 1 m over its
    # take-off point and the rover 2.5 m behind.
    [event] = [e["message"] for e in records(path, "/events") if e["message"].startswith("platform start:")]
    assert "the agent reached SEARCH" in event, event
    departs = float(event.split("drives off at ")[1].split()[0])
    truth = records(path, "/truth/state")
    at_start = next(s for s in truth if s["time_s"] >= departs)
    assert 0.7 < -at_start["drone_pos_ned"][2] < 1.3, at_start
    assert abs(at_start["drone_pos_ned"][0]) < 0.3 and abs(at_start["platform_pos_ned"][0] + 2.5) < 0.05, at_start

    # It followed: once the rover has driven 5 m, the drone stays within 1.5 m of it
    # along track and 0.5 m across, and it travelled most of the 20 m itself.
    driving = [s for s in truth if s["platform_pos_ned"][0] > -2.5 + 5.0]
    assert len(driving) > 100, len(driving)
    along = [s["drone_pos_ned"][0] - s["platform_pos_ned"][0] for s in driving]
    across = [s["drone_pos_ned"][1] - s["platform_pos_ned"][1] for s in driving]
    assert max(abs(a) for a in along) < 1.5 and max(abs(c) for c in across) < 0.5, (min(along), max(along), max(map(abs, across)))
    travelled = truth[-1]["drone_pos_ned"][0] - at_start["drone_pos_ned"][0]
    assert travelled > 15.0, travelled
    assert not any(s["feet_in_contact"] for s in driving), "the drone touched the ground while following"

    # Tracking efficiency: from the first detection to the end, the share of frames
    # the agent saw the marker in, from the frames' own record.
    frames = records(path, "/camera/frames")
    first = next(i for i, f in enumerate(frames) if f["detected"])
    efficiency = sum(f["detected"] for f in frames[first:]) / len(frames[first:])
    assert efficiency == pytest.approx(result["metrics"]["tracking_efficiency"], abs=1e-9), (efficiency, result["metrics"])
    assert efficiency > 0.15, efficiency

    # PX4's side of the loop from its own ULog (scripts/follow_loop_latency.py): EKF2's
    # velocity within a few cm/s of the truth, no GPS measurement rejected, the agent's
    # setpoint taken at once, and flown with a lag of a few tenths of a second.
    loop = subprocess.run([sys.executable, str(ROOT / "scripts" / "follow_loop_latency.py"), str(path), "--json"], capture_output=True, text=True, timeout=300)
    assert loop.returncode == 0, loop.stderr
    [figures] = json.loads(loop.stdout)
    assert figures["backend"] == "px4-sitl", figures
    assert figures["estimator_velocity_error_rms_mps"] < 0.1 and figures["gps_velocity_test_ratio_max"] < 1.0, figures
    assert figures["setpoint_to_trajectory_setpoint_lag_s"] < 0.2, figures
    assert 0.2 < figures["setpoint_to_velocity_lag_s"] < 1.0, figures
