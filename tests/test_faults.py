"""Faults end to end: the fixtures/faults/ suite flown by the real rig and agent (no PX4
needed), each fault kind checked in the record where and when it was injected, in the
/run/end counts, and in its effect on the receiver; a ground station on a real UDP
socket sees exactly what the record says was delivered to it; the same seed gives the
same faults and metrics; bad [[faults]] entries are refused before anything runs."""

import base64
import json
import socket
import subprocess
import threading
from collections import Counter

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from conftest import RIG, ROOT, records, run_end

FAULTS = ROOT / "fixtures/faults"
SCENARIOS = ROOT / "fixtures/scenarios"


def rig_run(*args, timeout=900):
    return subprocess.run([str(RIG), "run", *map(str, args)], capture_output=True, text=True, timeout=timeout)


def variant(tmp_path, text, name, replace=()):
    """A scenario written under tmp_path from a fixture's text, its relative paths made
    absolute, some of its text changed."""
    text = text.replace('"../', f'"{ROOT / "fixtures"}/')
    for old, new in replace:
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    """The whole fixtures/faults/ folder flown once: {scenario name: (evaluation, mcap)}."""
    logs = tmp_path_factory.mktemp("faults") / "logs"
    r = rig_run(FAULTS, "--logs", logs, "--json")
    evaluations = json.loads(r.stdout) if r.stdout.strip() else []
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return {e["scenario"]: (e, e["file"]) for e in evaluations}


def leg(path, source, destination):
    [counts] = [c for c in run_end(path)["links"] if c["source"] == source and c["destination"] == destination]
    return counts


def fault_events(path):
    return records(path, "/faults")


def check_counts(path, source, destination):
    """/run/end's counts of a direction agree with its messages on /mavlink."""
    messages = mavlink(path, source, destination)
    counts = leg(path, source, destination)
    outcome = Counter((m.get("fault") or {}).get("outcome", "delivered") for m in messages)
    assert counts["sent"] == len(messages)
    assert counts["dropped"] == outcome["dropped"] + outcome["corrupted"]
    assert counts["corrupted"] == outcome["corrupted"]
    copies = sum(len(m["fault"]["delivered_time_s"]) - 1 for m in messages if m.get("fault") and m["fault"]["outcome"] == "delivered")
    assert counts["duplicated"] == copies
    return messages, counts


def test_the_suite_passes_and_every_fault_starts_where_and_when_it_was_scheduled(suite):
    names = {p.stem for p in FAULTS.glob("*.toml")}
    assert {n.removeprefix("faults-") for n in suite} == names
    for name, (evaluation, path) in suite.items():
        assert evaluation["verdict"]["passed"], (name, evaluation["verdict"])
        events = fault_events(path)
        starts = [e for e in events if e["event"] == "start"]
        assert starts, name
        for e in events:
            assert e["params"] is not None and e["kind"] and e["target"]
    glitches = fault_events(suite["faults-camera-glitches"][1])
    assert [(e["index"], e["event"], round(e["time_s"], 3)) for e in glitches] == [
        (0, "start", 6.0), (0, "end", 6.5), (1, "start", 7.0), (1, "end", 7.5), (2, "start", 8.0), (2, "end", 9.0), (3, "start", 9.5), (3, "end", 10.5),
    ]
    [occlusion] = [e for e in glitches if e["index"] == 2 and e["event"] == "start"]
    assert occlusion["params"] == {"size": 0.2, "x": 0.3, "y": 0.3} and occlusion["kind"] == "camera_occlusion"


def test_loss_drops_messages_and_latency_delays_them_in_simulated_time(suite):
    path = suite["faults-agent-link-loss"][1]
    for source, destination in [("agent", "vehicle"), ("vehicle", "agent")]:
        messages, counts = check_counts(path, source, destination)
        share = counts["dropped"] / counts["sent"]
        assert 0.25 < share < 0.35, (source, share)
        for m in messages:
            assert m["fault"]["faults"], m
            if m["fault"]["outcome"] == "delivered":
                [at] = m["fault"]["delivered_time_s"]
                assert at - m["_t"] >= 0.2 - 1e-6
            else:
                assert m["fault"]["delivered_time_s"] == []
    # The effect at the receiver: the vehicle acknowledges a command only once it has
    # arrived, 200 ms after the agent sent it, in simulated time.
    log = [(m, t) for m, t in timed_mavlink(path)]
    commands = [(m, t) for m, t in log if m["source"] == "agent" and m["name"] == "COMMAND_LONG" and m["fault"]["outcome"] == "delivered"]
    acks = [(m, t) for m, t in log if m["source"] == "vehicle" and m["name"] == "COMMAND_ACK"]
    assert commands and acks
    for ack, t in acks:
        before = [(c, ct) for c, ct in commands if c["fields"]["command"]["type"] == ack["fields"]["command"]["type"] and ct <= t]
        assert before, ack
        # Two commands of a kind can be in flight at once (a disarm, then the forced
        # disarm a frame later): the ack answers the latest that had arrived.
        arrived = [(c, ct) for c, ct in before if c["fault"]["delivered_time_s"][0] <= t + 1e-9]
        assert arrived, ("acknowledged before any such command arrived", ack, before[-1])
        command, sent_at = arrived[-1]
        assert t - sent_at >= 0.2 - 1e-6


def timed_mavlink(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=["/mavlink"]):
            d = json.loads(m.data)
            d["_t"] = m.log_time * 1e-9
            yield d, d["_t"]


def records_timed(path, source, destination):
    return [m for m, _ in timed_mavlink(path) if m["source"] == source and m["destination"] == destination]


def mavlink(path, source, destination):
    """A direction's messages on /mavlink, each with the time the router took it (`_t`)."""
    return records_timed(path, source, destination)


def test_an_outage_drops_everything_in_its_window_and_the_vehicle_fails_safe(tmp_path):
    scenario = variant(tmp_path, (FAULTS / "agent-link-outage.toml").read_text(), "outage-2s", [("duration_s = 0.6", "duration_s = 2.0")])
    r = rig_run(scenario, "--logs", tmp_path / "logs", "--json")
    [evaluation] = json.loads(r.stdout)
    path = evaluation["file"]
    messages, counts = check_counts(path, "agent", "vehicle")
    inside = [m for m in messages if 8.0 <= m["_t"] < 10.0]
    outside = [m for m in messages if not 8.0 <= m["_t"] < 10.0]
    assert inside and all(m["fault"]["outcome"] == "dropped" and m["fault"]["faults"] == [0] for m in inside)
    assert all("fault" not in m for m in outside)
    assert counts["dropped"] == len(inside)
    # No setpoint for longer than COM_OF_LOSS_T (1 s): the vehicle leaves offboard, as
    # PX4's failsafe does, about 1 s into the outage; the agent's reaction is recorded.
    modes = [(s["time_s"], s["mode"]) for s in records(path, "/truth/state")]
    left = next(t for t, mode in modes if t > 8.0 and mode != "OFFBOARD")
    assert 8.9 < left < 9.3, left
    assert any("Failsafe" in line["message"] for line in records(path, "/agent/log"))
    assert evaluation["metrics"]["cause"] in ("agent_failed", "agent_finished", "duration_reached")


def test_jitter_reorder_duplicates_and_corruption_are_recorded_and_counted(suite):
    path = suite["faults-link-jitter-reorder-duplicate"][1]
    to_vehicle, up = check_counts(path, "agent", "vehicle")
    to_agent, down = check_counts(path, "vehicle", "agent")
    for counts in (up, down):
        assert counts["duplicated"] > 0 and counts["corrupted"] > 0 and counts["delayed"] > 0
    # Reordered: some later message of the agent arrives before an earlier one.
    delivered = [m["fault"]["delivered_time_s"][0] if m.get("fault") and m["fault"]["delivered_time_s"] else m["_t"] for m in to_vehicle if (m.get("fault") or {}).get("outcome", "delivered") == "delivered"]
    assert any(b < a for a, b in zip(delivered, delivered[1:]))
    # Jitter: 20 ms plus up to 30 ms, in order.
    lags = [m["fault"]["delivered_time_s"][0] - m["_t"] for m in to_agent if m.get("fault") and m["fault"]["delivered_time_s"]]
    assert min(lags) >= 0.02 - 1e-6 and max(lags) > 0.03
    arrivals = [m["fault"]["delivered_time_s"][0] for m in to_agent if m.get("fault") and m["fault"]["delivered_time_s"]]
    assert arrivals == sorted(arrivals), "jitter delays, it does not reorder"
    corrupted = [m for m in to_vehicle + to_agent if m.get("fault") and m["fault"]["outcome"] == "corrupted"]
    assert corrupted and all(3 in m["fault"]["faults"] for m in corrupted)


def test_a_bandwidth_cap_paces_and_drops_at_its_rate(tmp_path):
    """The vehicle's telemetry to the agent through a 57600-baud radio (5760 bytes/s,
    a 2 kB queue): far less than the built-in vehicle's onboard rates, so most of it is
    dropped, and the default agent, starved of telemetry, ends its mission safely."""
    text = (FAULTS / "camera-drop-20.toml").read_text().split("[[faults]]")[0] + '[[faults]]\nkind = "bandwidth"\ntarget = "vehicle->agent"\nparams = { bytes_per_s = 5760, queue_bytes = 2048 }\n'
    r = rig_run(variant(tmp_path, text, "radio"), "--logs", tmp_path / "logs", "--json")
    [evaluation] = json.loads(r.stdout)
    path = evaluation["file"]
    messages, counts = check_counts(path, "vehicle", "agent")
    assert counts["dropped"] > 0 and counts["delayed"] > 0
    # What got through left the radio at most 5760 bytes a second.
    out = sorted((m["fault"]["delivered_time_s"][0], len(base64.b64decode(m["raw"]))) for m in messages if m["fault"]["outcome"] == "delivered")
    assert out
    for second in range(1, int(out[-1][0])):
        sent = sum(n for t, n in out if second <= t < second + 1)
        assert sent <= 5760 + 280, (second, sent)
    assert sum(n for t, n in out if 5 <= t < 6) > 5000, "the radio is kept busy"
    assert not evaluation["metrics"]["landed_on_pad"]


def test_camera_drops_go_as_ticks_the_agent_cannot_detect_in(suite):
    path = suite["faults-camera-drop-20"][1]
    frames = records(path, "/camera/frames")
    dropped = [f for f in frames if f["fault"]["dropped"]]
    assert 0.12 < len(dropped) / len(frames) < 0.28
    assert all(f["answered"] and not f["detected"] and f["fault"]["image_crc32"] is None for f in dropped)
    assert all(f["fault"]["image_crc32"] is not None for f in frames if not f["fault"]["dropped"])


def test_a_frozen_frame_repeats_with_fresh_timestamps(suite):
    path = suite["faults-camera-freeze-descent"][1]
    [start, end] = fault_events(path)
    assert start["reason"].startswith("the agent reached DESCEND") and end["time_s"] - start["time_s"] == pytest.approx(2.0)
    frames = records(path, "/camera/frames")
    frozen = [f for f in frames if f["fault"]["frozen"]]
    # Faults change before a step: a frame delivered at the very time the trigger was
    # seen went out before it; one delivered at the end's time, before the end.
    inside = [f for f in frames if start["time_s"] < f["delivered_time_s"] <= end["time_s"] + 1e-9]
    assert frozen == inside and len(frozen) >= 50
    assert len({f["fault"]["image_crc32"] for f in frozen}) == 1, "the same image again"
    times = [f["capture_time_s"] for f in frozen]
    assert times == sorted(times) and len(set(times)) == len(times), "fresh timestamps"
    after = [f for f in frames if f["delivered_time_s"] > end["time_s"] + 1e-9]
    assert after and after[0]["fault"]["image_crc32"] != frozen[0]["fault"]["image_crc32"]


def test_blackout_glare_occlusion_and_latency_act_in_their_windows(suite):
    path = suite["faults-camera-glitches"][1]
    frames = records(path, "/camera/frames")
    by_fault = {i: [f for f in frames if i in f["fault"]["faults"]] for i in range(4)}
    assert all(by_fault.values())
    assert all(6.0 <= f["delivered_time_s"] < 6.5 and not f["detected"] for f in by_fault[0]), "nothing to see in the dark"
    assert len({f["fault"]["image_crc32"] for f in by_fault[0]}) == 1, "every black frame is the same"
    assert all(7.0 <= f["delivered_time_s"] < 7.5 for f in by_fault[1])
    base = min(f["delivered_time_s"] - f["capture_time_s"] for f in frames)
    for f in by_fault[3]:
        assert f["delivered_time_s"] - f["capture_time_s"] >= base + 0.1 - 1e-6, "delivered late in simulated time"


def test_a_dead_camera_closes_the_stream_and_the_agent_ends_safely(tmp_path):
    text = (FAULTS / "camera-drop-20.toml").read_text().split("[[faults]]")[0] + '[[faults]]\nkind = "camera_death"\ntarget = "camera"\ntrigger = { altitude_below_m = 2.0 }\n'
    r = rig_run(variant(tmp_path, text, "camera-death"), "--logs", tmp_path / "logs", "--json")
    [evaluation] = json.loads(r.stdout)
    path = evaluation["file"]
    [start] = fault_events(path)
    assert start["reason"].startswith("the drone came below 2 m") and start["time_s"] > 5.0
    frames = records(path, "/camera/frames")
    assert frames and max(f["delivered_time_s"] for f in frames) <= start["time_s"] + 1e-9, "no frame after the death"
    # The agent's exit status 5: the camera is gone (its safe end).
    assert evaluation["metrics"]["agent_exit_code"] == 5, evaluation["metrics"]


def test_the_same_seed_gives_the_same_faults_and_metrics(suite, tmp_path):
    first, first_path = suite["faults-agent-link-loss"]
    r = rig_run(FAULTS / "agent-link-loss.toml", "--logs", tmp_path / "logs", "--json")
    [second] = json.loads(r.stdout)
    assert second["metrics"] == first["metrics"]
    fates = lambda p: [(m["source"], m["sequence"], m["fault"]["outcome"], m["fault"]["delivered_time_s"]) for m, _ in timed_mavlink(p) if m["source"] in ("agent", "vehicle")]
    assert fates(second["file"]) == fates(first_path)
    assert run_end(second["file"])["links"] == run_end(first_path)["links"]


def test_a_ground_station_gets_exactly_what_the_record_says_was_delivered(tmp_path):
    """The GCS legs on a real UDP socket: vehicle -> GCS under loss, duplication and bit
    flips, and the agent's messages reaching the GCS (agent -> GCS)."""
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(0.5)
    datagrams = []
    done = threading.Event()

    def listen():
        while not done.is_set():
            try:
                datagrams.append(receiver.recv(65536))
            except socket.timeout:
                pass

    thread = threading.Thread(target=listen, daemon=True)
    thread.start()
    text = (SCENARIOS / "default.toml").read_text().replace("[criteria]", '''[[faults]]
kind = "loss"
target = "vehicle->gcs"
params = { probability = 0.3 }

[[faults]]
kind = "duplicate"
target = "vehicle->gcs"
params = { probability = 0.2 }

[[faults]]
kind = "corrupt"
target = "vehicle->gcs"
params = { probability = 0.1 }

[criteria]''')
    try:
        r = rig_run(variant(tmp_path, text, "gcs"), "--logs", tmp_path / "logs", "--json", "--gcs", f"127.0.0.1:{receiver.getsockname()[1]}")
    finally:
        done.set()
        thread.join(5)
    [evaluation] = json.loads(r.stdout)
    path = evaluation["file"]
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    received = Counter()
    bad_crc = 0
    for d in datagrams:
        for m in parser.parse_buffer(d) or []:
            if m.get_type() == "BAD_DATA":
                bad_crc += "CRC" in str(getattr(m, "reason", ""))
            else:
                received[bytes(m.get_msgbuf())] += 1
    expected = Counter()
    for source in ("vehicle", "agent"):
        messages, counts = check_counts(path, source, "gcs")
        assert counts["sent"] > 100, source
        for m in messages:
            fate = m.get("fault")
            copies = 1 if fate is None else (len(fate["delivered_time_s"]) if fate["outcome"] == "delivered" else 0)
            expected[base64.b64decode(m["raw"])] += copies
    assert received == expected
    vehicle_counts = leg(path, "vehicle", "gcs")
    assert vehicle_counts["dropped"] > 0 and vehicle_counts["duplicated"] > 0 and vehicle_counts["corrupted"] > 0
    assert bad_crc >= vehicle_counts["corrupted"] * 0.9, (bad_crc, vehicle_counts)
    # A ground station sees the agent's messages, as through a companion computer.
    assert any(m["source"] == "agent" for m in records_timed(path, "agent", "gcs"))


def statustexts(path):
    """The vehicle's STATUSTEXTs with their times, chunks of one text joined."""
    texts, parts = [], {}
    for m, t in timed_mavlink(path):
        if m["name"] != "STATUSTEXT" or m["source"] != "vehicle" or m["destination"] != "agent":
            continue
        f = m["fields"]
        text = f["text"] if isinstance(f["text"], str) else bytes(f["text"]).decode()
        text = text.rstrip("\x00")
        if f.get("id", 0) == 0:
            texts.append((t, text))
        else:
            parts.setdefault(f["id"], (t, []))[1].append(text)
    texts += [(t, "".join(chunks)) for t, chunks in parts.values()]
    return sorted(texts)


def test_gps_loss_on_the_builtin_is_reported_at_once_and_its_failsafe_descends(suite):
    """The fix goes at FOLLOW: GPS_RAW_INT says fix type 0 with no satellites from
    then on, SYS_STATUS's GPS health bit clears, EKF2_NOAID_TOUT (5 s) later PX4's
    failsafe switches to Descend (AUTO.LAND in the heartbeat), the agent's OFFBOARD is
    refused, and the vehicle comes down level, carried east by the wind from the west."""
    evaluation, path = suite["faults-gps-loss-follow"]
    [start] = [e for e in fault_events(path) if e["event"] == "start"]
    assert start["kind"] == "gps_loss" and "FOLLOW" in start["reason"], start
    t0 = start["time_s"]
    fixes = [(t, m["fields"]) for m, t in timed_mavlink(path) if m["name"] == "GPS_RAW_INT" and m["source"] == "vehicle" and m["destination"] == "agent"]
    before = [f for t, f in fixes if 3 < t < t0]
    after = [f for t, f in fixes if t >= t0 + 0.01]
    assert before and after
    assert all(f["fix_type"]["type"] == "GPS_FIX_TYPE_3D_FIX" and f["satellites_visible"] == 12 for f in before)
    assert all(f["fix_type"]["type"] == "GPS_FIX_TYPE_NO_FIX" and f["satellites_visible"] == 0 for f in after)
    health = [(t, m["fields"]["onboard_control_sensors_health"]) for m, t in timed_mavlink(path) if m["name"] == "SYS_STATUS" and m["source"] == "vehicle" and m["destination"] == "agent"]
    assert all("SENSOR_GPS" in h for t, h in health if 3 < t < t0) and all("SENSOR_GPS" not in h for t, h in health if t > t0 + 0.01)
    texts = statustexts(path)
    [(t_lost, _)] = [(t, x) for t, x in texts if x == "GNSS data fusion stopped"]
    [(t_failsafe, _)] = [(t, x) for t, x in texts if x == "Failsafe activated: Autopilot disengaged, switching to Descend"]
    assert abs(t_lost - t0) < 0.05 and abs(t_failsafe - (t0 + 5.0)) < 0.05, (t0, t_lost, t_failsafe)
    truth = records(path, "/truth/state")
    descend = [s for s in truth if s["time_s"] > t_failsafe + 0.1 and s["feet_in_contact"] == 0]
    assert descend and all(s["mode"] == "AUTO.LAND" for s in descend)
    # Level and down, carried by the 2 m/s wind from the west.
    assert descend[-1]["drone_pos_ned"][1] - descend[0]["drone_pos_ned"][1] > 0.5, (descend[0]["drone_pos_ned"], descend[-1]["drone_pos_ned"])
    assert all(s["drone_vel_ned"][2] > 0.2 for s in descend[len(descend) // 2 :])
    refused = [m for m, t in timed_mavlink(path) if t > t_failsafe and m["name"] == "COMMAND_ACK" and m["source"] == "vehicle" and m["fields"]["command"]["type"] == "MAV_CMD_DO_SET_MODE"]
    assert all(m["fields"]["result"]["type"] == "MAV_RESULT_TEMPORARILY_REJECTED" for m in refused)
    assert evaluation["metrics"]["crashed"] is False and evaluation["verdict"]["passed"]


def test_a_weak_motor_is_driven_harder_from_its_start_and_the_landing_holds(suite):
    evaluation, path = suite["faults-motor-weak"]
    [start] = [e for e in fault_events(path) if e["event"] == "start"]
    assert (start["kind"], round(start["time_s"], 3), start["params"]) == ("motor_failure", 8.0, {"motor": 1, "thrust": 0.75})
    # The thrusts balance the torques either way; what shows the fault is that the
    # first motor needs a third more command than its diagonal neighbour for the same
    # thrust (1 / 0.75), from the fault's start and not before.
    truth = records(path, "/truth/state")
    ratio = lambda s: s["motor_commands"][0] / s["motor_commands"][1]
    flying = lambda s: s["feet_in_contact"] == 0 and s["motor_commands"][1] > 0.2
    before = [ratio(s) for s in truth if flying(s) and 5 < s["time_s"] < 8]
    after = [ratio(s) for s in truth if flying(s) and 8.5 < s["time_s"]]
    assert before and after
    mean = lambda xs: sum(xs) / len(xs)
    assert abs(mean(before) - 1.0) < 0.08 and abs(mean(after) - 1 / 0.75) < 0.1, (mean(before), mean(after))
    assert evaluation["verdict"]["passed"] and evaluation["metrics"]["landed_on_pad"], evaluation


def test_a_dead_motor_brings_the_vehicle_down(tmp_path):
    scenario = variant(tmp_path, (FAULTS / "motor-weak.toml").read_text(), "motor-dead", [("thrust = 0.75", "thrust = 0.0")])
    r = rig_run(scenario, "--logs", tmp_path / "logs", "--json")
    [evaluation] = json.loads(r.stdout)
    assert r.returncode == 1 and not evaluation["verdict"]["passed"], evaluation
    truth = records(evaluation["file"], "/truth/state")
    after = [s for s in truth if s["time_s"] > 8.3]
    assert max(s["rotor_thrust_n"][0] for s in after) < 0.01, "a dead motor gives no thrust"
    assert max(s["rotor_thrust_n"][0] for s in truth if s["time_s"] < 7.9 and s["armed"]) > 1.0
    contacts = records(evaluation["file"], "/truth/contact")
    assert evaluation["metrics"]["crashed"] or any(c.get("impact_speed_mps", 0) > 2.0 for c in contacts), contacts


BAD = [
    ('[[faults]]\nkind = "loss"\ntarget = "agent->vehicle"\nparams = { probability = 1.5 }\n', "faults[0].params.probability (line {line})", "a probability from 0 to 1"),
    ('[[faults]]\nkind = "camera_freeze"\ntarget = "vehicle->agent"\n', "faults[0].target (line {line})", "camera"),
    ('[[faults]]\nkind = "latency"\ntarget = "agent->vehicle"\nparams = { latency_ms = 200, gain = 2 }\n', "faults[0].params.gain (line {line})", "only latency_ms, jitter_ms"),
    ('[[faults]]\nkind = "outage"\ntarget = "agent->vehicle"\ntrigger = { agent_stage = "NAPPING" }\n', "faults[0].trigger.agent_stage (line {line})", "DESCEND"),
    ('[[faults]]\nkind = "motor_failure"\ntarget = "motor"\nparams = { motor = 5 }\n', "faults[0].params.motor (line {line})", "a motor, 1 to 4"),
    ('[[faults]]\ntarget = "gps"\nparams = { north_m = 20 }\nkind = "gps_glitch"\n', "faults[0].kind (line {line})", "only on px4-sitl, pixhawk"),
    ('[[faults]]\ntarget = "px4"\nparams = { unit = "SENSOR_GPS", failure = "OFF" }\nkind = "px4_failure"\n', "faults[0].kind (line {line})", "only on px4-sitl"),
]


@pytest.mark.parametrize("entry,field,expected", BAD)
def test_bad_fault_entries_are_refused_before_anything_runs(tmp_path, entry, field, expected):
    text = (FAULTS / "camera-drop-20.toml").read_text().split("[[faults]]")[0]
    line = len(text.splitlines()) + len(entry.splitlines())
    scenario = variant(tmp_path, text + entry, "bad")
    logs = tmp_path / "logs"
    r = rig_run(scenario, "--logs", logs)
    assert r.returncode == 2, r.stderr
    assert scenario.name in r.stderr and field.format(line=line) in r.stderr and expected in r.stderr, r.stderr
    assert not logs.exists() or not any(logs.iterdir()), "nothing written"


def test_the_review_lists_the_faults_and_shades_their_windows(suite, tmp_path):
    path = suite["faults-camera-glitches"][1]
    out = tmp_path / "review"
    r = subprocess.run([str(RIG), "review", path, "--out", out], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    page = (out / "index.html").read_text()
    table = page[page.index('<table id="faults">') : page.index("</table>", page.index('<table id="faults">'))]
    assert [kind in table for kind in ("camera_blackout", "camera_glare", "camera_occlusion", "camera_latency")] == [True] * 4
    assert "6.000 s</td><td>6.500 s" in table
    # Every time plot carries the windows' legend entry.
    for stem in ("altitude", "north", "east", "error", "detection", "wind"):
        assert "faults (4)" in (out / f"{stem}.svg").read_text(), stem
