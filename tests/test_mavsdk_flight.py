"""MAVSDK (the native 4.x binding) flies `rig vehicle` as it flies PX4 SITL."""

import math
import time

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action.action import Action
from mavsdk.plugins.offboard.offboard import Offboard, VelocityBodyYawspeed
from mavsdk.plugins.telemetry.telemetry import FlightMode, LandedState, Telemetry


def wait_until(predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def test_mavsdk_flies_the_builtin_vehicle(vehicle):
    proc, api, _ = vehicle()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpout://127.0.0.1:{api}")
        system = sdk.first_autopilot(10.0)
        assert system is not None, "MAVSDK found no autopilot"
        telemetry = Telemetry(system)
        action = Action(system)
        offboard = Offboard(system)

        def armable():
            h = telemetry.health()
            return h.is_armable and h.is_global_position_ok and h.is_home_position_ok

        wait_until(armable, 15, "health: armable with global and home position")
        action.set_takeoff_altitude(5.0)
        action.arm()
        action.takeoff()
        wait_until(lambda: telemetry.position().relative_altitude_m > 4.7, 20, "5 m after take-off")
        wait_until(lambda: telemetry.flight_mode() == FlightMode.HOLD, 10, "Hold after take-off")

        offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
        offboard.start()
        assert telemetry.flight_mode() == FlightMode.OFFBOARD or (
            wait_until(lambda: telemetry.flight_mode() == FlightMode.OFFBOARD, 3, "Offboard") is None
        )
        heading = math.radians(telemetry.heading().heading_deg)
        start = telemetry.position_velocity_ned().position
        offboard.set_velocity_body(VelocityBodyYawspeed(2.0, 0.0, 0.0, 0.0))
        time.sleep(4.0)
        end = telemetry.position_velocity_ned().position
        along = (end.north_m - start.north_m) * math.cos(heading) + (end.east_m - start.east_m) * math.sin(heading)
        assert along > 4.0, f"moved {along:.2f} m along the heading"

        action.hold()
        wait_until(lambda: telemetry.flight_mode() == FlightMode.HOLD, 5, "Hold")
        action.land()
        wait_until(lambda: not telemetry.armed(), 40, "disarm after landing")
        assert telemetry.landed_state() == LandedState.ON_GROUND
        assert telemetry.position().relative_altitude_m < 0.3
    finally:
        sdk.destroy()
