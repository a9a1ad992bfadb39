"""`rig sweep` end to end: a small grid run for real, its table checked against the
MCAP files it wrote (read with the independent `mcap` reader), sharded halves merged
against the whole, and bad sweep files refused before anything runs."""

import json
import math
import subprocess

from mcap.reader import make_reader

from conftest import RIG, ROOT

FOLLOW = ROOT / "fixtures" / "scenarios" / "paper" / "follow-1.00.toml"


def small_sweep(tmp_path, extra=""):
    # Two gains, two seeds, a 6 m drive: 12 simulated seconds a run.
    path = tmp_path / "small.toml"
    path.write_text(
        f"""name = "small"
base = "{FOLLOW}"
seeds = [1, 2]
metrics = ["tracking_efficiency", "tracking_rmse_m", "lost_for_good"]

[set]
"camera.model.fx" = 300.0
"camera.model.fy" = 300.0

[[vary]]
path = "agent.config.pid.kp"
values = [0.5, 0.65]

[[vary]]
path = "platform.path[0].length_m"
label = "drive_m"
values = [6.0]
{extra}"""
    )
    return path


def sweep(*args, timeout=600):
    return subprocess.run([str(RIG), "sweep", *map(str, args)], capture_output=True, text=True, timeout=timeout)


def efficiency_from_mcap(path):
    """The paper's tracking efficiency computed here, from the frames' records."""
    with open(path, "rb") as f:
        frames = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/camera/frames"])]
    detected = [fr.get("detected") is True for fr in frames]
    first = detected.index(True)
    window = detected[first:]
    return sum(window) / len(window)


def test_a_small_sweep_tabulates_what_its_records_hold(tmp_path):
    out = tmp_path / "whole"
    r = sweep(small_sweep(tmp_path), "--out", out, "--jobs", "2")
    assert r.returncode == 0, r.stderr
    assert "| kp | drive_m | tracking_efficiency |" in r.stdout, r.stdout
    table = json.loads((out / "table.json").read_text())
    assert [row["values"] for row in table["rows"]] == [[0.5, 6.0], [0.65, 6.0]]
    for row in table["rows"]:
        assert row["runs"] == 2 and len(row["files"]) == 2
        ours = [efficiency_from_mcap(out / f) for f in row["files"]]
        summary = row["metrics"][0]
        assert math.isclose(summary["mean"], sum(ours) / 2, abs_tol=1e-12), (summary, ours)
        assert math.isclose(summary["min"], min(ours), abs_tol=1e-12)
        # Each run flew its cell: the gain in the agent file its record carries.
        for f in row["files"]:
            with open(out / f, "rb") as fh:
                attachments = {a.name: a.data for a in make_reader(fh).iter_attachments()}
            assert f"kp = {row['values'][0]}" in attachments["agent.toml"].decode()
            assert "length_m = 6.0" in attachments["scenario.toml"].decode()
            assert "fx = 300.0" in attachments["camera.toml"].decode()
    csv = (out / "table.csv").read_text().splitlines()
    assert csv[0].startswith("kp,drive_m,tracking_efficiency_mean,") and len(csv) == 3
    assert (out / "table.md").read_text() == r.stdout

    # Sharded halves, run apart and merged, give the table of the whole.
    halves = []
    for k in (1, 2):
        half = tmp_path / f"half{k}"
        r = sweep(small_sweep(tmp_path), "--out", half, "--shard", f"{k}/2", "--jobs", "2")
        assert r.returncode == 0, r.stderr
        assert "runs of the grid are not in these results" in r.stdout
        assert len(json.loads((half / "sweep.json").read_text())["runs"]) == 2
        halves.append(half)
    merged = tmp_path / "merged"
    r = sweep("--merge", *halves, "--out", merged)
    assert r.returncode == 0, r.stderr
    assert r.stdout == (out / "table.md").read_text(), r.stdout
    # One half alone is incomplete: said so, and exit 1.
    r = sweep("--merge", halves[0])
    assert r.returncode == 1 and "missing" in r.stderr, r.stderr
    # The same half twice is refused.
    r = sweep("--merge", halves[0], halves[0])
    assert r.returncode == 2 and "in two of the parts" in r.stderr, r.stderr


def test_a_bad_parameter_path_is_refused_before_anything_runs(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(small_sweep(tmp_path).read_text().replace("agent.config.pid.kp", "agent.config.pid.kpp"))
    out = tmp_path / "out"
    r = sweep(bad, "--out", out)
    assert r.returncode == 2, r.stderr
    assert "bad.toml" in r.stderr and "vary[0].path (line 11)" in r.stderr, r.stderr
    assert "`kpp` is not a setting of `pid`" in r.stderr and "kp" in r.stderr, r.stderr
    assert not out.exists(), "nothing may run or be written"

    for text, words in [
        ("platform.pth[0].speed_mps", "`pth` is not a setting of `platform`"),
        ("platform.path[3].length_m", "the base file's list has 1 entries"),
    ]:
        bad.write_text(small_sweep(tmp_path).read_text().replace("platform.path[0].length_m", text))
        r = sweep(bad, "--out", out)
        assert r.returncode == 2 and words in r.stderr, r.stderr
        assert not (out / "runs").exists()
    bad.write_text(small_sweep(tmp_path).read_text().replace("values = [0.5, 0.65]", 'values = ["fast"]'))
    r = sweep(bad, "--out", out)
    assert r.returncode == 2 and "expected number" in r.stderr, r.stderr
    r = sweep(small_sweep(tmp_path), "--shard", "3/2")
    assert r.returncode == 2 and "--shard 3/2" in r.stderr
