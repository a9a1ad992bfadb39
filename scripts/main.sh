#!/usr/bin/env bash
# The rig's main job: the default scenario (a landing on a pad moving at 0.5 m/s)
# with the built-in vehicle and the agent, recorded to logs/*.mcap, judged, with the
# verdict printed and in the exit status, and its report folder (index.html, plots)
# beside the record. Extra arguments go to `rig run`.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec target/release/rig run fixtures/scenarios/default.toml --review "$@"
