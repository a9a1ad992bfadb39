"""End-to-end harness: starts the real `rig` binary on 127.0.0.1 with port 0 and, when
a test fails, prints the command, its working folder and both outputs."""

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RIG = ROOT / "target" / "release" / "rig"


def records(path, topic):
    """The messages on `topic` of an MCAP file, read with the independent reader."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[topic])]


def free_px4_instance(low=100, high=249):
    """A PX4 instance (at most 249: PX4 makes instance N system N + 1, and MAV_SYS_ID stops
    at 250) whose simulator port 4560 + N and API link ports (UDP 14580 + N, where PX4
    binds, and 14540 + N, where it sends) are free now, so that a stand-in or a real PX4
    of another test or another run on this machine is not met (14580 + N is 14540 + M
    for M = N + 40: another instance's API peer; PX4 then says "bind failed")."""
    import random
    import socket

    def free(kind, port):
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return False
        return True

    for instance in random.Random(os.getpid()).sample(range(low, high + 1), high + 1 - low):
        if free(socket.SOCK_STREAM, 4560 + instance) and free(socket.SOCK_DGRAM, 14580 + instance) and free(socket.SOCK_DGRAM, 14540 + instance):
            return instance
    raise AssertionError(f"no PX4 instance in {low}..={high} has its port free")


def run_end(path):
    """The run's end: the one message on /run/end."""
    [end] = records(path, "/run/end")
    return end


class RigProcess:
    """A running `rig` with its output captured in the background."""

    def __init__(self, args, cwd):
        self.args = [str(RIG), *args]
        self.cwd = cwd
        self.stdout_lines = []
        self.stderr_lines = []
        self.proc = subprocess.Popen(
            self.args, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        self._readers = [
            threading.Thread(target=self._pump, args=(self.proc.stdout, self.stdout_lines), daemon=True),
            threading.Thread(target=self._pump, args=(self.proc.stderr, self.stderr_lines), daemon=True),
        ]
        for r in self._readers:
            r.start()

    @staticmethod
    def _pump(stream, lines):
        for line in stream:
            lines.append(line.rstrip("\n"))

    def wait_for_line(self, prefix, timeout=10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.stdout_lines):
                if line.startswith(prefix):
                    return line
            if self.proc.poll() is not None:
                break
            time.sleep(0.02)
        raise AssertionError(f"`{prefix}` never printed\n{self.report()}")

    def link_port(self, name):
        line = self.wait_for_line(f"link {name} ")
        address = line.split()[2]
        return int(address.rsplit(":", 1)[1])

    def stop(self, timeout=10.0):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for r in self._readers:
            r.join(timeout=2)
        return self.proc.returncode

    def report(self):
        return (
            f"command: {' '.join(self.args)}\ncwd: {self.cwd}\nexit: {self.proc.poll()}\n"
            f"--- stdout ---\n" + "\n".join(self.stdout_lines[-50:]) + "\n"
            f"--- stderr ---\n" + "\n".join(self.stderr_lines[-80:])
        )


@pytest.hookimpl(tryfirst=True, hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    setattr(item, "rep_" + rep.when, rep)


@pytest.fixture
def rig(request, tmp_path):
    """Starts `rig ARGS...`; stops it at the end, printing its outputs on failure."""
    if not RIG.exists():
        pytest.fail(f"{RIG} is missing: run scripts/setup.sh first")
    started = []

    def start(*args):
        p = RigProcess(list(args), tmp_path)
        started.append(p)
        return p

    yield start
    for p in started:
        p.stop()
        rep = getattr(request.node, "rep_call", None)
        if rep is not None and rep.failed:
            print(p.report())


@pytest.fixture
def vehicle(rig):
    """The built-in vehicle in real time on ephemeral ports, sending nowhere until a
    client talks to it (the clients below connect to it, as to a remote PX4)."""

    def start(*extra):
        p = rig(
            "vehicle",
            "--api-bind", "127.0.0.1:0", "--api-peer", "none",
            "--gcs-bind", "127.0.0.1:0", "--gcs-peer", "none",
            *extra,
        )
        return p, p.link_port("api"), p.link_port("gcs")

    return start


os.environ.setdefault("MAVLINK20", "1")
