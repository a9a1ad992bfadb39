"""The agent's OpenCV camera lives in `agent-camera`, a helper process beside the agent
that streams frames to it on a pipe, so that the agent binary itself starts without
OpenCV's videoio and imgcodecs (and GStreamer, FFmpeg and the rest behind them). The
libraries are read from the dynamic loader (what `ldd` prints), the helper is the real
binary opening a real network stream on 127.0.0.1, and it is ended by its process id.
(The helper's frames reaching the agent: test_agent_flight.py's video file test.)"""

import os
import signal
import socket
import shutil
import subprocess

from conftest import ROOT

RELEASE = ROOT / "target" / "release"
AGENT = RELEASE / "agent"
HELPER = RELEASE / "agent-camera"
PAD = ROOT / "fixtures/pads/paper-pad.toml"
CAMERA = ROOT / "fixtures/cameras/logitech-640x480.toml"
# What OpenCV's videoio and imgcodecs load, and the media libraries behind them.
HEAVY = ("libopencv_videoio", "libopencv_imgcodecs", "libgstreamer", "libavcodec", "libavformat", "libgdal", "libtiff", "libwebp")


def loaded_libraries(binary):
    """Every shared library the dynamic loader maps for `binary`, as `ldd` lists them."""
    r = subprocess.run([str(binary)], env={**os.environ, "LD_TRACE_LOADED_OBJECTS": "1"}, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return [line.split()[0] for line in r.stdout.splitlines() if line.strip()]


def test_the_agent_starts_without_opencvs_videoio_and_imgcodecs():
    agent = loaded_libraries(AGENT)
    heavy = [lib for lib in agent if lib.startswith(HEAVY)]
    assert not heavy, f"the agent loads {heavy}"
    assert any(lib.startswith("libopencv_calib3d") for lib in agent), agent  # its pose solver stays
    assert len(agent) < 60, f"{len(agent)} libraries: {agent}"
    # The helper beside it has them: the check above would see them.
    helper = loaded_libraries(HELPER)
    assert any(lib.startswith("libopencv_videoio") for lib in helper), helper
    assert len(helper) > 2 * len(agent), (len(helper), len(agent))


def agent_with_a_network_camera(tmp_path):
    """The agent given an HTTP camera on 127.0.0.1 that accepts and never answers: its
    helper is then running, waiting on OpenCV's open. Returns the agent, the listener,
    the helper's connection and the helper's process id."""
    config = tmp_path / "agent.toml"
    # The camera's silence must not be what ends the agent here.
    config.write_text("[mission]\ncamera_timeout_s = 120\n")
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    listener.settimeout(120)
    port = listener.getsockname()[1]
    mavlink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mavlink.bind(("127.0.0.1", 0))
    p = subprocess.Popen(
        [str(AGENT), "--mavlink", f"udpout:127.0.0.1:{mavlink.getsockname()[1]}", "--camera", f"http://127.0.0.1:{port}/camera.mjpg",
         "--pad", str(PAD), "--camera-model", str(CAMERA), "--config", str(config)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        connection, _ = listener.accept()  # the helper's OpenCV connects
    except OSError:
        p.kill()
        raise AssertionError(f"the camera helper never connected: {p.communicate(timeout=30)[1][-2000:]}")
    helpers = open(f"/proc/{p.pid}/task/{p.pid}/children").read().split()
    assert len(helpers) == 1, helpers
    helper = int(helpers[0])
    assert os.readlink(f"/proc/{helper}/exe") == str(HELPER.resolve())
    return p, (listener, connection, mavlink), helper


def stream_mjpeg(connection, count):
    """Answers the helper's HTTP request with `count` JPEGs of the fixture frames as a
    multipart MJPEG stream (what an IP camera serves), then says nothing more."""
    import cv2

    jpegs = [cv2.imencode(".jpg", cv2.imread(str(ROOT / f"fixtures/frames/paper-pad-{h}.png"), cv2.IMREAD_GRAYSCALE))[1].tobytes() for h in ("4m", "2m", "1m", "0.5m")]
    request = b""
    while b"\r\n\r\n" not in request:
        chunk = connection.recv(4096)
        assert chunk, f"the helper closed before its request ended: {request!r}"
        request += chunk
    assert request.startswith(b"GET /camera.mjpg"), request
    connection.sendall(b"HTTP/1.0 200 OK\r\nContent-Type: multipart/x-mixed-replace;boundary=frame\r\n\r\n")
    for i in range(count):
        jpeg = jpegs[i % len(jpegs)]
        connection.sendall(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(jpeg) + jpeg + b"\r\n")


def frames_searched(log):
    """The frames the agent searched, from its last summary line."""
    import re

    [line] = [l for l in log.splitlines() if "frames searched in the window" in l]
    return sum(int(n) for n in re.findall(r"(\d+)(?:,|$)", line.split("last tags", 1)[1]))


def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is gone too: nobody waited for it yet.
    return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"


def test_the_camera_helpers_exit_is_the_camera_gone(tmp_path):
    p, sockets, helper = agent_with_a_network_camera(tmp_path)
    try:
        # 600 frames (43 MB): more than the kernel's socket buffers and FFmpeg's probe
        # hold, so once they are all sent the helper has passed frames to the agent.
        stream_mjpeg(sockets[1], 600)
        os.kill(helper, signal.SIGKILL)
        out, err = p.communicate(timeout=60)
        assert p.returncode == 5, err[-2000:]
        # Killed between two frames ("its output closed") or inside one ("stream ended
        # inside a message"): the camera is gone either way.
        assert "camera broken: the camera helper agent-camera ended (signal: 9 (SIGKILL)) without ending its stream: " in err, err[-2000:]
        assert frames_searched(err) > 0, err[-2000:]
        assert "panicked" not in err
    finally:
        p.kill()
        for s in sockets:
            s.close()


def test_a_camera_the_helper_cannot_open_is_the_camera_gone(tmp_path):
    p, (listener, connection, mavlink), helper = agent_with_a_network_camera(tmp_path)
    try:
        # The camera's server goes away before it answered: OpenCV's open fails.
        connection.close()
        listener.close()
        out, err = p.communicate(timeout=120)
        assert p.returncode == 5, err[-2000:]
        assert "camera broken" in err and "OpenCV could not open this camera" in err, err[-2000:]
        assert not alive(helper)
    finally:
        p.kill()
        mavlink.close()


def test_a_stopped_agent_ends_its_camera_helper_first(tmp_path):
    p, sockets, helper = agent_with_a_network_camera(tmp_path)
    try:
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=60)
        assert p.returncode == 1, err[-2000:]
        # Killed and waited for by the agent before it exited, not left behind.
        assert not alive(helper), f"the helper {helper} outlived the agent"
    finally:
        p.kill()
        if alive(helper):
            os.kill(helper, signal.SIGKILL)
        for s in sockets:
            s.close()


def test_without_its_camera_helper_the_agent_says_where_it_looked(tmp_path):
    # The agent alone in a folder: an installation without the helper beside it.
    alone = tmp_path / "bin"
    alone.mkdir()
    shutil.copy2(AGENT, alone / "agent")
    video = tmp_path / "flight.avi"
    video.write_bytes(b"never opened")
    mavlink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mavlink.bind(("127.0.0.1", 0))
    try:
        r = subprocess.run([str(alone / "agent"), "--mavlink", f"udpout:127.0.0.1:{mavlink.getsockname()[1]}", "--camera", str(video), "--pad", str(PAD), "--camera-model", str(CAMERA)],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 1, r.stderr
        assert f"the camera helper {alone / 'agent-camera'}" in r.stderr and "No such file" in r.stderr, r.stderr
    finally:
        mavlink.close()
