"""`rig render` draws what the layout promises where `--json` says it is: an AprilTag
detector the project does not use (pupil-apriltags) finds the promised tags from 5 m
down to 0.3 m with corners within 1 px, and OpenCV's PnP on the true corners recovers
the camera pose."""

import json
import subprocess
import tomllib

import cv2
import numpy as np
import pytest
from PIL import Image
from pupil_apriltags import Detector

from conftest import RIG, ROOT

PAD = ROOT / "fixtures/pads/paper-pad.toml"
CAMERA = ROOT / "fixtures/cameras/logitech-640x480.toml"
HEIGHTS = [5.0, 4.0, 3.0, 2.0, 1.5, 1.0, 0.7, 0.5, 0.4, 0.3]


def render(tmp_path, height, *extra, name="frame.png"):
    out = tmp_path / name
    r = subprocess.run(
        [str(RIG), "render", "--pad", str(PAD), "--camera", str(CAMERA), "--height", str(height), "--out", str(out), "--json", *extra],
        capture_output=True, text=True, timeout=60,
    )
    assert r.returncode == 0, r.stderr
    truth = json.loads(r.stdout)
    image = np.array(Image.open(out))
    return image, truth


def promised_ids(height):
    layout = tomllib.loads(PAD.read_text())
    return {t["id"] for b in layout["bundles"] if b["visible_to_m"] <= height <= b["visible_from_m"] for t in b["tags"]}


def detect(image):
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return Detector(families="tag36h11", quad_decimate=1.0, refine_edges=True).detect(grey)


@pytest.mark.parametrize("height", HEIGHTS)
def test_independent_detector_finds_the_promised_tags_at_their_corners(tmp_path, height):
    image, truth = render(tmp_path, height)
    assert image.shape == (480, 640)
    truth_by_id = {t["id"]: t for t in truth["tags"]}
    found = {d.tag_id: d for d in detect(image)}
    promised = promised_ids(height)
    assert promised, f"the layout promises nothing at {height} m"
    missing = promised - set(found)
    assert not missing, f"at {height} m the layout promises {sorted(promised)}; missing {sorted(missing)}"
    for tag_id in promised:
        t = truth_by_id[tag_id]
        assert t["in_view"], f"tag {tag_id} promised at {height} m but not wholly in view"
        # pupil-apriltags puts pixel centres at +0.5; the rig reports OpenCV's convention.
        got = found[tag_id].corners - 0.5
        want = np.array(t["corners"])
        err = np.linalg.norm(got - want, axis=1).max()
        assert err < 1.0, f"tag {tag_id} at {height} m: corners off by {err:.2f} px\n{got}\n{want}"


def test_overcast_noisy_bgr_frames_still_show_the_tags(tmp_path):
    image, truth = render(tmp_path, 2.0, "--format", "bgr8", "--lighting", "overcast", "--noise", "2", "--seed", "3")
    assert image.shape == (480, 640, 3)
    found = {d.tag_id for d in detect(image)}
    assert promised_ids(2.0) <= found


def test_frames_are_deterministic_for_a_seed(tmp_path):
    a, _ = render(tmp_path, 1.0, "--noise", "4", "--seed", "9", name="a.png")
    b, _ = render(tmp_path, 1.0, "--noise", "4", "--seed", "9", name="b.png")
    c, _ = render(tmp_path, 1.0, "--noise", "4", "--seed", "10", name="c.png")
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_pnp_on_the_true_corners_recovers_the_camera_pose(tmp_path):
    x, y, yaw, height = 0.12, -0.07, 25.0, 2.0
    image, truth = render(tmp_path, height, "--x", str(x), "--y", str(y), "--yaw", str(yaw))
    layout = tomllib.loads(PAD.read_text())
    object_points, image_points = [], []
    for tag in truth["tags"]:
        if not tag["in_view"]:
            continue
        placement = next(t for b in layout["bundles"] for t in b["tags"] if t["id"] == tag["id"])
        h = placement["size_m"] / 2
        c, s = np.cos(np.radians(placement.get("yaw_deg", 0.0))), np.sin(np.radians(placement.get("yaw_deg", 0.0)))
        # Tag image (u right, v down) to pad: (x, y) = R(yaw) (-v, u); AprilTag corner order.
        for u, v in [(-h, h), (h, h), (h, -h), (-h, -h)]:
            px, py = -v, u
            object_points.append([placement["x_m"] + c * px - s * py, placement["y_m"] + s * px + c * py, 0.0])
        image_points.extend(tag["corners"])
    K = np.array(truth["camera_matrix"])
    dist = np.array(truth["distortion"])
    ok, rvec, tvec = cv2.solvePnP(np.array(object_points), np.array(image_points), K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    assert ok
    R, _ = cv2.Rodrigues(rvec)
    camera_in_pad = (-R.T @ tvec).ravel()
    assert np.linalg.norm(camera_in_pad - [x, y, -height]) < 0.02, camera_in_pad
    # The camera's image-up (-y) is its heading in the pad frame.
    up = R.T @ np.array([0, -1, 0])
    heading = np.degrees(np.arctan2(up[1], up[0]))
    assert abs(heading - yaw) < 1.0, heading
    tilt = np.degrees(np.arccos((R.T @ np.array([0, 0, 1]))[2]))
    assert tilt < 1.0


def test_bad_pad_and_camera_files_name_file_field_and_reason(tmp_path):
    bad_pad = tmp_path / "pad.toml"
    text = PAD.read_text().replace("{ id = 1, size_m = 0.20", "{ id = 0, size_m = 0.20")
    bad_pad.write_text(text)
    r = subprocess.run([str(RIG), "render", "--pad", str(bad_pad), "--camera", str(CAMERA), "--out", str(tmp_path / "x.png")], capture_output=True, text=True)
    assert r.returncode == 2
    assert "pad.toml" in r.stderr and "bundles[0].tags[1].id" in r.stderr and "also at" in r.stderr, r.stderr
    bad_pad.write_text(PAD.read_text().replace("x_m = 0.275, y_m = 0.0", "x_m = 0.1, y_m = 0.0"))
    r = subprocess.run([str(RIG), "render", "--pad", str(bad_pad), "--camera", str(CAMERA), "--out", str(tmp_path / "x.png")], capture_output=True, text=True)
    assert r.returncode == 2 and "overlaps" in r.stderr, r.stderr
    bad_cam = tmp_path / "cam.toml"
    bad_cam.write_text(CAMERA.read_text().replace("fx = 600.0", "fx = -600.0"))
    r = subprocess.run([str(RIG), "render", "--pad", str(PAD), "--camera", str(bad_cam), "--out", str(tmp_path / "x.png")], capture_output=True, text=True)
    assert r.returncode == 2 and "cam.toml" in r.stderr and "`fx`" in r.stderr, r.stderr
    bad_cam.write_text(CAMERA.read_text().replace("fps = 30.0", "fps = \"fast\""))
    r = subprocess.run([str(RIG), "render", "--pad", str(PAD), "--camera", str(bad_cam), "--out", str(tmp_path / "x.png")], capture_output=True, text=True)
    assert r.returncode == 2 and "cam.toml" in r.stderr and "line" in r.stderr and "fps" in r.stderr, r.stderr


def test_a_flights_frames_go_to_a_folder(tmp_path):
    frames = tmp_path / "frames"
    r = subprocess.run(
        [str(RIG), "render", "--pad", str(PAD), "--camera", str(CAMERA), "--world", str(ROOT / "fixtures/worlds/rover-passes-under.toml"),
         "--height", "3", "--duration", "14", "--frames-dir", str(frames)],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr
    index = [json.loads(line) for line in (frames / "frames.jsonl").read_text().splitlines()]
    # 30 fps for 14 s, capture times in the middle of each 8 ms exposure.
    assert len(index) == 420
    assert index[1]["capture_time_us"] - index[0]["capture_time_us"] == 33333
    assert index[0]["capture_time_us"] == 4000
    seen = [e for e in index if e["tags_in_view"]]
    assert seen, "the rover never came into view"
    # The independent detector agrees with the index on a frame where the pad is in view.
    middle = seen[len(seen) // 2]
    image = np.array(Image.open(frames / middle["file"]))
    found = {d.tag_id for d in detect(image)}
    assert set(middle["tags_in_view"]) & {0, 1, 2, 3, 4} <= found


def test_a_scenarios_frames_go_to_a_folder(tmp_path):
    frames = tmp_path / "frames"
    r = subprocess.run(
        [str(RIG), "render", "--scenario", str(ROOT / "fixtures/scenarios/default.toml"), "--height", "4", "--duration", "8", "--frames-dir", str(frames)],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr
    index = [json.loads(line) for line in (frames / "frames.jsonl").read_text().splitlines()]
    assert len(index) == 240 and all((frames / e["file"]).exists() for e in index[::40])
    assert any(e["tags_in_view"] for e in index), "the scenario's pad never came into view"
