"""The agent keeps up (issue 16): on a rover turning through 120 degrees at 2.5 m/s
on a 6 m radius in wind, the default agent lands within 10 cm of the pad's centre.
Checked from the run's MCAP with the independent `mcap` reader: the touchdown on the
pad and where, the agent's own telemetry (its aborts count and the speed limit it read
from the vehicle over MAVLink), and the rig's metrics agreeing with the record."""

import json
import math
import subprocess

from conftest import RIG, ROOT, records

SCENARIO = ROOT / "fixtures/scenarios/fast/arc-r6-2.5mps.toml"


def named_values(path, name):
    """The values, in order, of the agent's NAMED_VALUE_FLOAT `name`."""
    return [m["fields"]["value"] for m in records(path, "/mavlink") if m["source"] == "agent" and m["name"] == "NAMED_VALUE_FLOAT" and m["fields"]["name"].rstrip("\x00") == name]


def test_lands_on_a_turning_rover_within_10_cm_read_back_from_the_record(tmp_path):
    logs = tmp_path / "logs"
    r = subprocess.run([str(RIG), "run", str(SCENARIO), "--logs", str(logs), "--json"], capture_output=True, text=True, timeout=900)
    assert r.stdout.strip(), f"rig run printed nothing\n{r.stderr[-3000:]}"
    evaluation = json.loads(r.stdout)[0]
    assert r.returncode == 0 and evaluation["verdict"]["passed"], (evaluation, r.stderr[-3000:])
    path = evaluation["file"]

    # The touchdown, from the record itself: on the pad, within 10 cm of its centre,
    # while the rover was driving (not after it stopped).
    touchdowns = [c for c in records(path, "/truth/contact") if c["kind"] == "touchdown" and c["surface"] == "pad"]
    assert touchdowns, "no touchdown on the pad in the record"
    last = touchdowns[-1]
    offset = math.hypot(*last["offset_in_pad_m"])
    assert offset < 0.10, last
    truth = records(path, "/truth/state")
    at = min(truth, key=lambda s: abs(s["time_s"] - last["time_s"]))
    assert math.hypot(*at["platform_vel_ned"][:2]) > 2.0, at
    # The rover was turning in the run (its heading changed by the arc's 120 degrees).
    headings = [s["platform_heading"] for s in truth]
    turned = math.degrees(abs(math.atan2(math.sin(headings[-1] - headings[0]), math.cos(headings[-1] - headings[0]))))
    assert 110 < turned < 130, turned

    # The metrics the rig reported are the record's.
    m = evaluation["metrics"]
    assert m["landed_on_pad"] and abs(m["touchdown_error_m"] - offset) < 1e-9
    # The agent reported its aborts every frame; the metric is its last word.
    aborts = named_values(path, "aborts")
    assert aborts and m["aborts"] == round(aborts[-1])
    # It asked the vehicle for MPC_XY_VEL_MAX and the vehicle answered.
    requests = [msg for msg in records(path, "/mavlink") if msg["source"] == "agent" and msg["name"] == "PARAM_REQUEST_READ"]
    assert requests and requests[0]["fields"]["param_id"].rstrip("\x00") == "MPC_XY_VEL_MAX", requests[:1]
    answers = [msg for msg in records(path, "/mavlink") if msg["name"] == "PARAM_VALUE" and msg["fields"]["param_id"].rstrip("\x00") == "MPC_XY_VEL_MAX"]
    assert answers, "the vehicle never answered the agent's PARAM_REQUEST_READ"
