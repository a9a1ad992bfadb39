"""The JUnit file of `rig run --junit` and `rig eval --junit`, checked against a JUnit
XSD (tests/junit.xsd, after the Jenkins xunit plugin's junit-10.xsd) with lxml, and
read as a CI dashboard would: unique names, wall-clock times, timestamp, hostname,
errors apart from failures."""

import datetime
import json
import socket
import subprocess

from lxml import etree

from conftest import RIG, ROOT, records

SCENARIOS = ROOT / "fixtures/scenarios"
XSD = etree.XMLSchema(etree.parse(str(ROOT / "tests" / "junit.xsd")))


def still_pad(name, seed, agent=""):
    text = (SCENARIOS / "still-pad.toml").read_text()
    text = text.replace("../cameras", str(ROOT / "fixtures/cameras")).replace("../pads", str(ROOT / "fixtures/pads"))
    text = text.replace('name = "still-pad-landing"', f'name = "{name}"').replace("seed = 3", f"seed = {seed}")
    return text.replace("[criteria]", agent + "\n[criteria]")


def checked(path):
    doc = etree.parse(str(path))
    XSD.assertValid(doc)
    return doc.getroot()


def test_junit_of_a_suite_is_valid_and_tells_runs_apart(tmp_path):
    suite = tmp_path / "suite"
    suite.mkdir()
    (suite / "seed1.toml").write_text(still_pad("landing", 1))
    (suite / "seed2.toml").write_text(still_pad("landing", 2))
    (suite / "crash.toml").write_text(still_pad("crashing-agent", 1, '[agent]\ncommand = ["sh", "-c", "kill -SEGV $$"]\n'))
    junit = tmp_path / "junit.xml"
    before = datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0)
    r = subprocess.run([str(RIG), "run", str(suite), "--logs", str(tmp_path / "logs"), "--json", "--junit", str(junit)], capture_output=True, text=True, timeout=900)
    assert r.returncode == 1, r.stderr[-2000:]
    evaluations = json.loads(r.stdout)
    root = checked(junit)

    [testsuite] = root.iter("testsuite")
    assert testsuite.get("hostname") == socket.gethostname()
    assert datetime.datetime.fromisoformat(testsuite.get("timestamp")) >= before - datetime.timedelta(seconds=1)
    assert (testsuite.get("tests"), testsuite.get("failures"), testsuite.get("errors")) == ("3", "1", "0")
    cases = {c.get("name"): c for c in testsuite.iter("testcase")}
    assert sorted(cases) == ["crashing-agent (seed 1)", "landing (seed 1)", "landing (seed 2)"], sorted(cases)
    assert cases["landing (seed 1)"].get("classname") == cases["landing (seed 2)"].get("classname") == "landing-rig.landing"
    assert cases["landing (seed 1)"].find("failure") is None and cases["landing (seed 1)"].find("error") is None
    failure = cases["crashing-agent (seed 1)"].find("failure")
    assert failure is not None and "agent_crashed" in failure.get("message")

    # time is the run's wall-clock time as the record says (/run/end wall_s), not the
    # simulated time.
    for e in evaluations:
        [end] = records(e["file"], "/run/end")
        name = f'{e["scenario"]} (seed {e["run"]["seed"]})'
        assert float(cases[name].get("time")) == round(end["wall_s"], 3)
        assert end["wall_s"] > 0 and end["wall_s"] != end["time_s"]
    assert abs(float(testsuite.get("time")) - sum(e["run"]["wall_s"] for e in evaluations)) < 0.01

    # `rig eval` of the same files, one of them twice, and a record cut short: the
    # names stay unique, the cut-short record is an error.
    files = [e["file"] for e in evaluations]
    landing = next(e["file"] for e in evaluations if e["scenario"] == "landing")
    data = (tmp_path / "logs" / "cut.mcap")
    whole = open(landing, "rb").read()
    data.write_bytes(whole[: len(whole) // 2])
    again = tmp_path / "eval.xml"
    r = subprocess.run([str(RIG), "eval", *files, landing, str(data), "--junit", str(again)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stderr[-2000:]
    root = checked(again)
    names = [c.get("name") for c in root.iter("testcase")]
    assert len(names) == len(set(names)) == 5, names
    [cut] = [c for c in root.iter("testcase") if "cut.mcap" in c.get("name")]
    assert cut.find("error") is not None and cut.find("failure") is None, etree.tostring(cut)
    [testsuite] = root.iter("testsuite")
    assert (testsuite.get("failures"), testsuite.get("errors")) == ("1", "1")
