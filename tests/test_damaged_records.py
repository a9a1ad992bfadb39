"""Damaged and early-killed records end to end: a real run's record, damaged copies of
it (the issue's chunk header claiming petabytes, a zeroed 4 kB block, 50 random
flips), given to the real `rig eval`, `rig review` and `rig serve`; and `rig run`
killed with SIGKILL at several moments, its record read back with the independent
Python `mcap` reader."""

import json
import os
import random
import shutil
import signal
import struct
import subprocess
import time
import urllib.error
import urllib.request

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from conftest import RIG, ROOT, RigProcess

SCENARIOS = ROOT / "fixtures" / "scenarios"
CHUNK = 0x06


def records(data):
    """(opcode, offset, body length) of every top-level record, walked here."""
    out, at = [], 8
    while at + 9 <= len(data):
        op, length = data[at], struct.unpack_from("<Q", data, at + 1)[0]
        out.append((op, at, length))
        at += 9 + length
    return out


def huge_chunk(good):
    """The issue's case: one chunk header's uncompressed_size claims 25 PB."""
    data = bytearray(good)
    chunks = [r for r in records(good) if r[0] == CHUNK]
    _, at, _ = chunks[len(chunks) // 2]
    struct.pack_into("<Q", data, at + 9 + 16, 25332747903959337)
    return bytes(data), at


def zeroed(good):
    data = bytearray(good)
    middle = len(data) // 2
    data[middle : middle + 4096] = bytes(4096)
    return bytes(data)


def flipped(good, seed=5, flips=50):
    data, rng = bytearray(good), random.Random(seed)
    for _ in range(flips):
        data[rng.randrange(8, len(data) - 8)] ^= 1 << rng.randrange(8)
    return bytes(data)


@pytest.fixture(scope="module")
def good_record(tmp_path_factory):
    logs = tmp_path_factory.mktemp("good")
    r = subprocess.run([str(RIG), "run", str(SCENARIOS / "still-pad.toml"), "--logs", str(logs)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    [path] = logs.glob("*.mcap")
    return path


@pytest.fixture(scope="module")
def damaged(good_record, tmp_path_factory):
    folder = tmp_path_factory.mktemp("damaged")
    good = good_record.read_bytes()
    huge, huge_at = huge_chunk(good)
    files = {"huge": (folder / "huge-chunk.mcap", huge), "zeroed": (folder / "zeroed-4k.mcap", zeroed(good)), "flipped": (folder / "flipped-50.mcap", flipped(good))}
    for path, data in files.values():
        path.write_bytes(data)
    return {name: path for name, (path, _) in files.items()} | {"huge_at": huge_at}


def test_eval_judges_the_good_record_and_names_each_damaged_one_exit_2(good_record, damaged):
    bad = [damaged["huge"], damaged["zeroed"], damaged["flipped"]]
    r = subprocess.run([str(RIG), "eval", str(bad[0]), str(good_record), *map(str, bad[1:])], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, f"exit {r.returncode}\n{r.stdout}\n{r.stderr}"
    # The good one is still evaluated and printed.
    assert "still-pad-landing" in r.stdout and "PASS" in r.stdout, r.stdout
    assert "1 passed, 0 failed" in r.stdout, r.stdout
    for path in bad:
        [line] = [l for l in r.stderr.splitlines() if str(path) in l]
        assert "damaged at byte" in line, line
    assert f"damaged at byte {damaged['huge_at']}" in r.stderr and "uncompressed" in r.stderr, r.stderr
    assert "memory allocation" not in r.stderr
    # --json: the good one's evaluation, the bad ones on stderr.
    r = subprocess.run([str(RIG), "eval", str(good_record), str(damaged["huge"]), "--json"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    [evaluation] = json.loads(r.stdout)
    assert evaluation["verdict"]["passed"] and evaluation["metrics"]["completed"]


def test_eval_of_good_records_alone_keeps_its_exit_status(good_record):
    r = subprocess.run([str(RIG), "eval", str(good_record)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_review_of_a_damaged_record_is_a_clear_error_exit_2(damaged, tmp_path):
    for name in ["huge", "zeroed", "flipped"]:
        r = subprocess.run([str(RIG), "review", str(damaged[name]), "--out", str(tmp_path / name)], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, f"{name}: exit {r.returncode}\n{r.stderr}"
        assert str(damaged[name]) in r.stderr and "damaged at byte" in r.stderr, r.stderr


def get(url, timeout=60):
    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:
            return response.status, response.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def test_the_dashboard_lists_damaged_records_as_damaged_and_stays_up(good_record, damaged, tmp_path):
    logs = tmp_path / "logs"
    (logs / "bad").mkdir(parents=True)
    shutil.copy(good_record, logs / "good.mcap")
    for name in ["huge", "zeroed", "flipped"]:
        shutil.copy(damaged[name], logs / "bad" / damaged[name].name)
    # Twice: the second server starts on the index the first one saved.
    for _ in range(2):
        p = RigProcess(["serve", "--logs", str(logs), "--addr", "127.0.0.1:0", "--token", "t0123456789"], ROOT)
        try:
            base = p.wait_for_line("listening ", timeout=30).split()[1]
            status, body = get(base + "/api/runs")
            assert status == 200, body
            entries = {e["path"]: e for e in json.loads(body)}
            assert entries["good.mcap"]["verdict"] == "pass"
            for name in ["huge", "zeroed", "flipped"]:
                e = entries[f"bad/{damaged[name].name}"]
                assert e["verdict"] == "damaged", e
                assert "damaged at byte" in " ".join(e["failures"]), e
                # The metadata comes first: a damaged record still says what run it was.
                assert e["scenario"] == "still-pad-landing", e
            status, body = get(base + f"/runs/bad/{damaged['huge'].name}/")
            assert status == 422 and b"damaged at byte" in body, (status, body[:300])
            status, _ = get(base + "/api/runs")
            assert status == 200 and p.proc.poll() is None, p.report()
        finally:
            assert p.stop() in (0, -signal.SIGTERM), p.report()


def read_python(path):
    """Metadata, attachments and (topic, data) of the messages of a record, read with
    the independent reader up to where the file stops."""
    metadata, attachments, messages, topics = {}, {}, [], {}
    try:
        with open(path, "rb") as f:
            for record in StreamReader(f, skip_magic=False).records:
                kind = type(record).__name__
                if kind == "Metadata":
                    metadata[record.name] = dict(record.metadata)
                elif kind == "Attachment":
                    attachments[record.name] = bytes(record.data)
                elif kind == "Channel":
                    topics[record.id] = record.topic
                elif kind == "Message":
                    messages.append((topics.get(record.channel_id), bytes(record.data)))
    except Exception:  # the open chunk of a killed rig ends the stream
        pass
    return metadata, attachments, messages


def start_rig_run(logs):
    # Its own process group, so the test ends the rig and its agent by that group's id.
    return subprocess.Popen([str(RIG), "run", str(SCENARIOS / "default.toml"), "--logs", str(logs)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)


def kill_group(p):
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    p.wait(timeout=30)


def test_a_record_says_what_it_was_from_the_moment_it_appears(tmp_path):
    """What the file holds at any instant is what a SIGKILL at that instant leaves:
    read it from the first moment it exists, many times over, while the run goes on."""
    logs = tmp_path / "logs"
    scenario = (SCENARIOS / "default.toml").read_text()
    p = start_rig_run(logs)
    snapshots = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(snapshots) < 200:
            files = list(logs.glob("*.mcap")) if logs.exists() else []
            if files:
                snapshots.append(files[0].read_bytes())
    finally:
        kill_group(p)
    assert len(snapshots) == 200, "the record never appeared"
    for i, data in enumerate(snapshots):
        path = tmp_path / f"snapshot-{i}.mcap"
        path.write_bytes(data)
        metadata, attachments, _ = read_python(path)
        assert metadata.get("run", {}).get("scenario") == "default-landing", f"snapshot {i} ({len(data)} bytes): {metadata}"
        assert attachments.get("scenario.toml", b"").decode() == scenario, f"snapshot {i} ({len(data)} bytes)"
        assert {"pad.toml", "camera.toml"} <= set(attachments), f"snapshot {i}: {sorted(attachments)}"


@pytest.mark.parametrize("moment", ["as-the-file-appears", "as-its-first-chunk-closes", "after-0.3s", "after-0.5s"])
def test_a_rig_killed_at_any_early_moment_leaves_a_record_that_says_what_it_was(tmp_path, moment):
    logs = tmp_path / "logs"
    scenario = (SCENARIOS / "default.toml").read_text()
    p = start_rig_run(logs)
    try:
        deadline = time.monotonic() + 120
        if moment == "as-the-file-appears":
            while time.monotonic() < deadline and not list(logs.glob("*.mcap")):
                time.sleep(0.001)
        elif moment == "as-its-first-chunk-closes":
            while time.monotonic() < deadline and not any(read_python(f)[2] for f in logs.glob("*.mcap")):
                time.sleep(0.005)
        else:
            time.sleep(float(moment.removeprefix("after-").removesuffix("s")))
    finally:
        kill_group(p)
    files = list(logs.glob("*.mcap"))
    if not moment.startswith("after-"):
        assert files, "the record never appeared"
    # Whenever the kill came, a record that exists holds its scenario and metadata.
    for path in files:
        metadata, attachments, messages = read_python(path)
        if moment == "as-its-first-chunk-closes":
            # The first chunk: what came before the flight's first step.
            events = [json.loads(data)["message"] for topic, data in messages if topic == "/events"]
            assert any(e.startswith("starting the agent") for e in events), events
            assert "the agent connected to the frame stream" in events, events
            assert "/camera/calibration" in {topic for topic, _ in messages}
        assert metadata["run"]["scenario"] == "default-landing", metadata
        assert metadata["run"]["seed"] == "1"
        assert attachments["scenario.toml"].decode() == scenario
        assert {"pad.toml", "camera.toml"} <= set(attachments)
        # The rig's own reader judges it as cut short, naming the scenario.
        r = subprocess.run([str(RIG), "eval", str(path), "--json"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 1, r.stderr
        [evaluation] = json.loads(r.stdout)
        assert evaluation["scenario"] == "default-landing" and not evaluation["metrics"]["completed"]


PX4_BIN = os.environ.get("PX4_SITL_BIN")


def read_whole(path):
    """Every record and every message of a record, with the independent reader, which
    raises on anything short of a whole MCAP: (message count, footer count)."""
    with open(path, "rb") as f:
        footers = sum(type(r).__name__ == "Footer" for r in StreamReader(f, skip_magic=False).records)
    with open(path, "rb") as f:
        messages = sum(1 for _ in make_reader(f).iter_messages())
    return messages, footers


def highest_m(path):
    """The drone's greatest height above take-off in what a growing record holds so far."""
    ups = [-json.loads(data)["pose"]["position"]["z"] for topic, data in read_python(path)[2] if topic == "/truth/drone"]
    return max(ups, default=0.0)


def session_processes(session):
    """What is left of the rig's session (its agent, its PX4), zombies aside."""
    out = subprocess.run(["ps", "-o", "pid=,stat=,args=", "-s", str(session)], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if line.split()[1:2] != ["Z"] and line.strip()]


@pytest.mark.parametrize("backend,how", [("builtin", "SIGINT"), ("builtin", "SIGTERM"), ("builtin", "agent-SIGKILL"), pytest.param("px4-sitl", "SIGINT", marks=pytest.mark.skipif(not PX4_BIN, reason="PX4_SITL_BIN is not set: no PX4 SITL binary on this machine"))])
def test_a_run_interrupted_mid_flight_leaves_a_whole_record_and_no_process(tmp_path, backend, how):
    scenario = SCENARIOS / "default.toml" if backend == "builtin" else ROOT / "fixtures/px4/moving-pad-wind.toml"
    logs = tmp_path / "logs"
    p = subprocess.Popen([str(RIG), "run", str(scenario), "--logs", str(logs), "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        # Mid-flight: the drone 1 m up in the record so far (its chunks close every
        # simulated second), read with the independent reader as the file grows.
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and p.poll() is None and not any(highest_m(f) > 1.0 for f in logs.glob("*.mcap")):
            time.sleep(0.2)
        assert p.poll() is None, p.communicate()
        if how == "agent-SIGKILL":
            agents = subprocess.run(["pgrep", "-x", "-s", str(p.pid), "agent"], capture_output=True, text=True).stdout.split()
            assert len(agents) == 1, agents
            os.kill(int(agents[0]), signal.SIGKILL)
        else:
            p.send_signal(getattr(signal, how))
        out, err = p.communicate(timeout=180)
    finally:
        if p.poll() is None:
            kill_group(p)
    # Documented: a run stopped by a signal, or whose agent crashed, fails: exit 1.
    assert p.returncode == 1, err[-3000:]
    [record] = logs.glob("*.mcap")
    messages, footers = read_whole(record)
    assert messages > 100 and footers == 1, (messages, footers)
    [evaluation] = json.loads(out)
    assert evaluation["metrics"]["cause"] == ("agent_crashed" if how == "agent-SIGKILL" else "interrupted"), evaluation["metrics"]
    # Nothing of the run is left: the agent and PX4 ended with it (waited on, as the
    # last of them may still be on its way out).
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and session_processes(p.pid):
        time.sleep(0.1)
    assert session_processes(p.pid) == [], session_processes(p.pid)
