# Nightly acceptance runs, spread over machines: the paper's Table 1 sweep in shards
# (`rig sweep --shard K/N`), each suite folder on a machine of its own (the built-in
# vehicle needs nothing installed), then one job that merges the shards' tables and
# every run's JUnit. Every MCAP, report and table is kept as an artifact.
name: nightly

on:
  schedule:
    - cron: "17 2 * * *"
  workflow_dispatch:

permissions:
  contents: read

env:
  CARGO_TERM_COLOR: never

jobs:
  sweep:
    name: Table 1 sweep, shard ${{ matrix.shard }} of 4
    runs-on: ubuntu-24.04
    timeout-minutes: 120
    strategy:
      fail-fast: false
      matrix:
        shard: [1, 2, 3, 4]
    steps:
      - uses: actions/checkout@v4
      - name: Set up (Debian packages, .venv, release build)
        run: bash scripts/setup.sh
      - name: Sweep shard
        run: target/release/rig sweep fixtures/sweeps/paper-table-1.toml --jobs 2 --shard ${{ matrix.shard }}/4 --out out/sweep-shard-${{ matrix.shard }}
      - uses: actions/upload-artifact@v4
        if: always()
        with:
          name: sweep-shard-${{ matrix.shard }}
          path: out/sweep-shard-${{ matrix.shard }}
          if-no-files-found: error

  suites:
    name: Suite ${{ matrix.suite }}
    runs-on: ubuntu-24.04
    timeout-minutes: 90
    strategy:
      fail-fast: false
      matrix:
        suite: [scenarios, faults, bench]
    steps:
      - uses: actions/checkout@v4
      - name: Set up (Debian packages, .venv, release build)
        run: bash scripts/setup.sh
      - name: Run the suite
        run: target/release/rig run fixtures/${{ matrix.suite }} --jobs 2 --review --logs out/suite-${{ matrix.suite }} --junit out/suite-${{ matrix.suite }}/junit.xml
      - uses: actions/upload-artifact@v4
        if: always()
        with:
          name: suite-${{ matrix.suite }}
          path: out/suite-${{ matrix.suite }}
          if-no-files-found: error

  merge:
    name: Merge tables and JUnit
    needs: [sweep, suites]
    if: always()
    runs-on: ubuntu-24.04
    timeout-minutes: 60
    steps:
      - uses: actions/checkout@v4
      - name: Set up (Debian packages, .venv, release build)
        run: bash scripts/setup.sh
      - uses: actions/download-artifact@v4
        with:
          path: out
      - name: Merge the sweep's shards into one table
        run: target/release/rig sweep --merge out/sweep-shard-* --out out/merged/sweep > out/merged-table.md
      - name: One JUnit report of every run (a testcase per run and per step), from the records alone
        run: target/release/rig eval $(find out -name '*.mcap' -not -path 'out/merged/*') --junit out/merged/junit.xml > out/merged/eval.txt
      - uses: actions/upload-artifact@v4
        if: always()
        with:
          name: nightly-merged
          path: |
            out/merged
            out/merged-table.md
