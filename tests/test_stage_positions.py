"""Positions at full precision (issue 16, item 2): the stage reading a frame is evaluated at.

GRBL moves in whole steps and reports MPos to 3 decimals. The journal keeps the commanded
position, the read-back and the stage reading used (`stage_mm`): the commanded position in whole
steps when the read-back agrees with it within its resolution, else the read-back. Calibration
and reconstruction use `stage_mm`.

`GrblLikeStage` stands in for real GRBL firmware here: its whole steps and 3-decimal read-back
are what the GRBL emulator (sim.grbl) does not do yet; the engine and the writer are real.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from zcam.config.profile import validate_profile
from zcam.config.sim import RenderSettings
from zcam.recon.masks import mask_from_settings
from zcam.rig.engine import Engine, RunState, StageSteps
from zcam.rig.plan import checked_plan
from zcam.rig.storage.runs import RunWriter, open_run
from zcam.rig.workflows.calibrate import calibrate
from zcam.rig.workflows.reconstruct import calibrated_geometry
from zcam.sim.render import Renderer, SensorGeometry
from zcam.sim.scenes import point_source

SHAPE = (4, 5)
STEPS_PER_MM = 800.0  # 200 steps × 16 microsteps per turn of a 4 mm lead: 1.25 µm a step


class GrblLikeStage:
    """Moves to the nearest whole step and reads back MPos to 3 decimals; the moves numbered in
    `off_by_steps` end that many steps off the target (a stalled or bumped axis)."""

    name = "GRBL-like stage"
    firmware = "Grbl 1.1h (in-test stand-in)"
    soft_limits_mm = (4.0, 11.0)

    def __init__(self, off_by_steps: dict[int, int] | None = None) -> None:
        self.true_mm = 0.0
        self.moves = 0
        self.off_by_steps = dict(off_by_steps or {})

    def move_to(self, position_mm: float, settle_s: float = 0.0) -> float:
        steps = round(position_mm * STEPS_PER_MM) + self.off_by_steps.get(self.moves, 0)
        self.moves += 1
        self.true_mm = steps / STEPS_PER_MM
        return round(self.true_mm, 3)

    def position(self) -> float:
        return round(self.true_mm, 3)

    def stop(self) -> None:
        pass


class PositionCamera:
    """Each frame holds the stage's true position in µm and a capture count (never stale)."""

    name = "position camera"
    shape = SHAPE
    dtype = np.dtype(np.uint32)

    def __init__(self, stage: GrblLikeStage) -> None:
        self.stage = stage
        self.frame_counter = 0
        self.live = True
        self._exposure = 0.0

    def exposure(self) -> float:
        return self._exposure

    def set_exposure(self, exposure_s: float) -> float:
        self._exposure = exposure_s
        return exposure_s

    def discard(self, n_frames: int) -> None:
        self.frame_counter += n_frames

    def capture(self, n_average: int = 1, raw: bool = False) -> np.ndarray:
        self.frame_counter += n_average
        frame = np.full(SHAPE, round(self.stage.true_mm * 1e6), dtype=np.uint32)
        frame[0, 0] = self.frame_counter
        return frame


def grbl_profile(steps_per_mm: float | None = STEPS_PER_MM, n_positions: int = 7, **sensor):
    stage = {"kind": "grbl", "soft_limits_mm": [4.0, 11.0]}
    if steps_per_mm is not None:
        stage["steps_per_mm"] = steps_per_mm
    return validate_profile(
        {
            "mask": {"kind": "mseq", "order": 6, "pitch_mm": 0.12},
            "sensor": {"shape": list(SHAPE), **sensor},
            "plan": {
                "gap_near_mm": 5.0,
                "gap_far_mm": 9.0,
                "n_positions": n_positions,
                "settle_s": 0.0,
            },
            "stage": stage,
            "sim": {"scene": {"kind": "points", "positions_mm": [[0.0, 0.0, 100.0]]}},
        }
    )


def test_the_commanded_whole_step_is_used_when_the_read_back_agrees():
    grbl = StageSteps.from_settings(grbl_profile(800.0).stage)
    # 7.1234 mm is 5698.72 steps: GRBL goes to step 5699 = 7.12375 mm and reports 7.124.
    assert grbl.stage_mm(7.1234, 7.124) == (pytest.approx(7.12375, abs=1e-12), "commanded")
    assert grbl.stage_mm(7.1234, 7.126) == (7.126, "readback")  # two steps off: not there
    assert StageSteps().stage_mm(7.1234, 7.124) == (7.124, "readback")  # steps unknown
    zaber_profile = validate_profile(
        {
            "geometry": {"gap_at_stage_zero_mm": 2.0},
            "stage": {
                "kind": "zaber",
                "soft_limits_mm": [4.0, 11.0],
                "microsteps_per_mm": 20997.375,
            },
        }
    )
    zaber = StageSteps.from_settings(zaber_profile.stage)
    target = 6.123456
    microsteps = round(target * 20997.375)
    readback = microsteps / 20997.375  # how the Zaber driver converts `pos`
    assert zaber.stage_mm(target, readback) == (readback, "commanded")
    assert zaber.stage_mm(target, (microsteps + 1) / 20997.375)[1] == "readback"


def test_the_journal_records_commanded_read_back_and_the_stage_reading_used(tmp_path):
    profile = grbl_profile()
    plan = checked_plan(profile)
    target_moves = [2 * k + 1 for k in range(len(plan.events))]  # approach, then target
    stalled = target_moves[4]
    stage = GrblLikeStage(off_by_steps={stalled: 3})
    writer = RunWriter.create(tmp_path / "run", profile, plan, SHAPE, np.uint32)
    engine = Engine(
        stage,
        PositionCamera(stage),
        writer,
        plan.events,
        steps=StageSteps.from_settings(profile.stage),
    )
    assert engine.run().state is RunState.COMPLETED
    writer.close()
    run = open_run(tmp_path / "run")
    frames = run.completed()
    true_mm = frames[:, 1, 1] / 1e6
    entries = run.frame_entries
    assert [e["commanded_mm"] for e in entries] == [e.target_mm for e in plan.frames]
    np.testing.assert_array_equal(run.readback_mm, np.round(true_mm, 3))
    stalled_frame = target_moves.index(stalled)
    assert [e["stage_from"] for e in entries] == [
        "readback" if k == stalled_frame else "commanded" for k in range(len(entries))
    ]
    exact = np.arange(len(entries)) != stalled_frame
    # Whole steps, exactly where the stage went; the read-back is up to 0.5 µm off.
    np.testing.assert_allclose(run.stage_mm[exact], true_mm[exact], rtol=0, atol=1e-12)
    assert np.max(np.abs(run.readback_mm - true_mm)) > 1e-4
    assert run.stage_mm[stalled_frame] == run.readback_mm[stalled_frame]


def test_a_journal_without_stage_readings_uses_the_read_back(tmp_path):
    """Runs written before the journal had `stage_mm` (and imported stacks) read as before."""
    profile = grbl_profile(n_positions=3)
    plan = checked_plan(profile)
    writer = RunWriter.create(tmp_path / "old", profile, plan, SHAPE, np.uint32)
    for k, event in enumerate(plan.events):
        frame = np.full(SHAPE, k, np.uint32)
        writer.write_frame(event, frame, {"readback_mm": round(event.target_mm, 3)})
    writer.save_record(status="completed")
    writer.close()
    run = open_run(tmp_path / "old")
    np.testing.assert_array_equal(run.stage_mm, run.readback_mm)


D0_MM, GAIN = 0.2, 1.004


def point_source_run(path, *, with_stage_mm: bool) -> np.ndarray:
    """Frames of the on-axis source at 100 mm, the stage at whole steps of 1.25 µm: true gap
    D0 + g·(step position). The noise (0.01 ADU, seeded) only keeps the open cells from piling
    up at one value, which would read as saturation. The journal's read-back has 3 decimals;
    `stage_mm` (when written) is the whole step. Returns the true stage positions."""
    profile = grbl_profile(n_positions=16, shape=[160, 160], pixel_pitch_mm=0.06, bit_depth=16)
    plan = checked_plan(profile)
    renderer = Renderer(
        mask_from_settings(profile.mask), SensorGeometry((160, 160), 0.06), RenderSettings()
    )
    writer = RunWriter.create(path, profile, plan, (160, 160), np.float32)
    rng = np.random.default_rng(0)
    true = []
    for event in plan.events:
        step_mm = round(event.target_mm * STEPS_PER_MM) / STEPS_PER_MM
        true.append(step_mm)
        clean = renderer.render(point_source(100.0), D0_MM + GAIN * step_mm, (0.3, -0.2))
        info = {"commanded_mm": event.target_mm, "readback_mm": round(step_mm, 3)}
        if with_stage_mm:
            info["stage_mm"] = step_mm
        frame = 100 + clean * (3000 / clean.max()) + rng.normal(0, 0.01, clean.shape)
        writer.write_frame(event, frame, info)
    writer.save_record(status="completed")
    writer.close()
    return np.array(true)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("positions")
    true = point_source_run(folder / "steps", with_stage_mm=True)
    point_source_run(folder / "readback", with_stage_mm=False)
    return folder, true


def test_calibration_and_reconstruction_use_the_stage_reading(runs):
    folder, true = runs
    run = open_run(folder / "steps")
    cal = calibrate(run, source_depth_mm=100.0, drift_degree=1)
    np.testing.assert_array_equal(cal.stage_mm, true)
    assert json.loads(json.dumps(cal.to_dict()))["positions"][3]["stage_mm"] == true[3]
    geometry = calibrated_geometry(run, cal)
    np.testing.assert_array_equal(geometry.gaps_mm, cal.gap_mm_at(true))


def test_whole_steps_make_the_gap_model_exact_where_the_read_back_cannot(runs):
    """With exact frames the gap model is as good as the positions: the read-back's 0.5 µm
    rounding shows, the whole steps do not."""
    folder, true = runs
    errors = {}
    for name in ("steps", "readback"):
        cal = calibrate(open_run(folder / name), source_depth_mm=100.0, drift_degree=1)
        errors[name] = np.max(np.abs(cal.gap_mm_at(true) - (D0_MM + GAIN * true)))
    print(f"\ngap model max error: {errors}")
    assert errors["steps"] < 2e-6 < 1e-5 < errors["readback"]


SIM_PROFILE = """
[mask]
kind = "mseq"
order = 6
pitch_mm = 0.12
[sensor]
pixel_pitch_mm = 0.06
shape = [48, 48]
[plan]
gap_near_mm = 5.0
gap_far_mm = 9.0
n_positions = 6
settle_s = 0.0
[stage]
kind = "grbl"
port = "sim"
soft_limits_mm = [4.0, 11.0]
steps_per_mm = 800.0
[camera]
kind = "sim"
[sim]
time_scale = 0.02
[sim.scene]
kind = "points"
positions_mm = [[0.0, 0.0, 100.0]]
"""


def test_an_acquisition_on_the_simulated_rig_journals_whole_steps(tmp_path):
    """`zcam acquire` wires the profile's steps per mm into the engine (real driver, GRBL
    emulator on a pty); every whole step it takes agrees with the 3-decimal read-back."""
    from zcam.rig import cli

    profile = tmp_path / "rig.toml"
    profile.write_text(SIM_PROFILE, encoding="utf-8")
    assert cli.main(["-q", "acquire", str(profile), "--out", str(tmp_path / "run")]) == 0
    run = open_run(tmp_path / "run")
    whole = [e for e in run.frame_entries if e["stage_from"] == "commanded"]
    assert len(whole) >= 3
    for entry in whole:
        assert entry["stage_mm"] * STEPS_PER_MM == pytest.approx(
            round(entry["commanded_mm"] * STEPS_PER_MM), abs=1e-9
        )
        assert abs(entry["stage_mm"] - entry["readback_mm"]) <= 0.0005 + 1e-9
    np.testing.assert_array_equal(run.stage_mm, [e["stage_mm"] for e in run.frame_entries])
