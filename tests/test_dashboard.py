"""`rig review` and `rig serve` end to end: real runs into a logs folder, the real
server on 127.0.0.1 port 0, Debian's headless Chromium driven by chromedriver
(selenium), and plain HTTP for what a browser would not send."""

import io
import json
import shutil
import signal
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from conftest import RIG, ROOT, RigProcess

SCENARIOS = ROOT / "fixtures" / "scenarios"
TOKEN = "test-token-0123456789"
CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")


def killed_run(logs):
    """A run whose rig is killed mid-flight: its record is cut short."""
    p = subprocess.Popen([str(RIG), "run", str(SCENARIOS / "paper/follow-0.50.toml"), "--logs", str(logs)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        files = [f for f in logs.glob("paper-follow*.mcap")]
        if files and files[0].stat().st_size > 2_000_000:
            break
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=10)
    subprocess.run(["pkill", "-9", "-f", f"camera-model {SCENARIOS}"], check=False)
    [f] = logs.glob("paper-follow*.mcap")
    return f


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    root = tmp_path_factory.mktemp("dash")
    logs = root / "logs"
    r = subprocess.run([str(RIG), "run", str(SCENARIOS / "default.toml"), "--logs", str(logs / "nightly")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    # A run with faults of two kinds: the dashboard's faults column names them.
    r = subprocess.run([str(RIG), "run", str(ROOT / "fixtures" / "faults" / "motor-weak.toml"), "--logs", str(logs / "faults")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    killed = killed_run(logs)
    # Something outside the folder, and a symlink in it that points there.
    (root / "secret.txt").write_text("not for the web")
    (logs / "escape.mcap").symlink_to(root / "secret.txt")
    return {"root": root, "logs": logs, "killed": killed}


@pytest.fixture(scope="module")
def server(logs):
    p = RigProcess(["serve", "--logs", str(logs["logs"]), "--addr", "127.0.0.1:0", "--token", TOKEN, "--scenarios", str(SCENARIOS)], ROOT)
    line = p.wait_for_line("listening ", timeout=20)
    base = line.split()[1]
    yield base
    p.stop()


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    if not (CHROMIUM.exists() and CHROMEDRIVER.exists()):
        pytest.skip(f"no browser here: {CHROMIUM} and {CHROMEDRIVER} come from Debian's chromium and chromium-driver (scripts/setup.sh installs them)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync", "--window-size=1280,1800", f"--user-data-dir={tmp_path_factory.mktemp('chromium')}"]:
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


def wait_for(condition, timeout=30.0, what="the condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def http(url, method="GET", body=None, headers=None):
    request = urllib.request.Request(url, method=method, data=None if body is None else json.dumps(body).encode(), headers={"Content-Type": "application/json", **(headers or {})})
    try:
        with urllib.request.urlopen(request, timeout=60) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def mcaps(logs):
    return sorted(p for p in logs.rglob("*.mcap") if not any(part.startswith(".") for part in p.relative_to(logs).parts) and not p.is_symlink())


def test_review_of_a_killed_run_says_it_was_cut_short(logs, tmp_path):
    out = tmp_path / "report"
    r = subprocess.run([str(RIG), "review", str(logs["killed"]), "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "CUT SHORT" in r.stdout
    page = (out / "index.html").read_text()
    assert 'id="cut-short"' in page and "This run was cut short" in page
    for stem in ["altitude", "north", "east", "track", "pad_frame", "error", "detection", "wind"]:
        assert (out / f"{stem}.png").stat().st_size > 5000, stem
        assert (out / f"{stem}.svg").read_text().startswith("<svg"), stem
    # A whole run's report says PASS and shows the touchdown.
    [whole] = (logs["logs"] / "nightly").glob("*.mcap")
    r = subprocess.run([str(RIG), "review", str(whole), "--out", str(tmp_path / "whole")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "PASS" in r.stdout, r.stdout + r.stderr
    page = (tmp_path / "whole" / "index.html").read_text()
    assert "cut-short" not in page and "touchdown.jpg" in page and (tmp_path / "whole" / "touchdown.jpg").stat().st_size > 1000
    # Not an MCAP: a clear error, status 2.
    bad = tmp_path / "bad.mcap"
    bad.write_text("hello")
    r = subprocess.run([str(RIG), "review", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2 and "bad.mcap" in r.stderr and "not an MCAP" in r.stderr, r.stderr


def test_the_dashboard_shows_which_faults_a_run_had(server, browser, logs):
    from selenium.webdriver.common.by import By

    browser.get(server + "/")
    wait_for(lambda: browser.find_element(By.TAG_NAME, "body").get_attribute("data-loaded"), what="the run list")
    rows = [(r.find_element(By.CSS_SELECTOR, "a.report").text, r) for r in browser.find_elements(By.CSS_SELECTOR, "#runs tbody tr")]
    [faulted] = [r for name, r in rows if name == "faults-motor-weak"]
    assert faulted.find_element(By.CSS_SELECTOR, "td.faults").text == "motor_failure on motor"
    clean = [r for name, r in rows if name == "default-landing"]
    assert clean and all(r.find_element(By.CSS_SELECTOR, "td.faults").text == "" for r in clean)


def test_the_dashboard_lists_sorts_and_filters_the_runs(server, browser, logs):
    from selenium.webdriver.common.by import By

    browser.get(server + "/")
    wait_for(lambda: browser.find_element(By.TAG_NAME, "body").get_attribute("data-loaded"), what="the run list")
    rows = browser.find_elements(By.CSS_SELECTOR, "#runs tbody tr")
    paths = {r.get_attribute("data-path") for r in rows}
    want = {str(p.relative_to(logs["logs"])) for p in mcaps(logs["logs"])}
    assert want <= paths, (want, paths)
    text = browser.find_element(By.ID, "runs").text
    assert "default-landing" in text and "pass" in text and "cut_short" in text
    # Filter: only the cut-short run.
    browser.find_element(By.ID, "filter").send_keys("cut_short")
    shown = browser.find_elements(By.CSS_SELECTOR, "#runs tbody tr")
    assert len(shown) == 1 and "paper-follow" in shown[0].text
    browser.find_element(By.ID, "filter").clear()
    browser.find_element(By.ID, "filter").send_keys(" ")
    # Sort by scenario, both ways.
    header = browser.find_element(By.CSS_SELECTOR, "th[data-key=scenario]")
    header.click()
    first = browser.find_elements(By.CSS_SELECTOR, "#runs tbody tr")[0].text
    header.click()
    last_first = browser.find_elements(By.CSS_SELECTOR, "#runs tbody tr")[0].text
    assert first != last_first


def test_a_run_page_shows_its_plots(server, browser):
    from PIL import Image, ImageStat
    from selenium.webdriver.common.by import By

    browser.get(server + "/")
    wait_for(lambda: browser.find_element(By.TAG_NAME, "body").get_attribute("data-loaded"), what="the run list")
    link = [a for a in browser.find_elements(By.CSS_SELECTOR, "a.report") if a.text == "default-landing"][0]
    link.click()
    wait_for(lambda: browser.find_elements(By.ID, "plot-altitude"), timeout=60, what="the report")
    loaded = lambda: all(browser.execute_script("return arguments[0].complete && arguments[0].naturalWidth", img) for img in browser.find_elements(By.CSS_SELECTOR, "img.plot"))
    wait_for(loaded, what="every plot loaded")
    assert len(browser.find_elements(By.CSS_SELECTOR, "img.plot")) == 8
    assert browser.find_element(By.ID, "verdict").text == "PASS"
    shot = Image.open(io.BytesIO(browser.get_screenshot_as_png())).convert("L")
    stat = ImageStat.Stat(shot)
    colours = len(shot.getcolors(maxcolors=1 << 16) or [])
    assert stat.stddev[0] > 20 and colours > 50, (stat.stddev, colours)
    # The plot itself is a real picture, not an empty frame.
    track = Image.open(io.BytesIO(browser.find_element(By.ID, "plot-track").screenshot_as_png)).convert("L")
    assert ImageStat.Stat(track).stddev[0] > 10 and track.size[0] > 400, track.size
    # So is the drone's track in the pad's own frame.
    pad_frame = Image.open(io.BytesIO(browser.find_element(By.ID, "plot-pad_frame").screenshot_as_png)).convert("L")
    assert ImageStat.Stat(pad_frame).stddev[0] > 10 and pad_frame.size[0] > 400, pad_frame.size


def test_two_runs_side_by_side(server, browser, logs):
    from selenium.webdriver.common.by import By

    a, b = [str(p.relative_to(logs["logs"])) for p in mcaps(logs["logs"])][:2]
    browser.get(f"{server}/compare?a={urllib.request.quote(a)}&b={urllib.request.quote(b)}")
    wait_for(lambda: len(browser.find_elements(By.CSS_SELECTOR, "#diff tbody tr")) > 5, what="the comparison table")
    assert "verdict" in browser.find_element(By.ID, "diff").text
    assert len(browser.find_elements(By.TAG_NAME, "iframe")) == 2


def test_the_live_page_updates_during_a_run(server, browser):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    browser.get(server + "/live")
    wait_for(lambda: browser.find_elements(By.CSS_SELECTOR, "#scenario option"), what="the scenario list")
    Select(browser.find_element(By.ID, "scenario")).select_by_visible_text("default.toml")
    browser.find_element(By.ID, "token").send_keys(TOKEN)
    browser.find_element(By.ID, "start").click()
    wait_for(lambda: int(browser.find_element(By.ID, "updates").text) > 0, timeout=30, what="the first telemetry")
    t1 = float(browser.find_element(By.ID, "simtime").text)
    time.sleep(1.5)
    t2 = float(browser.find_element(By.ID, "simtime").text)
    assert t2 > t1 + 0.5, (t1, t2)
    wait_for(lambda: (browser.find_element(By.ID, "camera").get_attribute("src") or "").startswith("data:image/jpeg"), what="a camera image")
    browser.find_element(By.ID, "stop").click()
    wait_for(lambda: browser.find_element(By.ID, "status").text.startswith("ended"), timeout=30, what="the run's end")
    assert "interrupted" in browser.find_element(By.ID, "status").text
    status, _, body = http(server + "/api/live")
    assert status == 200 and json.loads(body)["running"] is False


def test_files_outside_the_logs_folder_are_refused(server, logs):
    [whole] = (logs["logs"] / "nightly").glob("*.mcap")
    rel = str(whole.relative_to(logs["logs"]))
    status, headers, body = http(f"{server}/files/{rel}")
    assert status == 200 and body[:8] == b"\x89MCAP0\r\n" and "attachment" in headers.get("content-disposition", "")
    for path in ["/files/%2e%2e/secret.txt", "/files/nightly/%2e%2e/%2e%2e/secret.txt", "/files/%2Fetc%2Fpasswd", "/files/escape.mcap", "/runs/escape.mcap/", "/runs/%2e%2e%2Fsecret.mcap/", f"/compare?a=%2e%2e/secret.txt&b={rel}"]:
        status, _, body = http(server + path)
        assert status == 403, (path, status, body)
        assert b"not for the web" not in body
    status, _, _ = http(f"{server}/runs/{rel}/%2e%2e%2F%2e%2e%2F%2e%2e%2Fsecret.txt")
    assert status == 403


def test_starting_a_run_needs_the_token(server):
    for headers, want in [({}, 401), ({"Authorization": "Bearer wrong-token-000000000"}, 403), ({"Authorization": TOKEN}, 403)]:
        status, _, body = http(server + "/api/runs", "POST", {"scenario": "default.toml"}, headers)
        assert status == want, (headers, status, body)
        status, _, _ = http(server + "/api/runs/stop", "POST", {}, headers)
        assert status == want
    status, _, body = http(server + "/api/live")
    assert json.loads(body)["running"] is False
    # With the token, a scenario outside the scenarios folder is still refused.
    status, _, _ = http(server + "/api/runs", "POST", {"scenario": "../../etc/passwd"}, {"Authorization": f"Bearer {TOKEN}"})
    assert status == 403


@pytest.fixture(scope="module")
def bare_server(tmp_path_factory):
    """A server over a small logs folder of plain files: no runs needed to test paths."""
    root = tmp_path_factory.mktemp("paths")
    logs = root / "logs"
    (logs / "a").mkdir(parents=True)
    (logs / "a" / "b.mcap").write_bytes(b"inside")
    (root / "secret.txt").write_text("not for the web")
    # Symlinks out of the folder, to something that exists and to nothing.
    (logs / "out-exists.mcap").symlink_to(root / "secret.txt")
    (logs / "out-missing.mcap").symlink_to(root / "no-such-file.txt")
    (logs / "out-dir").symlink_to(root)
    (logs / "in-link.mcap").symlink_to(logs / "a" / "b.mcap")
    p = RigProcess(["serve", "--logs", str(logs), "--addr", "127.0.0.1:0", "--token", TOKEN, "--scenarios", str(SCENARIOS)], ROOT)
    base = p.wait_for_line("listening ", timeout=20).split()[1]
    yield base
    p.stop()


def raw_get(base, path):
    """GET exactly `path` (http.client sends the path as written, no normalising)."""
    from http.client import HTTPConnection

    host, port = base.removeprefix("http://").rsplit(":", 1)
    conn = HTTPConnection(host, int(port), timeout=60)
    try:
        conn.request("GET", path)
        r = conn.getresponse()
        return r.status, r.read()
    finally:
        conn.close()


def test_only_plain_paths_are_served_whatever_their_encoding(bare_server):
    assert raw_get(bare_server, "/files/a/b.mcap") == (200, b"inside")
    assert raw_get(bare_server, "/files/in-link.mcap") == (200, b"inside")
    for path in ["/files/a/./b.mcap", "/files/a/%2e/b.mcap", "/files/a/%2E/b.mcap", "/files/./a/b.mcap", "/files/a//b.mcap", "/files/a%2F%2Fb.mcap", "/files/a/%2F/b.mcap", "/files//a/b.mcap", "/files/%2Fa/b.mcap", "/files/a/b.mcap/", "/files/a/b.mcap%2F", "/runs/a/./b.mcap/", "/runs/a//b.mcap/"]:
        status, body = raw_get(bare_server, path)
        assert status == 403, (path, status, body)
    # A plain path to nothing inside is simply not there.
    assert raw_get(bare_server, "/files/a/none.mcap")[0] == 404


def test_a_symlink_out_of_the_folder_says_nothing_of_what_exists_there(bare_server):
    answers = {path: raw_get(bare_server, path) for path in ["/files/out-exists.mcap", "/files/out-missing.mcap", "/files/out-dir/secret.txt", "/files/out-dir/no-such-file.txt"]}
    assert {status for status, _ in answers.values()} == {403}, answers
    assert len({body for _, body in answers.values()}) == 1, answers
    assert all(b"not for the web" not in body for _, body in answers.values())
    # Through a symlink back into the folder, it is the folder's own file.
    assert raw_get(bare_server, "/files/out-dir/logs/a/b.mcap") == (200, b"inside")


def test_sigterm_of_the_server_finishes_the_live_runs_record(tmp_path):
    from mcap.reader import make_reader

    scenarios = tmp_path / "scenarios"
    scenarios.mkdir()
    text = (SCENARIOS / "still-pad.toml").read_text().replace("../cameras", str(ROOT / "fixtures/cameras")).replace("../pads", str(ROOT / "fixtures/pads"))
    (scenarios / "long.toml").write_text(text.replace("duration_s = 60", "duration_s = 600"))
    logs = tmp_path / "logs"
    p = RigProcess(["serve", "--logs", str(logs), "--addr", "127.0.0.1:0", "--token", TOKEN, "--scenarios", str(scenarios)], ROOT)
    try:
        base = p.wait_for_line("listening ", timeout=20).split()[1]
        status, _, body = http(base + "/api/runs", "POST", {"scenario": "long.toml"}, {"Authorization": f"Bearer {TOKEN}"})
        assert status == 200, body
        record = logs / json.loads(body)["file"]
        # Well into the flight: more than the first chunk written.
        wait_for(lambda: record.exists() and record.stat().st_size > 300_000, timeout=120, what="the live run's record to grow")
        # A live page watching: its event stream must not hold the server up.
        from http.client import HTTPConnection

        host, port = base.removeprefix("http://").rsplit(":", 1)
        watcher = HTTPConnection(host, int(port), timeout=60)
        watcher.request("GET", "/api/live/events")
        assert watcher.getresponse().status == 200
        p.proc.send_signal(signal.SIGTERM)
        assert p.proc.wait(timeout=60) == 0, p.report()
        watcher.close()
    finally:
        p.stop()
    with open(record, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        ends = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/run/end"])]
    assert summary is not None and summary.statistics.message_count > 0
    assert [e["cause"] for e in ends] == ["interrupted"], ends
