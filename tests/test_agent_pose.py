"""The agent's own detections and bundle PnP recover the camera pose from frames the
rig rendered at known poses."""

import json
import subprocess

import numpy as np
import pytest

from conftest import ROOT, RIG

AGENT = ROOT / "target" / "release" / "agent"
PAD = ROOT / "fixtures/pads/paper-pad.toml"
CAMERA = ROOT / "fixtures/cameras/logitech-640x480.toml"


def quat_to_matrix(w, x, y, z):
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


@pytest.mark.parametrize(
    "height,x,y,yaw,tolerance_m",
    [(2.0, 0.10, -0.05, 15.0, 0.02), (2.0, -0.2, 0.15, -40.0, 0.02), (0.5, 0.03, 0.02, 5.0, 0.01), (1.0, 0.0, 0.0, 90.0, 0.02)],
)
def test_agent_recovers_the_camera_pose(tmp_path, height, x, y, yaw, tolerance_m):
    frame = tmp_path / "frame.png"
    r = subprocess.run(
        [str(RIG), "render", "--pad", str(PAD), "--camera", str(CAMERA), "--height", str(height), "--x", str(x), "--y", str(y), "--yaw", str(yaw), "--out", str(frame)],
        capture_output=True, text=True, timeout=60,
    )
    assert r.returncode == 0, r.stderr
    r = subprocess.run([str(AGENT), "detect", "--pad", str(PAD), "--camera-model", str(CAMERA), str(frame)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout)[0]
    assert result["best"] is not None, "no bundle found"
    best = next(b for b in result["bundles"] if b["bundle"] == result["best"])
    error = np.linalg.norm(np.array(best["camera_in_pad"]) - [x, y, -height])
    assert error < tolerance_m, f"position off by {error * 100:.1f} cm: {best}"
    R = quat_to_matrix(*best["pad_from_camera_wxyz"])
    up = R @ np.array([0, -1, 0])
    heading = np.degrees(np.arctan2(up[1], up[0]))
    assert abs((heading - yaw + 180) % 360 - 180) < 1.0, heading
    assert np.degrees(np.arccos((R @ [0, 0, 1])[2])) < 1.0


def test_agent_detect_rejects_bad_input(tmp_path):
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png")
    r = subprocess.run([str(AGENT), "detect", "--pad", str(PAD), "--camera-model", str(CAMERA), str(junk)], capture_output=True, text=True)
    assert r.returncode == 2 and "junk.png" in r.stderr, r.stderr
