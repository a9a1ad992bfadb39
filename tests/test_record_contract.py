"""The record as a typed contract, read back by independent readers: every message of
a real run fits the JSON Schema its MCAP carries, log times never go back (the run's
end last), and the Python example in schemas/topics.md runs as written."""

import json
import re
import subprocess
import sys

import pytest

from conftest import RIG, ROOT, records, run_end
from record_contract import check_record

SCENARIOS = ROOT / "fixtures/scenarios"


@pytest.fixture(scope="module")
def still_pad_record(tmp_path_factory):
    """A real still-pad landing (the rig and its agent), recorded once for this module."""
    logs = tmp_path_factory.mktemp("contract") / "logs"
    r = subprocess.run([str(RIG), "run", str(SCENARIOS / "still-pad.toml"), "--logs", str(logs), "--json"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    [evaluation] = json.loads(r.stdout)
    return evaluation["file"]


def test_every_message_of_a_real_run_fits_the_schema_its_record_carries(still_pad_record):
    counts = check_record(still_pad_record)
    documented = re.findall(r"^\| `(/[a-z0-9/]+)` \|", (ROOT / "schemas/topics.md").read_text(), re.M)
    # Every topic but PX4's console (only runs that start PX4 have it) and the faults
    # and the steps (only runs that have some; tests/test_faults.py and
    # tests/test_steps.py check them) is there.
    assert set(counts) == set(documented) - {"/px4/log", "/faults", "/steps"}, set(documented) ^ set(counts)
    assert counts["/truth/contact"] >= 1 and counts["/camera/frames"] > 100


def test_the_python_example_in_topics_md_reads_a_real_record(still_pad_record):
    [example] = re.findall(r"```python\n(.*?)```", (ROOT / "schemas/topics.md").read_text(), re.S)
    assert len(example.strip().splitlines()) <= 12, example
    r = subprocess.run([sys.executable, "-c", example, still_pad_record], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    end = run_end(still_pad_record)
    lines = r.stdout.splitlines()
    assert lines[-1].startswith("ended at ") and f": {end['cause']} ({end['detail']})" in lines[-1], r.stdout
    touchdowns = [c for c in records(still_pad_record, "/truth/contact") if c["kind"] == "touchdown"]
    assert len(lines) == len(touchdowns) + 1 and "touchdown on the pad" in r.stdout, r.stdout


def test_rig_schema_prints_a_topics_schema_as_the_record_carries_it(still_pad_record):
    """`rig schema /truth/state` and `rig schema rig.TruthState` print the schema the
    record's channel carries (and schemas/topics/ holds); an unknown name exits 2
    listing the topics."""
    from mcap.reader import make_reader

    with open(still_pad_record, "rb") as f:
        summary = make_reader(f).get_summary()
    [channel] = [c for c in summary.channels.values() if c.topic == "/truth/state"]
    carried = json.loads(summary.schemas[channel.schema_id].data)
    for name in ["/truth/state", "rig.TruthState"]:
        r = subprocess.run([str(RIG), "schema", name], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout) == carried, name
    assert json.loads((ROOT / "schemas/topics/rig.TruthState.json").read_text()) == carried
    r = subprocess.run([str(RIG), "schema", "/truth/stat"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "/truth/stat" in r.stderr and "/truth/state" in r.stderr and "rig.TruthState" in r.stderr, r.stderr
