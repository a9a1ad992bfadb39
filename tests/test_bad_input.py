"""Bad input is refused before anything runs: the scenario and every file it names
(pad, camera, agent configuration, wind CSV) are checked first, and any error exits 2
naming the file and the field, with nothing written to the logs folder and no run of
the suite started. Also the limits: physical ranges, long names, signals stopping the
queue, and exit 1 (not 2) for failures at run time."""

import json
import signal
import socket
import subprocess
import time
import urllib.error
import urllib.request

import pytest

from conftest import RIG, ROOT, RigProcess, run_end

FIXTURES = ROOT / "fixtures"
SCENARIOS = FIXTURES / "scenarios"


def rig_run(*args, timeout=600):
    return subprocess.run([str(RIG), "run", *map(str, args)], capture_output=True, text=True, timeout=timeout)


def still_pad(**replace):
    """still-pad.toml with absolute paths to the fixtures, and `replace`'s edits."""
    text = (SCENARIOS / "still-pad.toml").read_text()
    text = text.replace('"../cameras/', f'"{FIXTURES}/cameras/').replace('"../pads/', f'"{FIXTURES}/pads/')
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    return text


CAMERA = f'model = "{FIXTURES}/cameras/logitech-640x480.toml"'
PAD = f'pad = "{FIXTURES}/pads/paper-pad.toml"'


def overlapping_pad(tmp_path):
    """The paper's pad with tag 1 moved onto tag 0."""
    text = (FIXTURES / "pads/paper-pad.toml").read_text()
    tag = "{ id = 1, size_m = 0.20, x_m = 0.275, y_m = 0.275 }"
    assert tag in text
    path = tmp_path / "overlapping-pad.toml"
    path.write_text(text.replace(tag, "{ id = 1, size_m = 0.20, x_m = 0.275, y_m = -0.1 }"))
    return path


def camera_with_fx_zero(tmp_path):
    path = tmp_path / "fx0.toml"
    lines = [("fx = 0.0" if line.split("=")[0].strip() == "fx" else line) for line in (FIXTURES / "cameras/logitech-640x480.toml").read_text().splitlines()]
    path.write_text("\n".join(lines) + "\n")
    return path


def bad_wind_csv(tmp_path):
    path = tmp_path / "wind.csv"
    path.write_text("t,north,east,down\n0,1,0,0\n1,2,fast,0\n")
    return path


def cases(tmp_path):
    """name -> (scenario text, what stderr names: the file, the field)."""
    folder = tmp_path / "a-folder"
    folder.mkdir()
    pad = overlapping_pad(tmp_path)
    camera = camera_with_fx_zero(tmp_path)
    csv = bad_wind_csv(tmp_path)
    agent = tmp_path / "agent.toml"
    agent.write_text("[pid]\nmax_speed_mps = -3\n")
    roi = tmp_path / "roi.toml"
    roi.write_text("[detector]\nroi = true\nroi_margin_px = -8\n")
    latin1 = tmp_path / "agent-latin1.toml"
    latin1.write_bytes("# caf\u00e9\n[pid]\n".encode("latin-1"))
    return {
        "missing-pad": (still_pad(**{PAD: f'pad = "{tmp_path}/no-such-pad.toml"'}), ["no-such-pad.toml", "camera.pad (line"]),
        "camera-is-a-folder": (still_pad(**{CAMERA: f'model = "{folder}"'}), [str(folder), "camera.model (line", "folder"]),
        "overlapping-tags": (still_pad(**{PAD: f'pad = "{pad}"'}), ["overlapping-pad.toml", "camera.pad (line", "overlaps"]),
        "camera-fx-0": (still_pad(**{CAMERA: f'model = "{camera}"'}), ["fx0.toml", "camera.model (line", "`fx`"]),
        "bad-wind-row": (still_pad(**{"[camera]": f'[wind]\ncsv = "{csv}"\n\n[camera]'}), ["wind.csv", "wind.csv (line", "line 3", "column 3"]),
        "bad-agent-config": (still_pad(**{"[criteria]": f'[agent]\nconfig = "{agent}"\n\n[criteria]'}), ["agent.toml", "agent.config (line", "pid.max_speed_mps"]),
        "bad-roi-margin": (still_pad(**{"[criteria]": f'[agent]\nconfig = "{roi}"\n\n[criteria]'}), ["roi.toml", "agent.config (line", "detector.roi_margin_px", "pixels from 0"]),
        "speed-1e9": (still_pad(**{"deck_height_m = 0.3": 'deck_height_m = 0.3\n\n[[platform.path]]\nkind = "straight"\nlength_m = 10\nspeed_mps = 1e9'}), ["platform.path[0].speed_mps", "0 to 50 m/s"]),
        "speed-nan": (still_pad(**{"deck_height_m = 0.3": 'deck_height_m = 0.3\n\n[[platform.path]]\nkind = "straight"\nlength_m = 10\nspeed_mps = nan'}), ["platform.path[0].speed_mps"]),
        "wind-inf": (still_pad(**{"[camera]": "[wind.steady]\nspeed_mps = inf\nfrom_deg = 0\n\n[camera]"}), ["wind.steady.speed_mps"]),
        # Not serde's "data did not match any variant of untagged enum": what was expected.
        "criterion-an-integer": (still_pad(**{"landed_on_pad = true": "landed_on_pad = 1"}), ["landed_on_pad = 1", "expected true or false", '"< 0.15"']),
        "lighting-unknown-preset": (still_pad(**{"[camera]": '[camera]\nlighting = "disco"'}), ["lighting", "unknown variant `disco`", "`sunny`, `overcast`, `dusk`"]),
        "px4-binary-missing": (still_pad(**{"seed = 3": f'seed = 3\nbackend = {{ kind = "px4-sitl", px4 = "{tmp_path}/no-px4" }}'}), ["backend.px4", "no-px4", "no such file"]),
        "lighting-a-number": (still_pad(**{"[camera]": "[camera]\nlighting = 3"}), ["lighting = 3", "a preset", "gain"]),
        # Not serde's "expected internally tagged enum Backend".
        "backend-a-string": (still_pad(**{"seed = 3": 'seed = 3\nbackend = "px4-sitl"'}), ['backend = "px4-sitl"', "a table with a kind", 'kind = "px4-sitl"']),
        # Not only "stream did not contain valid UTF-8": what was expected.
        "agent-config-not-utf8": (still_pad(**{"[criteria]": f'[agent]\nconfig = "{latin1}"\n\n[criteria]'}), ["agent-latin1.toml", "agent.config (line", "not UTF-8 text"]),
    }


@pytest.mark.parametrize("case", ["missing-pad", "camera-is-a-folder", "overlapping-tags", "camera-fx-0", "bad-wind-row", "bad-agent-config", "bad-roi-margin", "speed-1e9", "speed-nan", "wind-inf", "criterion-an-integer", "lighting-unknown-preset", "lighting-a-number", "px4-binary-missing", "backend-a-string", "agent-config-not-utf8"])
def test_a_bad_named_file_or_value_exits_2_naming_it_with_nothing_run(tmp_path, case):
    text, named = cases(tmp_path)[case]
    scenario = tmp_path / f"{case}.toml"
    scenario.write_text(text)
    logs = tmp_path / "logs"
    r = rig_run(scenario, "--logs", logs, timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"{case}.toml" in r.stderr, r.stderr
    for text in named:
        assert text in r.stderr, f"{text!r} not in {r.stderr!r}"
    assert not logs.exists(), f"something was written: {list(logs.rglob('*'))}"


def test_a_scenario_that_is_not_text_says_text_was_expected(tmp_path):
    scenario = tmp_path / "latin1.toml"
    scenario.write_bytes("name = \"caf\u00e9\"\n".encode("latin-1"))
    logs = tmp_path / "logs"
    r = rig_run(scenario, "--logs", logs, timeout=60)
    assert r.returncode == 2 and "latin1.toml: expected a UTF-8 text file" in r.stderr, r.stderr
    assert not logs.exists()


def test_a_bad_file_third_in_a_folder_stops_the_whole_suite_before_it_starts(tmp_path):
    suite = tmp_path / "suite"
    suite.mkdir()
    for i, name in enumerate(["a", "b", "c", "d"]):
        text = still_pad(**{'name = "still-pad-landing"': f'name = "suite-{name}"'})
        if i == 2:
            text = text.replace(PAD, f'pad = "{tmp_path}/missing.toml"')
        (suite / f"{name}.toml").write_text(text)
    logs = tmp_path / "logs"
    for jobs in ["1", "2"]:
        r = rig_run(suite, "--logs", logs, "--jobs", jobs, timeout=60)
        assert r.returncode == 2, r.stdout + r.stderr
        assert "c.toml" in r.stderr and "camera.pad" in r.stderr, r.stderr
        assert not logs.exists(), f"something ran: {list(logs.rglob('*'))}"


def test_logs_naming_a_file_exits_2_before_anything_runs(tmp_path):
    scenario = tmp_path / "s.toml"
    scenario.write_text(still_pad())
    logs = tmp_path / "logs.txt"
    logs.write_text("a file, not a folder\n")
    r = rig_run(scenario, "--logs", logs, timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "logs.txt" in r.stderr and "--logs" in r.stderr, r.stderr
    assert logs.read_text() == "a file, not a folder\n"
    r = rig_run(scenario, "--logs", logs / "under", timeout=60)
    assert r.returncode == 2 and "is a file" in r.stderr, r.stderr


def test_a_540_character_name_is_shortened_in_the_file_name(tmp_path):
    name = "long-" + "x" * 535
    scenario = tmp_path / "long.toml"
    scenario.write_text(still_pad(**{'name = "still-pad-landing"': f'name = "{name}"', "duration_s = 60": "duration_s = 3"}))
    logs = tmp_path / "logs"
    r = rig_run(scenario, "--logs", logs, "--json", timeout=300)
    # A 3 s flight does not land: a failed run, not a rig error.
    assert r.returncode == 1, r.stderr[-2000:]
    [evaluation] = json.loads(r.stdout)
    assert not any("rig error" in f for f in evaluation["verdict"]["failures"]), evaluation
    [record] = logs.glob("*.mcap")
    assert len(record.name.encode()) <= 255 and record.name.startswith("long-xxx"), record.name
    assert run_end(record)["cause"] == "duration_reached"
    assert evaluation["scenario"] == name


def test_sigterm_stops_the_queue(tmp_path):
    suite = tmp_path / "suite"
    suite.mkdir()
    base = (SCENARIOS / "paper/follow-0.50.toml").read_text()
    base = base.replace('"../../cameras/', f'"{FIXTURES}/cameras/').replace('"../../pads/', f'"{FIXTURES}/pads/').replace('"../../agents/', f'"{FIXTURES}/agents/')
    old_name = next(line for line in base.splitlines() if line.startswith("name = "))
    for i in range(4):
        (suite / f"{i}.toml").write_text(base.replace(old_name, f'name = "queued-{i}"'))
    logs = tmp_path / "logs"
    p = subprocess.Popen([str(RIG), "run", str(suite), "--logs", str(logs), "--jobs", "1", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (logs.exists() and any(f.stat().st_size > 500_000 for f in logs.glob("*.mcap"))):
        time.sleep(0.05)
    assert p.poll() is None, p.communicate()
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=60)
    # Documented: a suite stopped by a signal exits 1.
    assert p.returncode == 1, err[-2000:]
    records = sorted(logs.glob("*.mcap"))
    assert len(records) == 1 and records[0].name.startswith("queued-0"), records
    assert run_end(records[0])["cause"] == "interrupted"
    [evaluation] = json.loads(out)
    assert evaluation["scenario"] == "queued-0" and evaluation["metrics"]["cause"] == "interrupted"
    assert "3 of 4 runs not run" in err, err[-2000:]


def test_a_bad_sweep_cell_exits_2_and_leaves_no_folder(tmp_path):
    sweep = tmp_path / "sweep.toml"
    scenario = tmp_path / "base.toml"
    scenario.write_text(still_pad(**{"deck_height_m = 0.3": 'deck_height_m = 0.3\n\n[[platform.path]]\nkind = "straight"\nlength_m = 10\nspeed_mps = 1'}))
    sweep.write_text(f'name = "too-fast"\nbase = "{scenario}"\nseeds = 1\nmetrics = ["touchdown_error_m"]\n\n[[vary]]\npath = "platform.path[0].speed_mps"\nvalues = [1.0, 1e9]\n')
    out = tmp_path / "out"
    r = subprocess.run([str(RIG), "sweep", str(sweep), "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "speed_mps" in r.stderr, r.stderr
    assert not out.exists(), list(out.rglob("*"))


def test_a_live_start_of_a_bad_scenario_is_a_400_naming_the_file(tmp_path):
    scenarios = tmp_path / "scenarios"
    scenarios.mkdir()
    (scenarios / "bad.toml").write_text(still_pad(**{PAD: f'pad = "{tmp_path}/gone.toml"'}))
    logs = tmp_path / "logs"
    logs.mkdir()
    token = "test-token-0123456789"
    p = RigProcess(["serve", "--logs", str(logs), "--addr", "127.0.0.1:0", "--token", token, "--scenarios", str(scenarios)], tmp_path)
    try:
        base = p.wait_for_line("listening ", timeout=30).split()[1]
        request = urllib.request.Request(base + "/api/runs", method="POST", data=json.dumps({"scenario": "bad.toml"}).encode(), headers={"Content-Type": "application/json", "Authorization": f"Bearer {token}"})
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(request, timeout=60)
        body = refused.value.read().decode()
        assert refused.value.code == 400 and "gone.toml" in body and "camera.pad" in body, body
        assert list(logs.iterdir()) == []
    finally:
        p.stop()


def test_a_runtime_failure_exits_1_not_2(tmp_path):
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    try:
        port = taken.getsockname()[1]
        r = subprocess.run([str(RIG), "serve", "--logs", str(tmp_path), "--addr", f"127.0.0.1:{port}", "--token", "test-token-0123456789", "--scenarios", str(SCENARIOS)], capture_output=True, text=True, timeout=60)
    finally:
        taken.close()
    assert r.returncode == 1, r.stdout + r.stderr
    assert str(port) in r.stderr, r.stderr


def test_an_empty_folder_or_a_missing_file_is_named_once(tmp_path):
    empty = tmp_path / "no-scenarios-here"
    empty.mkdir()
    (empty / "notes.txt").write_text("not a scenario\n")
    logs = tmp_path / "logs"
    r = rig_run(empty, "--logs", logs, timeout=60)
    assert r.returncode == 2 and str(empty) in r.stderr and "*.toml" in r.stderr, r.stderr
    # The OS's reason once, not again after the library's message that ends with it.
    r = rig_run(tmp_path / "missing.toml", "--logs", logs, timeout=60)
    assert r.returncode == 2 and "missing.toml" in r.stderr, r.stderr
    assert r.stderr.count("No such file or directory") == 1, r.stderr
    assert not logs.exists()
    # The agent's own errors alike.
    agent = ROOT / "target" / "release" / "agent"
    r = subprocess.run([agent, "--pad", tmp_path / "no-pad.toml", "--mavlink", "udp://127.0.0.1:9", "--camera", "tcp://127.0.0.1:9"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no-pad.toml" in r.stderr, r.stderr
    assert r.stderr.count("No such file or directory") == 1, r.stderr


@pytest.mark.parametrize("camera,says", [
    ("bogus://somewhere", "unknown scheme bogus://"),
    ("v4l2://video0", "v4l2:///dev/videoN"),
    ("gst:", "GStreamer pipeline"),
    ("no-such-video.avi", "No such file or directory"),
])
def test_a_camera_the_agent_cannot_mean_exits_2_before_it_starts(tmp_path, camera, says):
    """A camera URI that names nothing the agent can open is bad input (exit 2, the flag
    and what was expected), not a camera lost in flight (exit 5)."""
    agent = ROOT / "target" / "release" / "agent"
    mavlink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mavlink.bind(("127.0.0.1", 0))
    try:
        r = subprocess.run(
            [agent, "--mavlink", f"udpout:127.0.0.1:{mavlink.getsockname()[1]}", "--camera", camera,
             "--pad", FIXTURES / "pads/paper-pad.toml", "--camera-model", FIXTURES / "cameras/logitech-640x480.toml"],
            capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert r.returncode == 2, r.stderr
        assert f"--camera {camera}" in r.stderr and says in r.stderr, r.stderr
        # Refused before its MAVLink link said anything.
        mavlink.setblocking(False)
        with pytest.raises(BlockingIOError):
            mavlink.recv(1024)
    finally:
        mavlink.close()


def flag_cases(tmp_path, scenario, good_record):
    """name -> (rig arguments, what stderr names, files that must be as they were)."""
    a_file = tmp_path / "a-file.txt"
    a_file.write_text("kept\n")
    earlier = tmp_path / "earlier.mcap"
    earlier.write_bytes(b"an earlier record")
    magic_only = tmp_path / "magic-only.mcap"
    magic_only.write_bytes(good_record.read_bytes()[:8])
    logs = tmp_path / "logs"
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(f'name = "s"\nbase = "{scenario}"\nseeds = 1\nmetrics = ["touchdown_error_m"]\n\n[[vary]]\npath = "duration_s"\nvalues = [30.0]\n')
    render = ["render", "--pad", FIXTURES / "pads/paper-pad.toml", "--camera", FIXTURES / "cameras/logitech-640x480.toml"]
    serve = ["serve", "--addr", "127.0.0.1:0", "--token", "test-token-0123456789", "--scenarios", str(SCENARIOS)]
    return {
        "run-agent-missing": (["run", scenario, "--logs", logs, "--agent", tmp_path / "no-agent"], ["--agent", "no-agent", "no such file"]),
        "run-agent-a-folder": (["run", scenario, "--logs", logs, "--agent", tmp_path], ["--agent", "a folder"]),
        "run-junit-a-folder": (["run", scenario, "--logs", logs, "--junit", tmp_path], ["--junit", "a folder"]),
        "run-junit-under-a-file": (["run", scenario, "--logs", logs, "--junit", a_file / "junit.xml"], ["--junit", "a-file.txt is a file"]),
        "eval-junit-a-folder": (["eval", good_record, "--junit", tmp_path], ["--junit", "a folder"]),
        "sweep-agent-missing": (["sweep", sweep, "--out", logs, "--agent", tmp_path / "no-agent"], ["--agent", "no such file"]),
        "serve-logs-a-file": ([*serve, "--logs", a_file], ["--logs", "a-file.txt", "not a file"]),
        "serve-agent-missing": ([*serve, "--logs", logs, "--agent", tmp_path / "no-agent"], ["--agent", "no such file"]),
        "review-out-a-file": (["review", good_record, "--out", a_file], ["--out", "a-file.txt", "a file"]),
        "review-not-a-run": (["review", magic_only, "--out", logs], ["magic-only.mcap", "no scenario.toml"]),
        "hil-px4-missing": (["hil", "--px4", tmp_path / "no-px4", "--out", logs / "hil.mcap"], ["--px4", "no-px4", "no such file"]),
        "hil-out-exists": (["hil", "--listen", "127.0.0.1:0", "--connect-timeout", "1", "--out", earlier], ["--out", "earlier.mcap", "not overwritten"]),
        "bench-seconds-0": (["bench", "--only", "builtin_vehicle", "--seconds", "0"], ["--seconds 0", "positive"]),
        "bench-seconds-nan": (["bench", "--only", "builtin_vehicle", "--seconds", "nan"], ["--seconds NaN", "positive"]),
        "bench-only-empty": (["bench", "--only", ""], ["--only", "empty"]),
        "bench-save-a-folder": (["bench", "--only", "builtin_vehicle", "--seconds", "1", "--save", tmp_path], ["--save", "a folder"]),
        "render-height-0": ([*render, "--height", "0", "--out", logs / "f.png"], ["--height 0", "0.01 to 200 m"]),
        "render-height-1e308": ([*render, "--height", "1e308", "--out", logs / "f.png"], ["--height 1e308:", "0.01 to 200 m"]),
        "render-blur-nan": ([*render, "--blur", "nan,0", "--out", logs / "f.png"], ["--blur NaN,0", "finite"]),
        "render-out-not-png": ([*render, "--out", logs / "f.jpg"], ["--out", "f.jpg", "PNG"]),
        "render-out-under-a-file": ([*render, "--out", a_file / "f.png"], ["--out", "a-file.txt is a file"]),
        "render-frames-dir-a-file": ([*render, "--duration", "1", "--frames-dir", a_file], ["--frames-dir", "a-file.txt", "a file"]),
        "render-duration-0": (["render", "--scenario", scenario, "--duration", "0", "--frames-dir", logs], ["--duration 0", "600 s"]),
    }


@pytest.fixture(scope="module")
def good_record(tmp_path_factory):
    logs = tmp_path_factory.mktemp("good")
    r = rig_run(SCENARIOS / "still-pad.toml", "--logs", logs)
    assert r.returncode == 0, r.stdout + r.stderr
    [path] = logs.glob("*.mcap")
    return path


FLAG_CASES = ["run-agent-missing", "run-agent-a-folder", "run-junit-a-folder", "run-junit-under-a-file", "eval-junit-a-folder", "sweep-agent-missing", "serve-logs-a-file", "serve-agent-missing", "review-out-a-file", "review-not-a-run", "hil-px4-missing", "hil-out-exists", "bench-seconds-0", "bench-seconds-nan", "bench-only-empty", "bench-save-a-folder", "render-height-0", "render-height-1e308", "render-blur-nan", "render-out-not-png", "render-out-under-a-file", "render-frames-dir-a-file", "render-duration-0"]


@pytest.mark.parametrize("case", FLAG_CASES)
def test_a_bad_flag_exits_2_naming_it_before_anything_is_written(tmp_path, good_record, case):
    scenario = tmp_path / "s.toml"
    scenario.write_text(still_pad())
    args, named = flag_cases(tmp_path, scenario, good_record)[case]
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    r = subprocess.run([str(RIG), *map(str, args)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, f"exit {r.returncode}\n{r.stdout}\n{r.stderr}"
    for text in named:
        assert text in r.stderr, f"{text!r} not in {r.stderr!r}"
    after = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    assert after == before, f"written or changed: {sorted(set(after) ^ set(before)) or [p for p in after if after[p] != before.get(p)]}"


def test_a_bad_sweep_cell_in_an_existing_folder_leaves_only_what_was_there(tmp_path):
    scenario = tmp_path / "base.toml"
    scenario.write_text(still_pad(**{"deck_height_m = 0.3": 'deck_height_m = 0.3\n\n[[platform.path]]\nkind = "straight"\nlength_m = 10\nspeed_mps = 1'}))
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(f'name = "too-fast"\nbase = "{scenario}"\nseeds = 1\nmetrics = ["touchdown_error_m"]\n\n[[vary]]\npath = "platform.path[0].speed_mps"\nvalues = [1e9]\n')
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("kept\n")
    r = subprocess.run([str(RIG), "sweep", str(sweep), "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "speed_mps" in r.stderr, r.stdout + r.stderr
    assert sorted(p.name for p in out.rglob("*")) == ["notes.txt"], list(out.rglob("*"))


def test_a_negative_seed_count_says_what_seeds_may_be(tmp_path):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(f'name = "s"\nbase = "{SCENARIOS / "still-pad.toml"}"\nseeds = -1\nmetrics = ["touchdown_error_m"]\n\n[[vary]]\npath = "duration_s"\nvalues = [30.0]\n')
    out = tmp_path / "out"
    r = subprocess.run([str(RIG), "sweep", str(sweep), "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "sweep.toml" in r.stderr and "seeds = -1" in r.stderr and "a count of seeds" in r.stderr and "untagged" not in r.stderr, r.stderr
    assert not out.exists()
