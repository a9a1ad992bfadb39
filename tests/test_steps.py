"""Scripted bench tests (`[[steps]]`): the bench suite (fixtures/bench/) flown on the
built-in vehicle, over a pty Pixhawk (`rig bench-test` against `rig hil-client
--serial --hitl`) and on real PX4 SITL when PX4_SITL_BIN is set; a planted regression
fails its step with what was expected and seen; bad steps are refused before anything
runs; JUnit has a testcase per step; the record's `/steps` is read with the `mcap`
reader. Every wait is on an event or a process's end, never on the wall clock."""

import json
import os
import re
import subprocess
import tomllib
import xml.etree.ElementTree as ET

import pytest

from conftest import RIG, ROOT, RigProcess, records, run_end
from record_contract import check_record
from test_backends import SerialCable

BENCH = ROOT / "fixtures" / "bench"
FIXTURES = ROOT / "fixtures"


def rig_run(*args, timeout=600, env=None):
    return subprocess.run([str(RIG), "run", *map(str, args)], capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})})


def bench_copy(tmp_path, name, replace=(), suffix=""):
    """A bench fixture with its paths made absolute and `replace` applied (each must hit)."""
    text = (BENCH / name).read_text().replace('"../', f'"{FIXTURES}/')
    for old, new in replace:
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / f"{name.removesuffix('.toml')}{suffix}.toml"
    path.write_text(text)
    return path


def steps_of(path):
    return records(path, "/steps")


@pytest.fixture(scope="module")
def builtin_suite(tmp_path_factory):
    """fixtures/bench/ flown once on the built-in vehicle: ({name: evaluation}, junit)."""
    d = tmp_path_factory.mktemp("bench")
    junit = d / "junit.xml"
    r = rig_run(BENCH, "--logs", d / "logs", "--json", "--junit", junit)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    return {e["scenario"]: e for e in json.loads(r.stdout)}, junit


def test_the_bench_suite_passes_on_the_builtin_vehicle_every_step_recorded(builtin_suite):
    evaluations, _ = builtin_suite
    assert len(evaluations) == len(list(BENCH.glob("*.toml"))) == 8
    for name, e in evaluations.items():
        assert e["verdict"]["passed"], (name, e["verdict"])
        assert e["metrics"]["cause"] == "steps_done", e["metrics"]
        steps = steps_of(e["file"])
        assert steps and all(s["verdict"] == "passed" for s in steps), steps
        assert [s["index"] for s in steps] == list(range(len(steps)))
        # A step starts when the one before it ended, and the times are simulated.
        for before, after in zip(steps, steps[1:]):
            assert before["end_s"] <= after["start_s"] + 1e-9
        # Every expectation has a value seen and when.
        for s in steps:
            for key, seen in s["seen"].items():
                assert key in s["expected"] and seen["value"], s
        counts = check_record(e["file"])
        assert counts["/steps"] == len(steps)


def test_gps_loss_in_a_hover_fails_safe_to_descend_and_lands_on_the_builtin_vehicle(builtin_suite):
    """The `fault` step starts gps_loss in the hover (on /faults, by that step); PX4's
    failsafe text (longer than a STATUSTEXT: two chunks, matched joined), AUTO.LAND,
    landed."""
    evaluations, _ = builtin_suite
    path = evaluations["bench-gps-loss"]["file"]
    steps = steps_of(path)
    fault_step = next(s for s in steps if s["action"] == "fault")
    [start] = [f for f in records(path, "/faults") if f["event"] == "start"]
    assert start["kind"] == "gps_loss" and start["target"] == "gps", start
    assert start["reason"].startswith(f"by step {fault_step['index'] + 1} ") and abs(start["time_s"] - fault_step["start_s"]) < 0.01, (start, fault_step)
    # The failsafe comes after EKF2_NOAID_TOUT (5 s) without aiding, not at once.
    seen = fault_step["seen"]["statustext"]
    # The step says what it saw: the whole text, both chunks joined (a chunk is 50 bytes).
    text = seen["value"].strip('"')
    assert "switching to Descend" in text and len(text) > 50, seen
    assert 4.5 <= seen["time_s"] - fault_step["start_s"] <= 7.0, fault_step
    assert [s["verdict"] for s in steps] == ["passed"] * len(steps)


def test_a_planted_gps_loss_regression_fails_the_fault_step(tmp_path):
    """A vehicle that dead-reckons for 10 s (EKF2_NOAID_TOUT) does not fail safe within 7 s."""
    late = '[[steps]]\naction = "param_set"\nname = "EKF2_NOAID_TOUT"\nvalue = 10000000\nwithin_s = 5\nexpect = { param = { EKF2_NOAID_TOUT = 10000000 } }\n\n[[steps]]\naction = "arm"'
    planted = bench_copy(tmp_path, "08-gps-loss.toml", [('[[steps]]\naction = "arm"', late)])
    r = rig_run(planted, "--logs", tmp_path / "logs")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "step 6 fault" in r.stdout and "statustext: expected /switching to Descend/" in r.stdout, r.stdout


def test_the_steps_speak_mavlink_as_a_ground_station_on_the_gcs_leg(builtin_suite):
    evaluations, _ = builtin_suite
    path = evaluations["bench-offboard-loss-failsafe"]["file"]
    sent = [m for m in records(path, "/mavlink") if m["source"] == "gcs"]
    names = {m["name"] for m in sent}
    assert {"COMMAND_LONG", "PARAM_SET", "PARAM_REQUEST_READ", "SET_POSITION_TARGET_LOCAL_NED"} <= names, names
    assert all(m["system_id"] == 255 and m["component_id"] == 190 and m["destination"] == "vehicle" for m in sent)
    # The setpoints stop at the stop_setpoints step, and the failsafe comes after
    # COM_OF_LOSS_T (1 s) of silence.
    steps = steps_of(path)
    [stop] = [s for s in steps if s["action"] == "stop_setpoints"]
    setpoints = [m for m in records(path, "/mavlink") if m["name"] == "SET_POSITION_TARGET_LOCAL_NED"]
    assert setpoints and max(m["fields"]["time_boot_ms"] for m in setpoints) <= stop["start_s"] * 1000 + 1
    assert stop["seen"]["mode"]["value"] == "AUTO.LAND" and stop["seen"]["mode"]["time_s"] >= stop["start_s"] + 0.9, stop
    assert run_end(path)["cause"] == "steps_done"


def test_junit_has_one_testcase_per_step_named_by_number_and_action(builtin_suite):
    evaluations, junit = builtin_suite
    cases = ET.parse(junit).getroot().findall(".//testcase")
    for name, e in evaluations.items():
        steps = steps_of(e["file"])
        mine = [c for c in cases if c.get("classname") == f"landing-rig.{name}" and c.get("name").startswith("step ")]
        assert [c.get("name") for c in mine] == [f"step {s['index'] + 1} {s['action']}" for s in steps]
        assert all(c.find("failure") is None and c.find("skipped") is None for c in mine)


def test_a_planted_regression_fails_its_step_saying_what_was_expected_and_seen(tmp_path):
    """The failsafe action changed by a parameter (COM_OBL_RC_ACT 5: hold, not land):
    the offboard-loss step fails, names the mode expected, the last mode seen and when;
    the steps after it are skipped; JUnit shows the failure on that step."""
    planted = bench_copy(tmp_path, "06-offboard-loss-failsafe.toml", [("value = 4\n", "value = 5\n"), ("COM_OBL_RC_ACT = 4 }", "COM_OBL_RC_ACT = 5 }")])
    junit = tmp_path / "junit.xml"
    r = rig_run(planted, "--logs", tmp_path / "logs", "--junit", junit)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "stop_setpoints" in r.stdout and "mode: expected AUTO.LAND, last seen AUTO.LOITER at" in r.stdout, r.stdout
    [path] = (tmp_path / "logs").glob("*.mcap")
    steps = steps_of(path)
    failed = [s for s in steps if s["verdict"] == "failed"]
    assert [s["action"] for s in failed] == ["stop_setpoints"], steps
    assert failed[0]["expected"]["mode"] == "AUTO.LAND" and failed[0]["seen"]["mode"]["value"] == "AUTO.LOITER"
    assert failed[0]["seen"]["mode"]["time_s"] > failed[0]["start_s"]
    assert [s["verdict"] for s in steps[failed[0]["index"] + 1:]] == ["skipped"]
    [case] = [c for c in ET.parse(junit).getroot().findall(".//testcase") if c.get("name") == f"step {failed[0]['index'] + 1} stop_setpoints"]
    failure = case.find("failure")
    assert failure is not None and "expected AUTO.LAND" in failure.get("message"), ET.tostring(case)
    assert case.get("classname") == "landing-rig.bench-offboard-loss-failsafe"
    # The rig eval of the file alone says the same.
    e = subprocess.run([str(RIG), "eval", str(path), "--json"], capture_output=True, text=True, timeout=60)
    assert e.returncode == 1 and "expected AUTO.LAND" in e.stdout, e.stdout + e.stderr


@pytest.mark.parametrize(
    "name,replace,wants",
    [
        ("armed expected false after a refused arming", ("04-arm-disarm.toml", 'statustext = "(?i)arming denied", armed = false', 'statustext = "(?i)arming denied", armed = true'), "armed: expected true"),
        ("a refusal's STATUSTEXT that never comes", ("04-arm-disarm.toml", '"(?i)arming denied"', '"Arming refused by the moon"'), "statustext: expected /Arming refused by the moon/"),
        ("an ack the vehicle never gives", ("01-heartbeat-version.toml", 'ack = "ACCEPTED", message', 'ack = "DENIED", message'), "ack: expected DENIED, last seen ACCEPTED"),
        ("a message field that differs", ("01-heartbeat-version.toml", '"MAV_TYPE_QUADROTOR"', '"MAV_TYPE_HEXAROTOR"'), "message: expected HEARTBEAT"),
        ("a rate the link does not reach", ("03-message-rates.toml", 'ATTITUDE = ">= 45"', 'ATTITUDE = ">= 90"'), "rate_hz.ATTITUDE: expected >= 90"),
        ("a parameter that does not read back", ("02-param-round-trip.toml", "expect = { param = { MPC_XY_VEL_MAX = 12.0 } }\n\n[[steps]]\naction = \"param_set\"\nname = \"MPC_XY_VEL_MAX\"\nvalue = 8.5", "expect = { param = { MPC_XY_VEL_MAX = 11.0 } }\n\n[[steps]]\naction = \"param_set\"\nname = \"MPC_XY_VEL_MAX\"\nvalue = 8.5"), "param.MPC_XY_VEL_MAX: expected 11"),
        ("an altitude not reached", ("05-takeoff-hover-land.toml", 'altitude_m = "4.0 +- 0.3", mode', 'altitude_m = "6.0 +- 0.3", mode'), "altitude_m: expected 6.0 +- 0.3, last seen 4.0"),
        ("a position not reached", ("07-rtl.toml", "at = [8.0, 0.0, -4.0], within_m = 0.7", "at = [12.0, 0.0, -4.0], within_m = 0.7"), "position_ned_m: expected within 0.7 m of [12.0, 0.0, -4.0]"),
        ("landed expected while flying", ("05-takeoff-hover-land.toml", 'expect = { altitude_m = "4.0 +- 0.3", position_ned_m', 'expect = { landed = true, altitude_m = "< 1000", position_ned_m'), "landed: expected ON_GROUND, last seen IN_AIR"),
        ("a failsafe before COM_OF_LOSS_T", ("06-offboard-loss-failsafe.toml", "after_s = 0.9", "after_s = 4.0"), "before after_s = 4"),
    ],
)
def test_every_kind_of_expectation_can_fail(tmp_path, name, replace, wants):
    fixture, old, new = replace
    path = bench_copy(tmp_path, fixture, [(old, new)])
    r = rig_run(path, "--logs", tmp_path / "logs")
    assert r.returncode == 1, (name, r.stdout + r.stderr)
    assert wants in r.stdout, (name, r.stdout)


@pytest.mark.parametrize(
    "steps,wants",
    [
        ('[[steps]]\naction = "jump"\n', ["line 8", "jump"]),
        ('[[steps]]\naction = "arm"\nwithin_s = "soon"\n', ["line 9", "within_s"]),
        ('[[steps]]\naction = "mode"\nmode = "OFFBORD"\n', ["steps[0].mode (line 9)", "OFFBOARD"]),
        ('[[steps]]\naction = "param_set"\nname = "MPC_XY_VEL_MAXX"\nvalue = 1.0\n', ["steps[0].name (line 9)", "parameters"]),
        ('[[steps]]\naction = "command"\nname = "MAV_CMD_FLY_TO_MOON"\n', ["steps[0].name (line 9)", "MAV_CMD"]),
        ('[[steps]]\naction = "arm"\nexpect = { ack = "ACCEPTED", armed = false }\n', ["steps[0].expect.armed (line 9)"]),
        ('[[steps]]\naction = "wait"\nexpect = { landed = true, altitude_m = "5 +- 0.1" }\n', ["steps[0].expect.altitude_m (line 9)", "landed"]),
        ('[[steps]]\naction = "fault"\nfault = { kind = "gps_glitch", target = "gps", params = { north_m = 5 } }\n', ["steps[0].fault.kind (line 9)", "only on px4-sitl, pixhawk"]),
        ('[[steps]]\naction = "fault"\nfault = { kind = "gps_loss", target = "baro" }\n', ["steps[0].fault.target (line 9)", "acts on the gps"]),
        ('[[steps]]\naction = "fault"\nfault = { kind = "loss", target = "agent->vehicle", params = { probability = 2 } }\n', ["steps[0].fault.params.probability (line 9)", "0 to 1"]),
        ('[[steps]]\naction = "fault"\nfault = 0\n', ["steps[0].fault (line 9)", "the scenario has 0"]),
        ('[[steps]]\naction = "fault"\nfault = { kind = "gps_loss", targt = "gps" }\n', ["line 9", "unknown field `targt`", "target"]),
        ('[[steps]]\naction = "fault"\nfault = "gps"\n', ["line 9", "the index of a [[faults]] entry", "a fault table"]),
        ('[[steps]]\naction = "fault"\nfault = -1\n', ["line 9", "the index of a [[faults]] entry"]),
        ('[[faults]]\nkind = "gps_loss"\ntarget = "gps"\nat_s = 3\n\n[[steps]]\naction = "fault"\nfault = 0\n', ["steps[0].fault (line 14)", "no time of its own"]),
        ('[[steps]]\naction = "fault"\nfault = { kind = "gps_loss", target = "gps" }\nduration_s = -1\n', ["steps[0].duration_s (line 10)"]),
        ('[[steps]]\naction = "wait"\nhold_s = 1\nduration_s = 3\n', ["steps[0].duration_s (line 10)", "takes no duration_s"]),
        ('[[steps]]\naction = "wait"\nexpect = { metric = { tracking_eficiency = ">= 0.6" } }\n', ["steps[0].expect.metric.tracking_eficiency (line 9)", "tracking_efficiency, touchdown_error_m", "pad_losses"]),
        ('[[steps]]\naction = "wait"\nexpect = { metric = { crashed = ">= 1" } }\n', ["steps[0].expect.metric.crashed (line 9)", "true or false"]),
        ('[[steps]]\naction = "wait"\nexpect = { metric = { tracking_efficiency = ">= 0.6" } }\n', ["steps[0].expect.metric.tracking_efficiency (line 9)", "no [agent]"]),
        # The agent's own steps: without [agent], or stopping/starting it twice.
        ('[[steps]]\naction = "stop_agent"\n', ["steps[0].action (line 8)", "needs an [agent] table"]),
        ('[agent]\n\n[[steps]]\naction = "stop_agent"\n\n[[steps]]\naction = "stop_agent"\n', ["steps[1].action (line 13)", "not running here"]),
        ('[agent]\n\n[[steps]]\naction = "wait"\nhold_s = 1\n\n[[steps]]\naction = "start_agent"\n\n[[steps]]\naction = "start_agent"\n', ["steps[2].action (line 17)", "it is running here"]),
    ],
)
def test_bad_steps_are_refused_before_anything_runs(tmp_path, steps, wants):
    path = tmp_path / "bad.toml"
    path.write_text(f'name = "bad"\nduration_s = 30\n\n[camera]\nmodel = "{FIXTURES}/cameras/logitech-640x480.toml"\npad = "{FIXTURES}/pads/paper-pad.toml"\n{steps}')
    r = rig_run(path, "--logs", tmp_path / "logs", timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "bad.toml" in r.stderr and all(w in r.stderr for w in wants), r.stderr
    assert not (tmp_path / "logs").exists(), "a bad scenario left files"


def test_a_bench_test_starts_the_platform_on_its_event(tmp_path):
    """`platform.start = { on = "armed" }` in a bench test (steps alone, no agent): the
    steps arm the vehicle, and the rover drives off 1 s later, said in the record, as in
    an agent's flight."""
    path = bench_copy(tmp_path, "04-arm-disarm.toml", suffix="-platform")
    text = path.read_text().replace("\n[[steps]]", '\n[platform]\nstart = { on = "armed", delay_s = 1.0 }\npath = [{ kind = "straight", length_m = 30.0, speed_mps = 0.5 }]\n\n[[steps]]', 1)
    text = text.replace('action = "disarm"', 'action = "wait"\nhold_s = 2\nwithin_s = 5\nexpect = { armed = true }\n\n[[steps]]\naction = "disarm"')
    path.write_text(text)
    r = rig_run(path, "--logs", tmp_path / "logs", "--json")
    [e] = json.loads(r.stdout)
    assert r.returncode == 0 and e["verdict"]["passed"], r.stdout[-3000:] + r.stderr[-3000:]
    armed_at = next(s["time_s"] for s in records(e["file"], "/truth/state") if s["armed"])
    [event] = [m["message"] for m in records(e["file"], "/events") if m["message"].startswith("platform start:")]
    assert "the vehicle armed" in event, event
    departs = float(event.split("drives off at ")[1].split()[0])
    assert abs(departs - armed_at - 1.0) < 0.1, (armed_at, event)
    poses = [(p["timestamp"]["sec"] + p["timestamp"]["nsec"] * 1e-9, p["pose"]["position"]["x"]) for p in records(e["file"], "/truth/platform")]
    moved_at = next(t for t, x in poses if x - poses[0][1] > 1e-4)
    assert departs - 0.05 <= moved_at <= departs + 0.2, (departs, moved_at)


def with_agent_and_steps(tmp_path, steps, name="both", replace=()):
    """fixtures/scenarios/still-pad.toml with [agent] and `steps` added (`replace` applied
    to it first, each must hit)."""
    text = (ROOT / "fixtures" / "scenarios" / "still-pad.toml").read_text().replace('"../', f'"{FIXTURES}/')
    for old, new in replace:
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / f"{name}.toml"
    path.write_text(text + "\n[agent]\n\n" + steps)
    return path


def test_steps_and_an_agent_fly_together(tmp_path):
    """With [agent] the agent flies the landing while the steps check: the vehicle armed
    by the agent, the mode it switches to, the tracking efficiency of the record so far
    once the agent follows (a metric expectation), then landed."""
    path = with_agent_and_steps(tmp_path, '[[steps]]\naction = "wait"\nwithin_s = 20\nexpect = { armed = true, mode = "OFFBOARD" }\n\n[[steps]]\naction = "wait"\nwithin_s = 10\nexpect = { metric = { tracking_efficiency = ">= 0.6", crashed = false } }\n\n[[steps]]\naction = "wait"\nwithin_s = 30\nexpect = { landed = true }\n')
    r = rig_run(path, "--logs", tmp_path / "logs", "--json")
    [e] = json.loads(r.stdout)
    assert r.returncode == 0 and e["verdict"]["passed"], r.stdout[-3000:] + r.stderr[-3000:]
    assert e["metrics"]["cause"] == "agent_finished" and e["metrics"]["frames"] > 100
    steps = steps_of(e["file"])
    assert [s["verdict"] for s in steps] == ["passed", "passed", "passed"], steps
    seen = steps[1]["seen"]["metric.tracking_efficiency"]
    assert float(seen["value"]) >= 0.6 and steps[1]["start_s"] <= seen["time_s"] <= steps[1]["end_s"], steps[1]
    assert steps[1]["seen"]["metric.crashed"]["value"] == "false"


def test_a_metric_expectation_that_does_not_hold_fails_saying_the_value_and_when(tmp_path):
    """The same flight asked for a tracking efficiency it does not have (below 0.05):
    the step fails naming the metric, the comparison, the value of the record so far and
    when it was computed; the landing step after it is skipped."""
    path = with_agent_and_steps(tmp_path, '[[steps]]\naction = "wait"\nwithin_s = 20\nexpect = { armed = true, mode = "OFFBOARD" }\n\n[[steps]]\naction = "wait"\nwithin_s = 3\nexpect = { metric = { tracking_efficiency = "< 0.05" } }\n\n[[steps]]\naction = "wait"\nwithin_s = 35\nexpect = { landed = true }\n', "unmet")
    r = rig_run(path, "--logs", tmp_path / "logs")
    assert r.returncode == 1, r.stdout[-3000:] + r.stderr[-3000:]
    found = re.search(r"step 2 wait \(([0-9.]+)-([0-9.]+) s\) not met within 3 s: metric.tracking_efficiency: expected < 0.05, last seen ([0-9.]+) at ([0-9.]+) s", r.stdout)
    assert found, r.stdout
    start, end, value, at = map(float, found.groups())
    assert value >= 0.05 and start <= at <= end, found.group(0)
    [mcap] = (tmp_path / "logs").glob("*.mcap")
    assert [s["verdict"] for s in steps_of(mcap)] == ["passed", "failed", "skipped"]


STOP_MID_FOLLOW = (
    '[[steps]]\naction = "param_set"\nname = "COM_OF_LOSS_T"\nvalue = 1.0\nwithin_s = 5\nexpect = { param = { COM_OF_LOSS_T = 1.0 } }\n\n'
    '[[steps]]\naction = "param_set"\nname = "COM_OBL_RC_ACT"\nvalue = 4\nwithin_s = 5\nexpect = { param = { COM_OBL_RC_ACT = 4 } }\n\n'
    '[[steps]]\naction = "wait"\nwithin_s = 20\nexpect = { armed = true, mode = "OFFBOARD", altitude_m = "> 1.0" }\n\n'
    '[[steps]]\naction = "stop_agent"\nafter_s = 0.9\nwithin_s = 6\nexpect = { mode = "AUTO.LAND" }\n\n'
    '[[steps]]\naction = "wait"\nwithin_s = 30\nexpect = { landed = true }\n'
)
# Where the vehicle lands after the failsafe is PX4's business, not the agent's.
NO_LANDING_CRITERIA = [("duration_s = 60", "duration_s = 90"), ('[criteria]\nlanded_on_pad = true\ntouchdown_error_m = "< 0.10"\n', "")]


def test_stop_agent_mid_follow_then_px4s_offboard_loss_failsafe_lands(tmp_path):
    """The real agent follows; a stop_agent step ends it (SIGTERM, awaited, its exit on
    /events and /run/end); no frame goes out after; the vehicle, without setpoints,
    switches to AUTO.LAND after COM_OF_LOSS_T (1 s, not before: after_s) and lands; the
    run ends steps_done, not agent_failed."""
    path = with_agent_and_steps(tmp_path, STOP_MID_FOLLOW, "stop", NO_LANDING_CRITERIA)
    r = rig_run(path, "--logs", tmp_path / "logs", "--json")
    [e] = json.loads(r.stdout)
    assert r.returncode == 0 and e["verdict"]["passed"], r.stdout[-3000:] + r.stderr[-3000:]
    steps = steps_of(e["file"])
    assert [s["verdict"] for s in steps] == ["passed"] * 5, steps
    stop = steps[3]
    assert stop["action"] == "stop_agent" and stop["seen"]["mode"]["time_s"] >= stop["start_s"] + 0.9, stop
    end = run_end(e["file"])
    assert end["cause"] == "steps_done", end
    [stopped] = [m for m in records(e["file"], "/events") if "stopped the agent" in m["message"]]
    assert stopped["message"].startswith("step 4 stopped the agent (") and "the run goes on with the steps" in stopped["message"], stopped
    frames = records(e["file"], "/camera/frames")
    assert frames and max(f["delivered_time_s"] for f in frames) <= stop["start_s"] + 1e-6, (frames[-1], stop)
    # The agent's last words were read before the run went on.
    assert records(e["file"], "/agent/log")


def test_a_planted_failsafe_regression_fails_the_stop_agent_step(tmp_path):
    """COM_OBL_RC_ACT 5 (hold, not land): the stop_agent step fails saying the mode seen."""
    steps = STOP_MID_FOLLOW.replace("value = 4\n", "value = 5\n").replace("COM_OBL_RC_ACT = 4 }", "COM_OBL_RC_ACT = 5 }")
    path = with_agent_and_steps(tmp_path, steps, "stop-hold", NO_LANDING_CRITERIA)
    r = rig_run(path, "--logs", tmp_path / "logs")
    assert r.returncode == 1, r.stdout[-3000:] + r.stderr[-3000:]
    assert "step 4 stop_agent" in r.stdout and "mode: expected AUTO.LAND, last seen AUTO.LOITER at" in r.stdout, r.stdout
    [mcap] = (tmp_path / "logs").glob("*.mcap")
    assert run_end(mcap)["cause"] == "steps_done"


def test_start_agent_after_a_wait_then_offboard(tmp_path):
    """With a start_agent step the agent does not start with the run: the vehicle waits
    on the ground, no frame goes out, then the step starts the real agent, which arms
    and switches to OFFBOARD; it then lands and finishes the run as always."""
    steps = '[[steps]]\naction = "wait"\nhold_s = 3\nwithin_s = 5\nexpect = { landed = true, armed = false }\n\n[[steps]]\naction = "start_agent"\nwithin_s = 20\nexpect = { armed = true, mode = "OFFBOARD" }\n'
    path = with_agent_and_steps(tmp_path, steps, "start")
    r = rig_run(path, "--logs", tmp_path / "logs", "--json")
    [e] = json.loads(r.stdout)
    assert r.returncode == 0 and e["verdict"]["passed"], r.stdout[-3000:] + r.stderr[-3000:]
    steps = steps_of(e["file"])
    assert [s["verdict"] for s in steps] == ["passed", "passed"] and steps[1]["start_s"] >= 3.0, steps
    events = [m["message"] for m in records(e["file"], "/events")]
    assert "step 2 starts the agent" in events and events.index("step 2 starts the agent") < events.index("the agent connected to the frame stream"), events
    frames = records(e["file"], "/camera/frames")
    assert frames and min(f["delivered_time_s"] for f in frames) >= steps[1]["start_s"], frames[0]
    assert e["metrics"]["cause"] == "agent_finished" and e["metrics"]["landed_on_pad"], e["metrics"]


def test_bench_test_runs_the_suite_over_a_pty_pixhawk(tmp_path):
    """`rig bench-test --serial` runs the built-in suite (no scenario file) through the
    pixhawk backend against `rig hil-client --serial --hitl` on a pty cable. The
    stand-in serves one simulator session per start (as a board does from power-on),
    so each scenario gets a board of its own (`--filter`)."""
    # The scenarios tagged builtin-only say why in their file (GPS loss: the stand-in
    # flies on the truth and does not fail safe); `rig bench-test` leaves them out.
    suite = [tomllib.loads(p.read_text()) for p in sorted(BENCH.glob("*.toml"))]
    names = [s["name"] for s in suite if "builtin-only" not in s["tags"]]
    assert "bench-gps-loss" not in names and len(names) == len(suite) - 1
    for name in names:
        cable = SerialCable()
        board = RigProcess(["hil-client", "--serial", cable.names[1], "--hitl"], tmp_path)
        try:
            board.wait_for_line("connected ")
            junit = tmp_path / f"{name}.xml"
            r = subprocess.run([str(RIG), "bench-test", "--serial", cable.names[0], "--filter", name, "--logs", str(tmp_path / "logs"), "--json", "--junit", str(junit)], capture_output=True, text=True, timeout=600)
            assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:] + board.report()
            [e] = json.loads(r.stdout)
            assert e["scenario"] == name and e["verdict"]["passed"], e
            assert run_end(e["file"])["backend"] == "pixhawk"
            steps = steps_of(e["file"])
            assert steps and all(s["verdict"] == "passed" for s in steps), steps
            cases = [c.get("name") for c in ET.parse(junit).getroot().findall(".//testcase")]
            assert cases[1:] == [f"step {s['index'] + 1} {s['action']}" for s in steps]
        finally:
            board.stop()
            cable.pull()


def test_bench_test_refuses_a_missing_device(tmp_path):
    r = subprocess.run([str(RIG), "bench-test", "--serial", str(tmp_path / "ttyNONE"), "--logs", str(tmp_path / "logs")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "ttyNONE" in r.stderr, r.stderr
    assert not (tmp_path / "logs").exists()


# The whole bench suite runs on real PX4 SITL (08's builtin-only tag keeps it from a
# board over `rig bench-test`, not from PX4 SITL).
ON_REAL_PX4 = sorted(p.name for p in BENCH.glob("*.toml"))
# Where PX4 1.16 legitimately differs it reports by MAVLink EVENTs of its events
# interface and sends no STATUSTEXT on the link: a refused arming ("Arming denied: ..."
# in its console) and the GPS-loss failsafe ("Failsafe: blind land", then AUTO.LAND).
# Its copies expect the EVENT in the text's place; the refused ack and the vehicle
# staying disarmed, and the failsafe's AUTO.LAND not before EKF2_NOAID_TOUT (5 s) and
# within 7 s, are checked as on the built-in vehicle.
PX4_DIFFERS = {
    "04-arm-disarm.toml": [('statustext = "(?i)arming denied", armed = false', 'message = { name = "EVENT" }, armed = false')],
    "08-gps-loss.toml": [('within_s = 7\nexpect = { statustext = "switching to Descend" }', 'after_s = 4.5\nwithin_s = 7\nexpect = { mode = "AUTO.LAND", message = { name = "EVENT" } }'), ("hold_s = 3\nwithin_s = 10\n", "hold_s = 3\nwithin_s = 20\n")],
}


@pytest.mark.skipif(not os.environ.get("PX4_SITL_BIN"), reason="real PX4 SITL not available: set PX4_SITL_BIN to its px4 binary")
def test_the_bench_suite_on_real_px4_sitl(tmp_path):
    """The bench suite on the px4-sitl backend, one PX4 at a time: heartbeat and
    version, the parameter round trip (PX4 answers parameter messages once its startup
    script has finished, ~10 s into SITL: the first read waits, writes are sent again
    until confirmed), message rates, a refused arming (PX4's EVENT for it), takeoff /
    hover / land, the offboard-loss failsafe, RTL, GPS loss in a hover (PX4's blind
    land). Every step passes."""
    assert len(ON_REAL_PX4) == 8
    for name in ON_REAL_PX4:
        text = bench_copy(tmp_path, name, PX4_DIFFERS.get(name, ())).read_text() + '\n[backend]\nkind = "px4-sitl"\n'
        path = tmp_path / f"px4-{name}"
        path.write_text(text)
        r = rig_run(path, "--logs", tmp_path / "logs", "--json", timeout=900)
        assert r.returncode == 0, (name, r.stdout[-4000:] + r.stderr[-4000:])
        [e] = json.loads(r.stdout)
        assert run_end(e["file"])["backend"] == "px4-sitl" and e["metrics"]["cause"] == "steps_done", (name, e["metrics"])
        steps = steps_of(e["file"])
        assert len(steps) == len(tomllib.loads(text)["steps"]) and all(s["verdict"] == "passed" for s in steps), (name, steps)


WORKFLOW = ROOT / ".github" / "workflows" / "nightly.yml"
CHECK_JSONSCHEMA = ROOT / ".venv" / "bin" / "check-jsonschema"


def lint_workflow(path):
    return subprocess.run([str(CHECK_JSONSCHEMA), "--builtin-schema", "vendor.github-workflows", str(path)], capture_output=True, text=True, timeout=120)


def test_the_nightly_workflow_is_a_valid_github_workflow(tmp_path):
    """Checked with check-jsonschema (PyPI) against GitHub's workflow schema it ships;
    a broken copy is refused, so the check can fail."""
    r = lint_workflow(WORKFLOW)
    assert r.returncode == 0, r.stdout + r.stderr
    broken = tmp_path / "broken.yml"
    broken.write_text(WORKFLOW.read_text().replace("runs-on: ubuntu-24.04\n    timeout-minutes: 60", "runs_on: ubuntu-24.04\n    timeout-minutes: sixty", 1))
    r = lint_workflow(broken)
    assert r.returncode != 0 and "timeout-minutes" in (r.stdout + r.stderr), r.stdout + r.stderr


def test_the_nightly_workflow_runs_what_the_rig_has():
    """Every fixture it names exists, every suite folder is a suite, and every rig
    command it runs passes only flags that `rig SUBCOMMAND --help` lists."""
    text = WORKFLOW.read_text()
    for path in set(re.findall(r"fixtures/[a-z0-9_./-]+", text)):
        assert (ROOT / path.rstrip("/")).exists() or "${{" in path, path
    suites = re.search(r"suite: \[([^\]]+)\]", text).group(1).split(", ")
    assert "bench" in suites and all(list((ROOT / "fixtures" / s).glob("*.toml")) for s in suites)
    assert re.search(r"shard: \[1, 2, 3, 4\]", text) and "--shard ${{ matrix.shard }}/4" in text
    for line in re.findall(r"run: target/release/rig ([^\n>$]+)", text):
        words = line.replace("${{ matrix.shard }}", "1").replace("${{ matrix.suite }}", "bench").split()
        sub = words[0]
        flags = [w for w in words if w.startswith("--")]
        usage = subprocess.run([str(RIG), sub, "--help"], capture_output=True, text=True, timeout=30).stdout
        for flag in flags:
            assert flag in usage, (sub, flag)


def test_the_review_shows_the_steps_timeline_and_the_dashboard_a_steps_column(tmp_path):
    from test_dashboard import TOKEN, http

    planted = bench_copy(tmp_path, "06-offboard-loss-failsafe.toml", [("value = 4\n", "value = 5\n"), ("COM_OBL_RC_ACT = 4 }", "COM_OBL_RC_ACT = 5 }")])
    logs = tmp_path / "logs"
    assert rig_run(planted, "--logs", logs).returncode == 1
    [path] = logs.glob("*.mcap")
    out = tmp_path / "review"
    r = subprocess.run([str(RIG), "review", str(path), "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    html = (out / "index.html").read_text()
    table = html[html.index('<table id="steps">'):]
    table = table[: table.index("</table>")]
    assert table.count("<tr class=") == 10
    assert '<tr class="failed"><td>step 9 stop_setpoints</td>' in table and "expected AUTO.LAND" in table
    assert table.count('<tr class="passed">') == 8 and table.count('<tr class="skipped">') == 1
    serve = RigProcess(["serve", "--logs", str(logs), "--addr", "127.0.0.1:0", "--token", TOKEN, "--scenarios", str(BENCH)], ROOT)
    try:
        base = serve.wait_for_line("listening ", timeout=20).split()[1]
        status, _, body = http(f"http://{base}/api/runs" if not base.startswith("http") else base + "/api/runs")
        assert status == 200, body
        runs = json.loads(body)
        runs = runs.get("runs", runs) if isinstance(runs, dict) else runs
        [run] = [x for x in runs if x["path"].endswith(".mcap")]
        assert run["steps"] == "8/10 passed; step 9 stop_setpoints failed", run
    finally:
        serve.stop()
    page = (ROOT / "rig" / "src" / "serve" / "assets" / "dashboard.html").read_text()
    assert "<th>steps</th>" in page and "r.steps" in page
