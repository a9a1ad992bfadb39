"""Scenario runs end to end: the default scenario with the real agent process, its
MCAP checked by the independent Python reader and re-judged by `rig eval`;
determinism; a killed rig; malformed scenarios; agents that crash, hang or never
arm fail their own runs only."""

import json
import os
import re
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET

from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from conftest import RIG, ROOT

SCENARIOS = ROOT / "fixtures/scenarios"
# Every documented topic but PX4's console, which only runs that start PX4 have, and
# /faults, which only runs with faults have (tests/test_faults.py).
TOPICS = [t for t in re.findall(r"^\| `(/[a-z0-9/]+)` \|", (ROOT / "schemas/topics.md").read_text(), re.M) if t not in ("/px4/log", "/faults")]


def rig_run(*args, timeout=600):
    return subprocess.run([str(RIG), "run", *map(str, args)], capture_output=True, text=True, timeout=timeout)


def test_default_scenario_records_every_topic_and_eval_agrees(tmp_path):
    logs = tmp_path / "logs"
    junit = tmp_path / "junit.xml"
    r = rig_run(SCENARIOS / "default.toml", "--logs", logs, "--json", "--junit", junit, "--review")
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    [evaluation] = json.loads(r.stdout)
    assert evaluation["verdict"]["passed"]
    mcap_file = evaluation["file"]
    assert mcap_file.startswith(str(logs)) and "default-landing" in mcap_file and "seed1" in mcap_file
    # --review: the report beside the record.
    report = mcap_file[: -len(".mcap")] + "-review/index.html"
    assert f"rig: report {report}" in r.stderr and 'id="verdict">PASS' in open(report).read()

    # The independent reader: every documented topic, schemas, attachments, metadata.
    assert len(TOPICS) == 13, TOPICS
    with open(mcap_file, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(TOPICS) <= set(topics), set(TOPICS) - set(topics)
        for c in topics.values():
            assert c.message_encoding == "json"
            assert summary.schemas[c.schema_id].encoding == "jsonschema"
        assert summary.schemas[topics["/camera/image"].schema_id].name == "foxglove.CompressedImage"
        assert summary.schemas[topics["/tf"].schema_id].name == "foxglove.FrameTransforms"
        assert all(s.compression == "zstd" for s in summary.chunk_indexes)
        names = {a.name for a in reader.iter_attachments()}
        assert {"scenario.toml", "pad.toml", "camera.toml", "agent.toml"} <= names
        [meta] = [m for m in reader.iter_metadata() if m.name == "run"]
        assert meta.metadata["seed"] == "1" and meta.metadata["backend"] == "builtin"
        counts = {}
        for _, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/mavlink" and counts[channel.topic] < 50:
                m = json.loads(message.data)
                assert m["source"] in ("vehicle", "agent") and m["raw"]
    sources = set()
    with open(mcap_file, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=["/mavlink"]):
            sources.add(json.loads(message.data)["source"])
    assert sources == {"vehicle", "agent"}

    # `rig eval` on the file alone gives exactly what `rig run` said.
    e = subprocess.run([str(RIG), "eval", mcap_file, "--json"], capture_output=True, text=True)
    assert e.returncode == 0, e.stderr
    assert json.loads(e.stdout)[0] == evaluation

    suite = ET.parse(junit).getroot()
    assert suite.get("tests") == "1" and suite.get("failures") == "0"


def test_same_seed_twice_gives_identical_metrics(tmp_path):
    a = json.loads(rig_run(SCENARIOS / "still-pad.toml", "--logs", tmp_path / "a", "--json").stdout)[0]
    b = json.loads(rig_run(SCENARIOS / "still-pad.toml", "--logs", tmp_path / "b", "--json").stdout)[0]
    assert a["metrics"] == b["metrics"]


def test_a_killed_rig_leaves_a_readable_record(tmp_path):
    logs = tmp_path / "logs"
    p = subprocess.Popen([str(RIG), "run", str(SCENARIOS / "paper/follow-0.50.toml"), "--logs", str(logs)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    mcap_file = None
    while time.monotonic() < deadline:
        files = list(logs.glob("*.mcap")) if logs.exists() else []
        if files and files[0].stat().st_size > 2_000_000:
            mcap_file = files[0]
            break
        time.sleep(0.05)
    assert mcap_file is not None, "the run never wrote 2 MB"
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=10)
    subprocess.run(["pkill", "-9", "-f", f"camera-model {SCENARIOS}"], check=False)

    # The independent reader, record by record, up to the last complete chunk.
    messages = 0
    try:
        with open(mcap_file, "rb") as f:
            for record in StreamReader(f, skip_magic=False).records:
                if type(record).__name__ == "Message":
                    messages += 1
    except Exception:
        pass
    assert messages >= 100, f"only {messages} messages before the cut"
    e = subprocess.run([str(RIG), "eval", str(mcap_file), "--json"], capture_output=True, text=True)
    assert e.returncode == 1, e.stderr
    [evaluation] = json.loads(e.stdout)
    assert not evaluation["metrics"]["completed"]
    assert "cut short" in " ".join(evaluation["verdict"]["failures"])
    assert evaluation["metrics"]["frames"] > 0


def test_a_malformed_scenario_is_refused_before_anything_starts(tmp_path):
    bad = tmp_path / "bad.toml"
    text = (SCENARIOS / "still-pad.toml").read_text().replace('touchdown_error_m = "< 0.10"', 'touchdown_error_m = "small"')
    text = text.replace("../cameras", str(ROOT / "fixtures/cameras")).replace("../pads", str(ROOT / "fixtures/pads"))
    bad.write_text(text)
    logs = tmp_path / "logs"
    r = rig_run(SCENARIOS / "still-pad.toml", bad, "--logs", logs)
    assert r.returncode == 2
    assert "bad.toml" in r.stderr and "criteria.touchdown_error_m (line" in r.stderr, r.stderr
    assert not logs.exists(), "something ran"
    bad.write_text(text.replace("duration_s = 60", "duration_s = \"long\""))
    r = rig_run(bad, "--logs", logs)
    assert r.returncode == 2 and "line 4" in r.stderr and "duration_s" in r.stderr, r.stderr


HANG = """
import socket, sys, time
uri = sys.argv[sys.argv.index("--camera") + 1]
host, port = uri[len("tcp://"):].rsplit(":", 1)
s = socket.create_connection((host, int(port)))
time.sleep(60)
"""


def failing_scenarios(tmp_path):
    hang = tmp_path / "hang.py"
    hang.write_text(HANG)
    base = (SCENARIOS / "still-pad.toml").read_text()
    base = base.replace("../cameras", str(ROOT / "fixtures/cameras")).replace("../pads", str(ROOT / "fixtures/pads"))
    never = tmp_path / "never-arms.toml"
    never.write_text("[mission]\nprestream_s = 1000\n")
    out = tmp_path / "suite"
    out.mkdir()
    cases = {
        "crash": f'[agent]\ncommand = ["sh", "-c", "echo agent: boom >&2; kill -SEGV $$"]\n',
        "hang": f'[agent]\ncommand = ["{sys.executable}", "{hang}"]\n',
        "never-arms": f'[agent]\nconfig = "{never}"\n',
    }
    for name, agent in cases.items():
        text = base.replace('name = "still-pad-landing"', f'name = "agent-{name}"').replace("duration_s = 60", "duration_s = 12")
        text = text.replace("[criteria]", agent + "\n[criteria]")
        (out / f"{name}.toml").write_text(text)
    return out


def test_agents_that_crash_hang_or_never_arm_fail_their_runs_only(tmp_path):
    suite = failing_scenarios(tmp_path)
    (suite / "good.toml").write_text((SCENARIOS / "still-pad.toml").read_text().replace("../cameras", str(ROOT / "fixtures/cameras")).replace("../pads", str(ROOT / "fixtures/pads")))
    junit = tmp_path / "junit.xml"
    logs = tmp_path / "logs"
    r = rig_run(suite, "--logs", logs, "--jobs", "2", "--json", "--junit", junit)
    assert r.returncode == 1, r.stderr[-2000:]
    results = {e["scenario"]: e for e in json.loads(r.stdout)}
    assert results["still-pad-landing"]["verdict"]["passed"]
    causes = {name: results[name]["metrics"]["cause"] for name in ("agent-crash", "agent-hang", "agent-never-arms")}
    assert causes == {"agent-crash": "agent_crashed", "agent-hang": "agent_hung", "agent-never-arms": "never_armed"}, causes
    for name in causes:
        assert not results[name]["verdict"]["passed"]
        # The cause is in the record itself.
        with open(results[name]["file"], "rb") as f:
            [end] = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/run/end"])]
        assert end["cause"] == causes[name]
    with open(results["agent-crash"]["file"], "rb") as f:
        lines = [json.loads(m.data)["message"] for _, _, m in make_reader(f).iter_messages(topics=["/agent/log"])]
    assert "agent: boom" in lines
    # Test cases are named by scenario and seed; the classname carries the scenario.
    cases = {c.get("classname").removeprefix("landing-rig."): c for c in ET.parse(junit).getroot().iter("testcase")}
    assert cases["agent-hang"].find("failure") is not None and "agent_hung" in cases["agent-hang"].find("failure").get("message")
    assert cases["still-pad-landing"].find("failure") is None


def test_filter_by_name_or_tag(tmp_path):
    r = rig_run(SCENARIOS, "--filter", "no-such-scenario", "--logs", tmp_path)
    assert r.returncode == 2 and "no scenario" in r.stderr


def test_sigterm_ends_the_run_cleanly_with_its_record_finished(tmp_path):
    logs = tmp_path / "logs"
    p = subprocess.Popen([str(RIG), "run", str(SCENARIOS / "paper/follow-0.50.toml"), "--logs", str(logs), "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (logs.exists() and any(f.stat().st_size > 1_000_000 for f in logs.glob("*.mcap"))):
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 1, err[-2000:]
    [evaluation] = json.loads(out)
    assert evaluation["metrics"]["cause"] == "interrupted" and evaluation["metrics"]["completed"]
    with open(evaluation["file"], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 0


def test_a_ground_station_can_watch(tmp_path):
    import socket

    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(30)
    port = gcs.getsockname()[1]
    p = subprocess.Popen([str(RIG), "run", str(SCENARIOS / "still-pad.toml"), "--logs", str(tmp_path), "--gcs", f"127.0.0.1:{port}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        from pymavlink.dialects.v20 import common

        parser = common.MAVLink(None)
        heartbeats = 0
        while heartbeats < 2:
            data, _ = gcs.recvfrom(65536)
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 and m.autopilot == 12:
                    heartbeats += 1
        assert heartbeats >= 2
    finally:
        p.wait(timeout=120)
        gcs.close()
