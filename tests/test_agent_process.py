"""The agent as a process the rig starts: its pipes read as bytes (invalid UTF-8
replaced, the pipes drained to their end), its process group ended with it, a
frame-stream protocol error reported as such; and the agent binary's own output
(no colour into pipes, its exit statuses in `agent --help`). Real rig, real agent
or scripted agents, records read back with the independent `mcap` reader."""

import json
import os
import subprocess
import sys

from conftest import RIG, ROOT, records, run_end

AGENT = ROOT / "target" / "release" / "agent"
SCENARIOS = ROOT / "fixtures/scenarios"


def scenario(tmp_path, name, agent_command, duration_s=60):
    """The still-pad scenario with the agent command given, as a file in tmp_path."""
    text = (SCENARIOS / "still-pad.toml").read_text()
    text = text.replace("../cameras", str(ROOT / "fixtures/cameras")).replace("../pads", str(ROOT / "fixtures/pads"))
    text = text.replace('name = "still-pad-landing"', f'name = "{name}"').replace("duration_s = 60", f"duration_s = {duration_s}")
    text = text.replace("[criteria]", f"[agent]\ncommand = {json.dumps([str(a) for a in agent_command])}\n\n[criteria]")
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def rig_run(*args, timeout=600):
    return subprocess.run([str(RIG), "run", *map(str, args)], capture_output=True, text=True, timeout=timeout)


def test_agent_output_that_is_not_utf8_is_recorded_and_the_run_goes_on(tmp_path):
    # The real agent behind a shell that first writes invalid UTF-8 on both pipes.
    wrapper = "printf 'out \\377\\376 bytes\\n'; printf 'err \\377 byte\\n' >&2; exec \"$0\" \"$@\""
    path = scenario(tmp_path, "bad-bytes", ["sh", "-c", wrapper, AGENT])
    r = rig_run(path, "--logs", tmp_path / "logs", "--json")
    [evaluation] = json.loads(r.stdout)
    end = run_end(evaluation["file"])
    assert end["cause"] == "agent_finished" and end["agent_exit_code"] == 0, (end, r.stderr[-2000:])
    assert evaluation["verdict"]["passed"], evaluation["verdict"]
    lines = [m["message"] for m in records(evaluation["file"], "/agent/log")]
    assert "out \ufffd\ufffd bytes" in lines and "err \ufffd byte" in lines, lines[:5]
    # The agent's own lines after the bad bytes are there too: the pipes stayed open.
    assert any("landed" in line for line in lines), lines[-10:]


HANG_WITH_HELPER = """
import socket, subprocess, sys, time
helper = subprocess.Popen(["sleep", "300"])
print(f"helper {helper.pid}", flush=True)
uri = sys.argv[sys.argv.index("--camera") + 1]
host, port = uri[len("tcp://"):].rsplit(":", 1)
s = socket.create_connection((host, int(port)))
time.sleep(300)
"""


def alive(pid):
    """A process that exists and is not a zombie (a reparented child may stay one)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_a_hung_agents_helpers_are_ended_with_it(tmp_path):
    script = tmp_path / "hang.py"
    script.write_text(HANG_WITH_HELPER)
    path = scenario(tmp_path, "hung-with-helper", [sys.executable, script], duration_s=30)
    r = rig_run(path, "--logs", tmp_path / "logs", "--json")
    [evaluation] = json.loads(r.stdout)
    assert run_end(evaluation["file"])["cause"] == "agent_hung", r.stderr[-2000:]
    [helper] = [int(m["message"].split()[1]) for m in records(evaluation["file"], "/agent/log") if m["message"].startswith("helper ")]
    try:
        assert not alive(helper), f"the agent's helper {helper} outlived the run"
    finally:
        if alive(helper):
            os.kill(helper, 9)


BAD_MAGIC = """
import socket, sys, time
uri = sys.argv[sys.argv.index("--camera") + 1]
host, port = uri[len("tcp://"):].rsplit(":", 1)
s = socket.create_connection((host, int(port)))
s.recv(1)  # the first frame is on its way: answer it with garbage
s.sendall(b"JUNK" + bytes(8))
time.sleep(300)
"""


def test_a_frame_stream_protocol_error_is_the_runs_cause(tmp_path):
    script = tmp_path / "bad-magic.py"
    script.write_text(BAD_MAGIC)
    path = scenario(tmp_path, "bad-magic", [sys.executable, script], duration_s=30)
    r = rig_run(path, "--logs", tmp_path / "logs", "--json")
    assert r.returncode == 1, r.stderr[-2000:]
    [evaluation] = json.loads(r.stdout)
    end = run_end(evaluation["file"])
    assert end["cause"] == "frame_stream_error" and "magic" in end["detail"], end
    assert evaluation["metrics"]["cause"] == "frame_stream_error"
    assert any("frame_stream_error" in f for f in evaluation["verdict"]["failures"]), evaluation["verdict"]


def test_the_agent_writes_no_colour_into_pipes_and_documents_its_exit_statuses(tmp_path):
    import framestream

    env = {k: v for k, v in os.environ.items() if k != "NO_COLOR"}
    # A frame stream that ends at once: the agent logs its start and the end (stderr a pipe).
    server = framestream.Server()
    try:
        agent = subprocess.Popen(
            [str(AGENT), "--mavlink", "udpout:127.0.0.1:9", "--camera", server.uri, "--pad", ROOT / "fixtures/pads/paper-pad.toml", "--camera-model", ROOT / "fixtures/cameras/logitech-640x480.toml"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
        )
        server.accept()
        server.send(framestream.end())
        _, stderr = agent.communicate(timeout=120)
    finally:
        server.close()
    assert agent.returncode == 6 and b"frame stream ended" in stderr, stderr[-2000:]
    assert b"\x1b[" not in stderr, stderr[:500]
    help_text = subprocess.run([str(AGENT), "--help"], capture_output=True, text=True, timeout=60).stdout
    for status, words in [("3", "pad"), ("4", "vehicle"), ("5", "camera"), ("6", "stream ended")]:
        assert any(line.strip().startswith(status + " ") and words in line for line in help_text.splitlines()), help_text


def test_a_bad_region_of_interest_margin_exits_2_naming_the_file_and_field(tmp_path):
    config = tmp_path / "roi.toml"
    config.write_text("[detector]\nroi = true\nroi_margin = -0.5\n")
    r = subprocess.run(
        [str(AGENT), "--mavlink", "udpout:127.0.0.1:9", "--camera", "tcp://127.0.0.1:9", "--pad", ROOT / "fixtures/pads/paper-pad.toml",
         "--camera-model", ROOT / "fixtures/cameras/logitech-640x480.toml", "--config", config],
        capture_output=True, text=True, timeout=60,
    )
    assert r.returncode == 2, r.stderr[-2000:]
    assert str(config) in r.stderr and "`detector.roi_margin`" in r.stderr and "0 to 10" in r.stderr, r.stderr
