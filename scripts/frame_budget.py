#!/usr/bin/env python3
"""The per-frame CPU budget of a scenario run, from a `perf` profile.

Runs `rig run SCENARIO` under `perf record` (Debian's linux-perf; software clock
sampling, so it works without hardware counters), sorts every sample by thread and
function into the parts of the closed loop, and prints a Markdown table of CPU
milliseconds per camera frame, and which thread (so which core, as the OS places
them) each part runs on.

    scripts/frame_budget.py [SCENARIO] [--rig target/release/rig]

Samples are sorted by the function they landed in (no call graphs: the release build
has no frame pointers), so a copy or a kernel call is counted where it ran, as "the
thread's memory and kernel" work.
"""
import argparse
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# (thread, part, test on (dso, symbol)), first match wins; threads by perf's `comm`.
PARTS = [
    ("camera", "render: ray maps (plane homographies)", lambda d, s: "maps::" in s),
    ("camera", "render: bilinear sampling and 2x upscale (camera::sample)", lambda d, s: "sample::" in s),
    ("camera", "render: OpenCV imgproc (none left in a frame; pyramids at start-up)", lambda d, s: "imgproc" in d),
    ("camera", "render: blur, lighting, noise", lambda d, s: "expose" in s),
    ("camera", "render: the rest (regions, pyramid level, OpenCV core)", lambda d, s: "Renderer::render" in s or "opencv_core" in d),
    ("camera", "JPEG for the record (every 10th frame)", lambda d, s: "jpeg" in d),
    ("camera", "building the renderer (once a run: rays, textures, noise)", lambda d, s: d == "rig" and any(k in s for k in ("Renderer::new", "Renderer::from_parts", "lens_rays", "noise_pattern", "ground_levels", "Iterator", "rand", "floor", "texture", "pyramid", "undistort", "Normal"))),
    ("camera", "the camera thread's memory and kernel work", lambda d, s: True),
    ("loop", "physics and flight stack", lambda d, s: any(k in s for k in ("rig::vehicle", "rig::world", "rig::sensors", "nalgebra"))),
    ("loop", "MCAP write (JSON, zstd)", lambda d, s: any(k in s.lower() for k in ("zstd", "serde_json", "mcap", "rig::record", "base64"))),
    ("loop", "MAVLink (encode, decode, route)", lambda d, s: any(k in s for k in ("mavlink", "rig::link", "codec"))),
    ("loop", "frame stream and sockets (copies, kernel)", lambda d, s: "kernel" in d or "memmove" in s or "memcpy" in s),
    ("loop", "the loop's other work (tokio, barrier, truth)", lambda d, s: True),
    ("agent", "start-up (dynamic linking of OpenCV's libraries)", lambda d, s: "ld-linux" in d or s.startswith("_dl_") or "do_lookup" in s),
    ("agent", "detection (AprilTag)", lambda d, s: d == "agent" and any(k in s for k in ("unionfind", "gradient_clusters", "quad", "threshold", "decimate", "fit_", "ptsort", "connected_components", "apriltag", "image_u8", "zarray", "zmaxheap", "g2d", "homography", "matd", "detect"))),
    ("agent", "pose (PnP, OpenCV calib3d)", lambda d, s: "calib3d" in d or "pose" in s or "pnp" in s.lower()),
    ("agent", "frames in, MAVLink out (copies, kernel)", lambda d, s: "kernel" in d or "memmove" in s or "memcpy" in s or "memset" in s),
    ("agent", "estimator, mission, the rest", lambda d, s: True),
]
THREADS = {
    "camera": "the rig's camera thread",
    "loop": "the rig's flight loop (tokio workers, main thread)",
    "agent": "the agent process",
}


def thread_of(comm):
    if comm.startswith("camera"):
        return "camera"
    if comm.startswith("agent"):
        return "agent"
    if comm.startswith(("tokio", "rig")):
        return "loop"
    return None


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default=str(ROOT / "fixtures/scenarios/default.toml"))
    parser.add_argument("--rig", default=str(ROOT / "target/release/rig"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "perf.data"
        run = subprocess.run(["perf", "record", "-F", "999", "-o", str(data), "--", args.rig, "run", args.scenario, "--logs", tmp, "--json"], capture_output=True, text=True)
        if run.returncode not in (0, 1):
            sys.exit(f"perf record / rig run failed ({run.returncode}): {run.stderr[-2000:]}")
        metrics = json.loads(run.stdout)[0]["metrics"]
        report = subprocess.run(["perf", "report", "-i", str(data), "--no-children", "--sort", "comm,dso,sym", "-g", "none", "--stdio", "-n", "-t", ";", "--percent-limit", "0"], capture_output=True, text=True, check=True).stdout
    # Sampling at 999 Hz of CPU time: a sample is about 1 ms of one core's time.
    ms_of = {}
    for line in report.splitlines():
        if line.startswith("#") or line.count(";") < 4:
            continue
        _, count, comm, dso, sym = (f.strip() for f in line.split(";", 4))
        thread = thread_of(comm)
        if thread is None:
            continue
        sym = re.sub(r"^\[[.k]\]\s*", "", sym)
        dso = "kernel" if dso.startswith("[kernel") else dso
        part = next(p for t, p, test in PARTS if t == thread and test(dso, sym))
        ms_of[(thread, part)] = ms_of.get((thread, part), 0.0) + int(count) * 1000.0 / 999.0
    frames = metrics["frames"]
    total = sum(ms_of.values())
    print(f"scenario: {Path(args.scenario).name}: {frames} frames, {metrics['duration_s']:.1f} simulated s, {total / 1000:.2f} CPU s in all")
    print()
    print("| thread | part | CPU ms per frame | share |")
    print("|---|---|---|---|")
    for thread, label in THREADS.items():
        for t, part, _ in PARTS:
            if t == thread and (thread, part) in ms_of:
                ms = ms_of[(thread, part)]
                print(f"| {label} | {part} | {ms / frames:.2f} | {100 * ms / total:.1f}% |")
        ms = sum(v for (t, _), v in ms_of.items() if t == thread)
        print(f"| {label} | **all of it** | **{ms / frames:.2f}** | {100 * ms / total:.1f}% |")


if __name__ == "__main__":
    main()
