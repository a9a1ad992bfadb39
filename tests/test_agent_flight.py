"""The agent process flies the built-in vehicle in lockstep with rendered frames
(`rig fly`, the scenario runner's engine): it lands on a still pad and on a moving
one, the same seed gives the same flight, and bad input ends it safely with a clear
log line and a non-zero exit status."""

import json
import os
import subprocess
import threading
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

import framestream  # noqa: E402
from conftest import RIG, ROOT  # noqa: E402

AGENT = ROOT / "target" / "release" / "agent"
PAD = ROOT / "fixtures/pads/paper-pad.toml"
CAMERA = ROOT / "fixtures/cameras/logitech-640x480.toml"


def run(tmp_path, scenario, *extra):
    logs = tmp_path / "logs"
    r = subprocess.run(
        [str(RIG), "run", str(ROOT / "fixtures/scenarios" / scenario), "--logs", str(logs), "--json", *extra],
        capture_output=True, text=True, timeout=600,
    )
    assert r.stdout.strip(), f"rig run printed nothing\n{r.stderr[-3000:]}"
    evaluation = json.loads(r.stdout)[0]
    return r, evaluation, evaluation["metrics"], agent_log(evaluation["file"])


def agent_log(mcap_file):
    from mcap.reader import make_reader

    with open(mcap_file, "rb") as f:
        return "\n".join(json.loads(m.data)["message"] for _, _, m in make_reader(f).iter_messages(topics=["/agent/log"]))


def test_lands_on_a_still_pad_within_10_cm(tmp_path):
    r, evaluation, m, log = run(tmp_path, "still-pad.toml")
    assert r.returncode == 0 and evaluation["verdict"]["passed"], (evaluation, log[-3000:])
    assert m["cause"] == "agent_finished" and m["agent_exit_code"] == 0
    assert m["landed_on_pad"] and m["touchdown_error_m"] < 0.10
    assert not m["crashed"]
    # The paper's flowchart, in order.
    stages = [line.split("agent: ")[1] for line in log.splitlines() if " -> " in line and "agent: " in line]
    order = ["CLIMB -> ", "-> APPROACH", "APPROACH -> DESCEND", "-> TOUCHDOWN", "TOUCHDOWN -> LANDED"]
    positions = [next(i for i, s in enumerate(stages) if o in s) for o in order]
    assert positions == sorted(positions), stages


def test_lands_on_a_pad_moving_at_half_a_metre_per_second(tmp_path):
    r, evaluation, m, log = run(tmp_path, "default.toml")
    assert evaluation["verdict"]["passed"], (evaluation, log[-3000:])
    assert m["landed_on_pad"] and m["touchdown_error_m"] < 0.15


def test_same_seed_same_flight(tmp_path):
    a = run(tmp_path / "a", "still-pad.toml")[2]
    b = run(tmp_path / "b", "still-pad.toml")[2]
    assert a == b


def agent(tmp_path, mavlink, camera, **mission):
    config = tmp_path / "agent.toml"
    config.write_text("[mission]\n" + "".join(f"{k} = {v}\n" for k, v in mission.items()))
    return subprocess.Popen(
        [str(AGENT), "--mavlink", mavlink, "--camera", camera, "--pad", str(PAD), "--camera-model", str(CAMERA), "--config", str(config)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


class FakeVehicle:
    """A pymavlink vehicle that says it is there (heartbeat, attitude, position) until
    told to vanish."""

    def __init__(self):
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=1)
        self.port = self.conn.port.getsockname()[1]
        self.alive = True
        self.received = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.loop, daemon=True)
        self.thread.start()

    def loop(self):
        t0 = time.monotonic()
        while not self.stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.02)  # learns the agent's address
            if m is not None:
                self.received.append(m)
            if self.alive:
                ms = int((time.monotonic() - t0) * 1000)
                try:
                    self.conn.mav.heartbeat_send(2, 12, 0, 0, 3)
                    self.conn.mav.attitude_send(ms, 0, 0, 0, 0, 0, 0)
                    self.conn.mav.local_position_ned_send(ms, 0, 0, 0, 0, 0, 0)
                except OSError:
                    pass

    def close(self):
        self.stop.set()
        self.thread.join(timeout=2)


def feed(server, frames, period=1 / 30):
    t = 0
    for i, data in enumerate(frames):
        server.send(data(i, t))
        server.answer()
        t += int(period * 1e6)
        time.sleep(0.005)


def blank(i, t, width=640, height=480):
    return framestream.frame(i, t, width, height, bytes([128]) * (width * height))


def test_wrong_size_frames_end_safely(tmp_path):
    server = framestream.Server()
    p = agent(tmp_path, "udpout:127.0.0.1:9", server.uri)
    try:
        server.accept()
        try:
            feed(server, [lambda i, t: blank(i, t, 320, 240)] * 40)
        except (BrokenPipeError, ConnectionResetError, OSError):
            pass
        out, err = p.communicate(timeout=20)
        assert p.returncode == 5, err[-2000:]
        assert "320x240 pixels, but the camera model is 640x480" in err
        assert "panicked" not in err
    finally:
        p.kill()
        server.close()


def test_corrupt_stream_ends_safely(tmp_path):
    server = framestream.Server()
    p = agent(tmp_path, "udpout:127.0.0.1:9", server.uri)
    try:
        server.accept()
        feed(server, [blank] * 3)
        server.send(framestream.envelope(1, b"\x00" * 40, version=9))
        out, err = p.communicate(timeout=20)
        assert p.returncode == 5, err[-2000:]
        assert "protocol version 9" in err and "camera broken" in err, err[-2000:]
        assert "panicked" not in err
    finally:
        p.kill()
        server.close()


def test_a_camera_that_stops_ends_safely(tmp_path):
    server = framestream.Server()
    p = agent(tmp_path, "udpout:127.0.0.1:9", server.uri, camera_timeout_s=1.0)
    try:
        server.accept()
        feed(server, [blank] * 5)
        started = time.monotonic()
        out, err = p.communicate(timeout=20)
        assert p.returncode == 5, err[-2000:]
        assert "the camera is gone" in err
        assert time.monotonic() - started < 10
    finally:
        p.kill()
        server.close()


def test_the_vehicle_vanishing_ends_safely(tmp_path):
    vehicle = FakeVehicle()
    server = framestream.Server()
    p = agent(tmp_path, f"udpout:127.0.0.1:{vehicle.port}", server.uri, vehicle_timeout_s=1.0, prestream_s=30.0)
    try:
        server.accept()
        feed(server, [blank] * 60)  # 2 s of frames with the vehicle there
        vehicle.alive = False
        try:
            feed(server, [lambda i, t: blank(i + 60, t + 2_000_000)] * 90)
        except (BrokenPipeError, ConnectionResetError, OSError):
            pass
        out, err = p.communicate(timeout=20)
        assert p.returncode == 4, err[-2000:]
        assert "VehicleLost" in err, err[-2000:]
        assert "WAIT_VEHICLE -> PRESTREAM" in err
    finally:
        p.kill()
        vehicle.close()
        server.close()


def test_bad_agent_config_names_the_field(tmp_path):
    config = tmp_path / "agent.toml"
    config.write_text("[pid]\nkp = -1\n")
    r = subprocess.run([str(AGENT), "--mavlink", "udpout:127.0.0.1:9", "--camera", "tcp://127.0.0.1:9", "--pad", str(PAD), "--camera-model", str(CAMERA), "--config", str(config)], capture_output=True, text=True)
    assert r.returncode == 2 and "agent.toml" in r.stderr and "pid.kp" in r.stderr, r.stderr
    config.write_text("[mission]\nsearch_height = 4\n")
    r = subprocess.run([str(AGENT), "--mavlink", "udpout:127.0.0.1:9", "--camera", "tcp://127.0.0.1:9", "--pad", str(PAD), "--camera-model", str(CAMERA), "--config", str(config)], capture_output=True, text=True)
    assert r.returncode == 2 and "search_height" in r.stderr and "line" in r.stderr, r.stderr


def test_a_video_file_camera_and_the_agents_outputs(tmp_path):
    """The same binary reads an OpenCV camera (here a video file) instead of the rig's
    stream, and says what it thinks in standard MAVLink: LANDING_TARGET for each
    detection, NAMED_VALUE_FLOAT and STATUSTEXT for its state."""
    import cv2
    import numpy as np
    from PIL import Image

    frames = tmp_path / "frames"
    r = subprocess.run(
        [str(RIG), "render", "--pad", str(PAD), "--camera", str(CAMERA), "--world", str(ROOT / "fixtures/worlds/rover-passes-under.toml"),
         "--height", "3", "--duration", "12", "--frames-dir", str(frames)],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr
    video = tmp_path / "flight.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30, (640, 480), isColor=False)
    index = [json.loads(line) for line in (frames / "frames.jsonl").read_text().splitlines()]
    for entry in index:
        writer.write(np.array(Image.open(frames / entry["file"])))
    writer.release()
    assert video.stat().st_size > 0

    vehicle = FakeVehicle()
    seen = {"LANDING_TARGET": [], "NAMED_VALUE_FLOAT": [], "STATUSTEXT": [], "HEARTBEAT": []}

    p = agent(tmp_path, f"udpout:127.0.0.1:{vehicle.port}", str(video), prestream_s=60.0)
    try:
        deadline = time.monotonic() + 60
        while p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        out, err = p.communicate(timeout=10)
    finally:
        p.kill()
        vehicle.stop.set()
        vehicle.thread.join(timeout=2)
    for m in vehicle.received:
        if m.get_type() in seen and m.get_srcComponent() == 191:
            seen[m.get_type()].append(m)
    # The video ends before any landing: exit 6, with the reason in the log.
    assert p.returncode == 6, err[-2000:]
    assert "the frame stream ended" in err
    assert seen["HEARTBEAT"], "no heartbeat from the agent"
    targets = [m for m in seen["LANDING_TARGET"] if m.position_valid == 1]
    assert targets, f"no LANDING_TARGET; values: {[(m.name, m.value) for m in seen['NAMED_VALUE_FLOAT'][:20]]}"
    assert all(m.frame == mavutil.mavlink.MAV_FRAME_LOCAL_NED for m in targets)
    detected = [m.value for m in seen["NAMED_VALUE_FLOAT"] if m.name == "detected"]
    assert 1.0 in detected and 0.0 in detected
    assert any("PRESTREAM" in m.text for m in seen["STATUSTEXT"])
