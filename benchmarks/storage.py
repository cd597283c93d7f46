"""Cost of the integrity checks: committing a frame, reading a run verified, the read watchdog.

Printed, for frames of `--shape` (default 2048 × 2048 uint16, a bench camera) in a temporary
folder on the file system of `--dir` (default: the system's temporary folder):

- commit: `RunWriter.write_frame` per frame (frame check, saturation count, chunk written and
  fsync'd beneath the run folder without following links, journal line appended whole and
  fsync'd), and the part of it the checks take (check_frame + saturated_pixels);
- verified read: `open_run(...).verified()` (every chunk read and checked against its sha256,
  planned frames counted), in MB/s, against a plain read of the same chunk files;
- watchdog: the time `ReadWatchdog.read` adds to a backend read that returns at once.

    .venv/bin/python benchmarks/storage.py [--frames 16] [--shape 2048 2048] [--dir /tmp]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from zcam.config.profile import validate_profile
from zcam.rig.devices.opencv_camera import ReadWatchdog
from zcam.rig.plan import checked_plan
from zcam.rig.storage.runs import RunWriter, check_frame, open_run, saturated_pixels


def _profile(n_frames: int, shape: tuple[int, int]):
    return validate_profile(
        {
            "sensor": {"shape": list(shape)},
            "plan": {"gap_near_mm": 5.0, "gap_far_mm": 10.0, "n_positions": n_frames},
            "stage": {"kind": "grbl", "soft_limits_mm": [4.0, 11.0]},
        }
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--shape", type=int, nargs=2, default=[2048, 2048])
    parser.add_argument("--dir", type=Path, default=None)
    args = parser.parse_args()
    shape = (args.shape[0], args.shape[1])
    profile = _profile(args.frames, shape)
    plan = checked_plan(profile)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 4096, shape, dtype=np.uint16) for _ in range(args.frames)]
    megabytes = frames[0].nbytes * args.frames / 1e6
    with tempfile.TemporaryDirectory(dir=args.dir) as folder:
        run_dir = Path(folder) / "run"
        writer = RunWriter.create(run_dir, profile, plan, shape, np.uint16)
        start = time.perf_counter()
        for event, frame in zip(plan.frames, frames, strict=True):
            writer.write_frame(event, frame, {"readback_mm": event.target_mm})
        commit_s = (time.perf_counter() - start) / args.frames
        writer.end_session("completed")
        writer.close()
        start = time.perf_counter()
        for frame in frames:
            saturated_pixels(check_frame(frame, shape, np.dtype(np.uint16), "bench"), 4095.0)
        checks_s = (time.perf_counter() - start) / args.frames
        start = time.perf_counter()
        open_run(run_dir).verified()
        verified_s = time.perf_counter() - start
        start = time.perf_counter()
        for k in range(args.frames):
            (run_dir / "frames.zarr" / "0" / "c" / str(k) / "0" / "0").read_bytes()
        plain_s = time.perf_counter() - start
    watchdog = ReadWatchdog(lambda: (True, frames[0]), "bench")
    reads = 2000
    start = time.perf_counter()
    for _ in range(reads):
        watchdog.read(1.0)
    watchdog_s = (time.perf_counter() - start) / reads
    watchdog.close(1.0)
    print(f"{args.frames} frames of {shape[0]}×{shape[1]} uint16 ({megabytes:.0f} MB)")
    print(f"commit per frame: {commit_s * 1e3:.1f} ms, of which checks {checks_s * 1e3:.2f} ms")
    print(
        f"verified read: {megabytes / verified_s:.0f} MB/s "
        f"(plain read of the chunk files: {megabytes / plain_s:.0f} MB/s)"
    )
    print(f"watchdog per read: {watchdog_s * 1e6:.0f} µs")


if __name__ == "__main__":
    main()
