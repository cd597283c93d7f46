"""Acquisition overhead on the simulated rig at time_scale 1 (issue 4, "Performance").

A 64-position stack (the bundled `sim` profile) with GRBL speeds of a leadscrew z-stage
(600 mm/min, 50 mm/s²) and 5 ms exposures is acquired through the real driver, the emulator and
the virtual camera. The default scene is one point source, cheap to render, so the figures
describe the rig software rather than the renderer (`--scene profile` renders the profile's
spheres). Printed:

- total: from the first event to the last journal line (engine ACQUIRING → FINISHING);
- physical minimum: Σ trapezoidal move times of every commanded move (from the position after
  homing) + Σ settle times + Σ exposures (rig.plan.estimate_duration_s);
- render: time inside the virtual camera's capture minus the exposure it sleeps (simulator
  cost a real camera would not have), measured around each capture;
- ratio (total − render) / minimum (target ≤ 1.05) and software overhead per frame,
  (total − render − minimum) / N (target ≤ 5 ms).

With `--sink`, a frame sink (rig.engine) that reads every pixel of every frame (its mean) is
attached, on the frame writer's thread: the figures then include what a sink costs the run.

    .venv/bin/python benchmarks/acquire.py [--scene points|profile] [--positions 64] [--sink]
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
import time
from pathlib import Path

from zcam.config.profile import load_profile, validate_profile
from zcam.rig.devices.simulated import open_sim_rig
from zcam.rig.engine import RunState, RunStatus
from zcam.rig.plan import checked_plan, estimate_duration_s, stage_move_time
from zcam.rig.workflows.acquire import run_acquisition


def _profile(scene: str, positions: int):
    data = load_profile("sim").model_dump(mode="json", exclude_none=True)
    data["sim"]["time_scale"] = 1.0
    data["stage"].update(max_speed_mm_s=10.0, accel_mm_s2=50.0)
    data["plan"].update(n_positions=positions, exposure_s=0.005)
    if scene == "points":
        data["sim"]["scene"] = {"kind": "points", "positions_mm": [[0.3, -0.2, 40.0]]}
    return validate_profile(data)


class MeanSink:
    """A frame sink that reads every pixel (the frame's mean) and counts the frames."""

    def __init__(self) -> None:
        self.means: list[float] = []

    def frame(self, event, frame, metadata) -> None:
        self.means.append(float(frame.mean()))

    def finished(self, status: RunStatus) -> None:
        pass


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", choices=["points", "profile"], default="points")
    parser.add_argument("--positions", type=int, default=64)
    parser.add_argument("--sink", action="store_true", help="attach a frame sink")
    args = parser.parse_args()
    profile = _profile(args.scene, args.positions)
    measured = {"render_s": 0.0, "start_mm": 0.0, "captures": 0}
    marks: dict[RunState, float] = {}

    @contextlib.contextmanager
    def timed_devices(profile, home):
        with open_sim_rig(profile) as rig:
            rig.start(home)
            measured["start_mm"] = rig.stage.position()
            capture = rig.camera.capture

            def timed_capture(n_average=1, raw=False):
                t0 = time.perf_counter()
                frame = capture(n_average, raw)
                spent = time.perf_counter() - t0
                measured["render_s"] += spent - rig.camera.exposure() * n_average
                measured["captures"] += 1
                return frame

            rig.camera.capture = timed_capture
            yield rig

    def mark(status):
        marks.setdefault(status.state, time.perf_counter())

    with tempfile.TemporaryDirectory() as folder:
        t0 = time.perf_counter()
        sink = MeanSink()
        status = run_acquisition(
            profile,
            Path(folder) / "run",
            devices=timed_devices,
            callbacks=(mark,),
            sinks=(sink,) if args.sink else (),
        )
        wall_s = time.perf_counter() - t0
    if status.state is not RunState.COMPLETED:
        raise SystemExit(f"run did not complete: {status.message}")
    events = checked_plan(profile).events
    total_s = marks[RunState.FINISHING] - marks[RunState.ACQUIRING]
    minimum_s = estimate_duration_s(
        events, stage_move_time(profile), profile.camera.discard_frames, measured["start_mm"]
    )
    render_s = measured["render_s"]
    n = len(events)
    told = f", a sink told of {len(sink.means)}" if args.sink else ""
    print(
        f"frames:                    {n} ({args.scene} scene, {measured['captures']} captures{told})"
    )
    print(f"wall (setup, homing, run): {wall_s:.3f} s")
    print(f"total:                     {total_s:.3f} s")
    print(f"physical minimum:          {minimum_s:.3f} s")
    print(f"render (virtual camera):   {render_s:.3f} s")
    print(f"ratio (total-render)/min:  {(total_s - render_s) / minimum_s:.4f}  (target <= 1.05)")
    print(
        f"overhead per frame:        {(total_s - render_s - minimum_s) / n * 1e3:.2f} ms  "
        "(target <= 5 ms)"
    )


if __name__ == "__main__":
    main()
