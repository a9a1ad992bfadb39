#!/usr/bin/env bash
# The rig's main job. Until scenario runs land (`rig run`), that is the built-in vehicle
# served as PX4 SITL serves itself: fly it with QGroundControl (UDP 14550), MAVSDK or
# pymavlink (UDP 14540). Extra arguments go to `rig vehicle`.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec target/release/rig vehicle "$@"
