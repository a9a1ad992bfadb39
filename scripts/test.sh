#!/usr/bin/env bash
# The whole test suite: Rust unit and integration tests, then the end-to-end tests that
# fly the real `rig` binary with stock MAVLink clients.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo test --workspace --release
# The criterion benchmarks, each run once as a test: a benchmark that no longer builds
# or panics is a rerun command in the README that does not work.
cargo test --workspace --release --bench '*'
.venv/bin/python -m pytest tests -v -rs
