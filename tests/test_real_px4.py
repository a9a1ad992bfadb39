"""Real PX4 SITL v1.16.2 (PX4_SITL_BIN), without stand-ins:

- `attach` to PX4 flying in its own simulator (SIH, `PX4_SIM_MODEL=sihsim_quadx`): the
  agent lands it on a pad moving at 0.5 m/s (deck height 0), judged by the rule for a
  vehicle the rig's world cannot carry (`disarmed_on_pad`), which the record names.
- PX4's own failsafe when the offboard computer stops sending setpoints: PX4 flying the
  rig's world (`rig hil --px4-from-env --realtime`), pymavlink as the offboard
  computer; after COM_OF_LOSS_T PX4 lands (COM_OBL_RC_ACT = 4) or holds (5).

Every test skips without PX4_SITL_BIN, and each starts one PX4 at a time."""

import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

from conftest import RIG, ROOT, RigProcess, free_px4_instance, records, run_end
from pymavlink_client import OFFBOARD, Client, custom_mode, mavutil
from record_contract import check_record

FIXTURES = ROOT / "fixtures"
PX4_BIN = os.environ.get("PX4_SITL_BIN")
needs_px4 = pytest.mark.skipif(not PX4_BIN, reason="PX4_SITL_BIN is not set: no PX4 SITL binary on this machine, so real PX4 does not fly here (the stand-in tests in test_backends.py and test_hil.py cover the interfaces)")

# PX4 v1.16.2's own px4-rc.mavlink sends its API link to 14549 from instance 10 on
# (and starts GCS, payload and gimbal links on ports shared by every run): this one
# starts only the API link, sending to 14540 + instance, as the rig's px4-sitl backend
# does (rig/src/hil/px4.rs), first in PX4's PATH.
RC_MAVLINK = """#!/bin/sh
# Written by landing-rig's test: the API link only, to 14540 + instance.
# shellcheck disable=SC2154
mavlink start -x -u $((14580+px4_instance)) -r 4000000 -f -m onboard -o $((14540+px4_instance))
uxrce_dds_client stop
"""

AUTO_LAND = custom_mode(4, 6)
AUTO_LOITER = custom_mode(4, 3)
POSITION_ONLY = 0x0DF8
ARMED = mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def api_port(instance):
    """Where PX4 instance N's API link sends (what `udpin:` listens on)."""
    return 14540 + instance


def wait_for_console(log, words, proc, timeout):
    """Waits for a line of PX4's console file containing `words` (case-insensitive)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        text = log.read_text(errors="replace")
        if words.lower() in text.lower():
            return
        assert proc.poll() is None, f"PX4 exited ({proc.returncode}):\n{text[-3000:]}"
        time.sleep(0.5)
    raise AssertionError(f"PX4 never said {words!r} within {timeout} s:\n{log.read_text(errors='replace')[-3000:]}")


class Px4Sih:
    """PX4 SITL with its own simulator (SIH) on instance N, in its own working folder,
    in daemon mode, as its own process group (stopped whole)."""

    def __init__(self, folder, instance):
        self.folder = folder
        folder.mkdir(parents=True)
        overlay = folder / "rig-rc"
        overlay.mkdir()
        (overlay / "px4-rc.mavlink").write_text(RC_MAVLINK)
        # PX4's uXRCE-DDS client is stopped, but until then it sends to a port this
        # test holds rather than to 8888, shared by every instance.
        self.dds_sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.dds_sink.bind(("127.0.0.1", 0))
        env = {k: v for k, v in os.environ.items() if k != "PX4_SYS_AUTOSTART"}
        env.update(PX4_SIM_MODEL="sihsim_quadx", PATH=f"{overlay}{os.pathsep}{env.get('PATH', '')}", PX4_UXRCE_DDS_PORT=str(self.dds_sink.getsockname()[1]))
        etc = Path(PX4_BIN).resolve().parent.parent / "etc"
        self.log = folder / "console.txt"
        self.command = [PX4_BIN, "-d", "-i", str(instance), str(etc)]
        with open(self.log, "wb") as out:
            self.proc = subprocess.Popen(self.command, cwd=folder, env=env, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)

    def stop(self):
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self.dds_sink.close()

    def report(self):
        return f"command: {' '.join(self.command)}\ncwd: {self.folder}\n--- PX4 console ---\n{self.log.read_text(errors='replace')[-4000:]}"


def attach_scenario(tmp_path, instance):
    text = f"""
name = "attach-sih"
description = "The agent lands PX4 SIH on a pad moving at 0.5 m/s (deck height 0)"
duration_s = 120
seed = 1

[backend]
kind = "attach"
address = "udpin:127.0.0.1:{api_port(instance)}"

[platform]
start_north_m = -3.0
deck_height_m = 0.0
start = {{ on = "armed", delay_s = 3.0 }}
max_accel_mps2 = 0.5
path = [{{ kind = "straight", length_m = 60.0, speed_mps = 0.5 }}]

[camera]
model = "{FIXTURES / 'cameras' / 'logitech-640x480.toml'}"
pad = "{FIXTURES / 'pads' / 'paper-pad.toml'}"

[agent]
config = "{FIXTURES / 'agents' / 'default.toml'}"

[criteria]
landed_on_pad = true
crashed = false
touchdown_error_m = "< 0.25"
"""
    path = tmp_path / "attach-sih.toml"
    path.write_text(text)
    return path


@needs_px4
def test_attach_lands_px4_sih_on_a_moving_pad_disarmed_on_pad(tmp_path):
    """The flight runs on the wall clock (nothing holds SIH), so load delays frames:
    11 of 11 runs landed on 2026-12-17, 5 of them with two CPU hogs at a load of 8-9
    (0.04-0.20 m from the centre); before the agent placed the pad by its integrated
    velocity (README "Fast platforms"), 2 of 4."""
    instance = free_px4_instance()
    px4 = Px4Sih(tmp_path / "px4", instance)
    try:
        wait_for_console(px4.log, "ready for takeoff", px4.proc, timeout=180)
        logs = tmp_path / "logs"
        r = subprocess.run([str(RIG), "run", str(attach_scenario(tmp_path, instance)), "--logs", str(logs), "--json"], capture_output=True, text=True, timeout=600, cwd=tmp_path)
        assert r.returncode == 0, r.stdout + r.stderr[-4000:] + px4.report()
        [result] = json.loads(r.stdout)
        m = result["metrics"]
        assert result["verdict"]["passed"] and m["landed_on_pad"] and m["landing_rule"] == "disarmed_on_pad", result
        path = Path(result["file"])
        check_record(path)
        end = run_end(path)
        assert end["backend"] == "attach" and end["landing_rule"] == "disarmed_on_pad" and end["cause"] == "agent_finished", end
        # The pad drove on from under the vehicle SIH holds still: "resting on the pad
        # at the end" would not have held.
        truth = records(path, "/truth/state")
        touchdowns = [c for c in records(path, "/truth/contact") if c["kind"] == "touchdown" and c["surface"] == "pad"]
        assert touchdowns and truth[-1]["armed"] is False, (touchdowns, truth[-1])
        # `rig eval` of the file alone judges the same, and says by which rule.
        ev = subprocess.run([str(RIG), "eval", str(path), "--json"], capture_output=True, text=True, timeout=120)
        assert ev.returncode == 0, ev.stdout + ev.stderr
        [again] = json.loads(ev.stdout)
        assert again["metrics"]["landed_on_pad"] and again["metrics"]["landing_rule"] == "disarmed_on_pad", again
        printed = subprocess.run([str(RIG), "eval", str(path)], capture_output=True, text=True, timeout=120)
        assert "disarmed_on_pad" in printed.stdout, printed.stdout
        # The vehicle was PX4 (system N + 1), flown by the agent in OFFBOARD.
        beats = [mm for mm in records(path, "/mavlink") if mm["name"] == "HEARTBEAT" and mm["source"] == "vehicle"]
        assert beats and all(b["system_id"] == instance + 1 for b in beats if b["component_id"] == 1), beats[:3]
        assert any(b["fields"]["custom_mode"] == custom_mode(*OFFBOARD) for b in beats), "never in OFFBOARD"
    finally:
        px4.stop()


def stream_until(client, kind, condition, timeout):
    """The first `kind` message that meets `condition`, or None."""
    return client.recv(kind, timeout=timeout, condition=condition)


@needs_px4
@pytest.mark.parametrize("action, mode, name", [(4, AUTO_LAND, "land"), (5, AUTO_LOITER, "hold")])
def test_px4_fails_safe_when_the_offboard_setpoints_stop(tmp_path, action, mode, name):
    """COM_OBL_RC_ACT (PX4 v1.16.2, src/modules/commander/commander_params.c): 4 Land,
    5 Hold; after COM_OF_LOSS_T (1 s) without setpoints. No RC is needed: PX4's SITL
    rcS sets COM_RC_IN_MODE 1 (joystick only, RC checks off), and NAV_DLL_ACT is 0
    (no data-link-loss action)."""
    instance = free_px4_instance()
    out = tmp_path / "hil.mcap"
    rig = RigProcess(["hil", "--px4-from-env", "--realtime", "--instance", str(instance), "--listen", f"127.0.0.1:{4560 + instance}", "--duration", "300", "--out", str(out)], tmp_path)
    client = None
    try:
        client = Client(address=f"udpin:127.0.0.1:{api_port(instance)}", system=instance + 1, heartbeat_timeout=180)
        assert client.param_set("COM_OBL_RC_ACT", action) == action
        assert client.param_get("COM_OBL_RC_ACT") == action
        assert client.param_get("COM_RC_IN_MODE") == 1 and client.param_get("NAV_DLL_ACT") == 0
        start = client.local_position()
        # Offboard: a position setpoint 3 m above the start, streamed first (the 2 Hz
        # rule), then the mode, then arming (retried while PX4's checks still fail).
        client.setpoint = (mavutil.mavlink.MAV_FRAME_LOCAL_NED, POSITION_ONLY, (0, 0, 0), (start.x, start.y, -3.0))
        time.sleep(1.0)
        client.set_mode(*OFFBOARD)
        client.wait_mode(*OFFBOARD, timeout=10)
        deadline = time.monotonic() + 120
        while True:
            ack = client.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=None)
            if ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED:
                break
            assert time.monotonic() < deadline, f"arming refused: {ack.result}"
            time.sleep(1.0)
        up = stream_until(client, "LOCAL_POSITION_NED", lambda p: p.z < -2.7, timeout=60)
        assert up is not None, "did not climb to 3 m"
        # Settled at 3 m (in PX4's own time): then the setpoints stop.
        settled = stream_until(client, "LOCAL_POSITION_NED", lambda p: abs(p.z + 3.0) < 0.2 and abs(p.vz) < 0.2 and p.time_boot_ms > up.time_boot_ms + 2000, timeout=60)
        assert settled is not None, "never settled at 3 m"
        client.setpoint = None
        text = client.recv("STATUSTEXT", timeout=20, condition=lambda m: "failsafe" in m.text.lower())
        assert text is not None, "PX4 said nothing of a failsafe"
        switched = client.recv("HEARTBEAT", timeout=20, condition=lambda m: m.get_srcSystem() == instance + 1 and m.custom_mode == mode)
        assert switched is not None, f"PX4 never switched to {name}"
        if action == 4:
            disarmed = client.recv("HEARTBEAT", timeout=90, condition=lambda m: m.get_srcSystem() == instance + 1 and not m.base_mode & ARMED)
            assert disarmed is not None, "never disarmed after the failsafe landing"
            # Down on the ground, or on the 0.3 m deck the default world's platform has
            # under the take-off point (the record's truth says which: feet in contact).
            assert client.local_position().z > -0.6
        else:
            at = client.local_position()
            # Eight seconds of PX4's own clock in Hold: the altitude held, still armed.
            held = []
            while not held or held[-1].time_boot_ms < at.time_boot_ms + 8000:
                p = client.recv("LOCAL_POSITION_NED", timeout=10)
                assert p is not None, "LOCAL_POSITION_NED stopped"
                held.append(p)
            assert max(abs(p.z - at.z) for p in held) < 0.5, [round(p.z, 2) for p in held]
            assert abs(at.z + 3.0) < 0.5, at
            hb = client.latest("HEARTBEAT")
            assert hb.custom_mode == AUTO_LOITER and hb.base_mode & ARMED, hb
    finally:
        if client is not None:
            client.close()
        rig.stop(timeout=30)
    assert rig.proc.returncode is not None, rig.report()
    check_record(out)
    end = run_end(out)
    assert end["cause"] in ("interrupted", "duration_reached"), end
    # The rig sits on PX4's simulator link, not on its API link: PX4 sends one
    # HEARTBEAT there, at connect (SimulatorMavlink.cpp), so the record shows the
    # failsafe by the flight it flew: the world's truth and the armed flag of PX4's
    # HIL_ACTUATOR_CONTROLS.
    mavlink = records(out, "/mavlink")
    beats = [mm for mm in mavlink if mm["name"] == "HEARTBEAT" and mm["source"] == "px4"]
    assert beats and all(b["system_id"] == instance + 1 for b in beats), beats
    actuator = [mm for mm in mavlink if mm["name"] == "HIL_ACTUATOR_CONTROLS"]
    assert any("SAFETY_ARMED" in mm["fields"]["mode"] for mm in actuator), "never armed in the record"
    truth = records(out, "/truth/state")
    top = min(s["drone_pos_ned"][2] for s in truth)
    assert top < -2.5, top
    last = truth[-1]
    if action == 4:
        # Landed (on the world's ground or deck) and disarmed by PX4 itself.
        assert last["feet_in_contact"] > 0 and not last["armed"] and "SAFETY_ARMED" not in actuator[-1]["fields"]["mode"], (last, actuator[-1]["fields"])
    else:
        # Still armed, in the air, near the height the setpoints left it at.
        assert last["armed"] and last["feet_in_contact"] == 0 and abs(last["drone_pos_ned"][2] - top) < 0.6, (last, top)
