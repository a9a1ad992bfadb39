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
    # (only runs that have some; tests/test_faults.py checks them) is there.
    assert set(counts) == set(documented) - {"/px4/log", "/faults"}, set(documented) ^ set(counts)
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
