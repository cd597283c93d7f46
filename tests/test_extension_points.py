"""The extension points, as a new developer meets them: a third stage backend, a third camera and
a third solver, each registered by this module alone (no file outside it is edited), run where
zcam's own run.

- A loopback stage: its settings model and `StageBackend` entry (no serial port, software
  only), and its driver, a `StageBase` that implements only `_do_*` (its carriage moves in small
  steps, so a stop can catch a move). It passes the first tier of the stage contract, is refused
  outside its soft limits and unhomed by the base class's rules it never wrote, and `zcam
  acquire` runs the plan of a profile naming it, with the virtual camera rendering at its
  read-back.
- A loopback camera: its settings model and `CameraBackend` entry, and a `CameraBase` driver;
  it passes both tiers of the camera contract (it injects every fault).
- A solver: Tikhonov by Barzilai–Borwein gradient steps, a `Method` whose step is all it
  writes (the loop, history and stopping rule are `recon.solvers.run`'s), and its `SolverSpec`
  (default λ_rel, memory model, setup cost) given to `recon.registry.register_solver`. On a run
  of three points that `zcam acquire` takes on the loopback stage with the virtual camera, it
  reaches, through `zcam.reconstruct`, the minimiser that scipy's LSQR finds on the same
  operator (and the λ from scipy's ‖A‖), and localizes the simulator's points; `zcam
  reconstruct --solver bb-tikhonov` gives the same volume, and its `--dry-run` estimate holds
  what tracemalloc sees the solver allocate.
- An unknown stage kind, or solver name, is refused in one line listing the registered ones;
  each registration is removed again when its test ends.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import pytest
import scipy.sparse.linalg

from zcam.config.base import PositiveSeconds
from zcam.config.camera import CAMERA_BACKENDS, CameraBackend, CameraBlock, register_camera
from zcam.config.errors import InputError
from zcam.config.optics import GeometrySettings, SensorSettings
from zcam.config.profile import ProfileError, load_profile, validate_profile
from zcam.config.recon import ReconOptions
from zcam.config.stage import STAGE_BACKENDS, StageBackend, StageBlock, register_stage
from zcam.recon.evaluate import locate_points
from zcam.recon.operator import DTYPE, LinearOperator, checked
from zcam.recon.reconstruct import problem_from_plan
from zcam.recon.registry import register_solver, solver_choices, unregister_solver
from zcam.recon.solvers import (
    Callback,
    Method,
    SolverMemory,
    SolverResult,
    SolverSpec,
    StepReport,
    run,
)
from zcam.rig.cli import main
from zcam.rig.devices.camera import CameraBase, FrameFormat, Grab
from zcam.rig.devices.contract import Tier, run_checks
from zcam.rig.devices.contract import camera as camera_contract
from zcam.rig.devices.contract import stage as stage_contract
from zcam.rig.devices.factory import open_camera, open_stage
from zcam.rig.devices.stage import Reached, StageBase
from zcam.rig.errors import InvalidFrame, StageLimit, StageNotHomed
from zcam.rig.storage.runs import open_run
from zcam.rig.workflows.reconstruct import load_frames, prepare, reconstruct

# -- a third stage backend ---------------------------------------------------------------------

STEP_MM = 0.01
"""How far the loopback carriage goes per step of a move."""


class LoopbackStage(StageBlock):
    """The loopback stage's block: every key a stage block has, and its kind."""

    kind: Literal["loopback"] = "loopback"


class LoopbackDriver(StageBase):
    """Its driver: only its "wire protocol" (a carriage in memory); every rule is the base's."""

    moves: ClassVar[list[float]] = []  # every target it was sent, in order

    def __init__(self, settings: LoopbackStage, geometry: GeometrySettings | None = None) -> None:
        super().__init__(settings, "loopback", geometry)
        self.carriage_mm = settings.home_reading_mm + 1.0  # powers up beyond home, unhomed
        self.open = False
        self.at_rest = threading.Event()
        self.at_rest.set()

    @property
    def firmware(self) -> str:
        return "loopback 1.0"

    def _do_connect(self) -> None:
        self.open = True

    def _do_close(self) -> None:
        self.open = False

    def _do_position(self) -> float:
        return self.carriage_mm

    def _do_move_to(self, target_mm: float) -> Reached:
        LoopbackDriver.moves.append(target_mm)
        self.at_rest.clear()
        try:
            while abs(target_mm - self.carriage_mm) > STEP_MM:
                self._check_stop("move")  # a stop ends the move between two steps
                self.carriage_mm += math.copysign(STEP_MM, target_mm - self.carriage_mm)
                self._stop_requested.wait(0.0005)
            self.carriage_mm = target_mm
        finally:
            self.at_rest.set()
        return Reached(self.carriage_mm)

    def _do_home(self) -> Reached:
        self.carriage_mm = self.settings.home_reading_mm
        return Reached(self.carriage_mm)

    def _do_stop(self) -> None:
        self.at_rest.wait()  # a stop returns once the carriage is at rest


STAGE = StageBackend(
    "loopback", LoopbackStage, f"{__name__}:LoopbackDriver", serial=False, simulated=True
)

# -- a third camera backend --------------------------------------------------------------------

SHAPE = (48, 64)


class LoopCamera(CameraBlock):
    """The loopback camera's block."""

    kind: Literal["loopcam"] = "loopcam"
    frame_timeout_s: PositiveSeconds = 0.5
    discard_frames: int = 0


class LoopCameraDriver(CameraBase):
    """Its driver: only the `_do_*` methods; the frame rules are the base class's."""

    def __init__(self, settings: LoopCamera, sensor: SensorSettings) -> None:
        super().__init__("loopcam", settings.frame_timeout_s)
        self.sensor = sensor
        self.frame_id = 0
        self.fault: camera_contract.Fault | None = None

    def _do_open(self) -> FrameFormat:
        self.frame_id = 0
        return FrameFormat(tuple(self.sensor.shape), np.dtype(np.uint16), self.sensor.bit_depth)

    def _do_close(self) -> None:
        self.fault = None

    def _do_grab(self, timeout_s: float) -> Grab | None:
        fault, self.fault = self.fault, None
        Fault = camera_contract.Fault
        if fault is Fault.DROPPED:
            return None
        if fault is Fault.FAILED:
            raise InvalidFrame(self.name, "capture", detail="the loopback's buffer failed")
        if fault is not Fault.STALE:
            self.frame_id += 1
        rows, columns = self.sensor.shape
        shape = (rows - 1, columns) if fault is Fault.RESHAPED else (rows, columns)
        full = 2**self.sensor.bit_depth
        value = full if fault is Fault.OVERFLOW else self.frame_id % full
        return Grab(np.full(shape, value, np.uint16), self.frame_id)

    def _do_set_exposure(self, exposure_s: float) -> float:
        return exposure_s

    def _do_set_gain(self, gain: float) -> float:
        return gain


CAMERA = CameraBackend("loopcam", LoopCamera, f"{__name__}:LoopCameraDriver")


@pytest.fixture(autouse=True)
def registered() -> Iterator[None]:
    """The two backends and the solver (defined at the end), registered for each test and
    removed after it."""
    register_stage(STAGE)
    register_camera(CAMERA)
    register_solver(SOLVER)
    LoopbackDriver.moves = []
    try:
        yield
    finally:
        STAGE_BACKENDS.unregister(STAGE.kind)
        CAMERA_BACKENDS.unregister(CAMERA.kind)
        unregister_solver(SOLVER.name)


def _profile_data() -> dict:
    """The bundled simulated rig, with the loopback stage in place of its GRBL one."""
    data = load_profile("sim").model_dump(mode="json")
    sim_stage = data["stage"]
    keys = ("soft_limits_mm", "home_direction", "home_position_mm", "max_speed_mm_s")
    data["stage"] = {"kind": "loopback", **{key: sim_stage[key] for key in keys}}
    return data


def _subject(**settings: float) -> stage_contract.StageSubject:
    profile = validate_profile(_profile_data())
    block = profile.stage.model_copy(update=settings)

    def make() -> stage_contract.StageRig:
        stage = open_stage(block)
        assert isinstance(stage, LoopbackDriver)
        return stage_contract.StageRig(stage, carriage_mm=lambda: stage.carriage_mm)

    return stage_contract.StageSubject(make, block, catchable=True)


def test_the_loopback_stage_passes_the_first_tier_of_the_stage_contract() -> None:
    outcomes = run_checks(stage_contract.CHECKS, _subject(), tiers=(Tier.BASIC,))
    assert {o.check for o in outcomes} == {c.name for c in stage_contract.BASIC_CHECKS}
    assert [o for o in outcomes if o.passed is False] == []
    skipped = {o.check: o.detail for o in outcomes if o.passed is None}
    assert skipped == {"capabilities": "the loopback backend declares no optional operation"}


def test_the_base_class_keeps_rules_the_loopback_driver_never_wrote() -> None:
    profile = validate_profile(_profile_data())
    with open_stage(profile) as stage:
        assert isinstance(stage, LoopbackDriver) and stage.geometry == profile.geometry
        with pytest.raises(StageNotHomed, match="home"):
            stage.move_to(7.0)
        stage.home()
        low, high = profile.stage.soft_limits_mm
        for target_mm in (low - 0.001, high + 0.001, math.nan):
            with pytest.raises(StageLimit):
                stage.move_to(target_mm)
        assert LoopbackDriver.moves == []  # nothing reached the driver
        assert stage.move_to(7.0) == 7.0 and stage.reference == "homed"
    near = GeometrySettings(gap_at_stage_zero_mm=profile.geometry.gap_at_stage_zero_mm)
    safe_mm = near.gap_mm(7.0) + 0.1  # a safe gap that 7.0 mm would not keep
    tight = near.model_copy(update={"min_safe_gap_mm": safe_mm})
    driver = LoopbackDriver(profile.stage, geometry=tight)
    driver.connect()
    driver.home()
    with pytest.raises(StageLimit, match=r"below geometry\.min_safe_gap_mm"):
        driver.move_to(7.0)


def test_zcam_acquire_runs_a_plan_on_the_loopback_stage_with_the_virtual_camera(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    profile_path = tmp_path / "loopback.toml"
    from zcam.config import toml_text

    profile_path.write_text(toml_text.dumps(_profile_data()), encoding="utf-8")
    profile = load_profile(profile_path)
    run_dir = tmp_path / "run"
    assert main(["acquire", str(profile_path), "--out", str(run_dir)]) == 1  # not homed
    assert "add --home" in capsys.readouterr().err and not run_dir.exists()
    assert main(["-q", "acquire", str(profile_path), "--out", str(run_dir), "--home"]) == 0
    run = open_run(run_dir)
    from zcam.rig.plan import checked_plan

    plan = checked_plan(profile)
    assert run.status == "completed" and run.verify() == []
    assert LoopbackDriver.moves == [p for e in plan.events for p in (e.approach_mm, e.target_mm)]
    frames = [e for e in plan.events if e.kind == "frame"]
    np.testing.assert_array_equal(run.readback_mm, [e.target_mm for e in frames])
    journal = {entry["index"]: entry for entry in run.journal if entry["kind"] == "frame"}
    assert {entry["stage_from"] for entry in journal.values()} == {"readback"}  # no step grid
    stack = np.asarray(run.frames[:], dtype=np.float64)
    means = stack.reshape(len(stack), -1).mean(axis=1)
    assert np.all(np.diff(means) != 0)  # each gap renders its own frame
    truth = json.loads((run_dir / "truth.json").read_text(encoding="utf-8"))
    assert truth


def test_the_loopback_camera_passes_the_camera_contract() -> None:
    profile = validate_profile(
        {"sensor": {"shape": list(SHAPE), "bit_depth": 10}, "camera": {"kind": "loopcam"}}
    )

    def make() -> LoopCameraDriver:
        camera = open_camera(profile)
        assert isinstance(camera, LoopCameraDriver)
        return camera

    def inject(fault: camera_contract.Fault) -> camera_contract.Injection:
        camera = make()

        def arm() -> None:
            camera.fault = fault

        return camera, arm

    subject = camera_contract.CameraSubject(make, 0.01, inject, 0.5)
    outcomes = run_checks(camera_contract.CHECKS, subject, tiers=(Tier.BASIC, Tier.FAULTS))
    assert {o.check for o in outcomes} == {c.name for c in camera_contract.CHECKS}
    assert [o for o in outcomes if not o.passed and o.check != "reports"] == []


def test_an_unknown_stage_kind_is_refused_listing_the_registered_ones() -> None:
    with pytest.raises(ProfileError) as caught:
        validate_profile({"stage": {"kind": "marlin"}}, source="rig.toml")
    assert caught.value.lines == [
        "rig.toml: stage.kind: expected one of 'grbl', 'loopback', 'micromanager', 'zaber', got "
        "'marlin'"
    ]
    STAGE_BACKENDS.unregister(STAGE.kind)
    with pytest.raises(ProfileError, match="expected one of 'grbl', 'micromanager', 'zaber', got"):
        validate_profile(_profile_data())


# -- a third solver ----------------------------------------------------------------------------

# The problem every solver minimises (recon.solvers), here Tikhonov's: ½‖A t − i‖² + ½λ‖t‖² with
# λ = lambda_rel·‖A‖², by gradient steps of Barzilai and Borwein's length (IMA J. Numer. Anal.
# 1988): t ← t − α g, α = sᵀs / sᵀy from the last step s and change of gradient y. On a strictly
# convex quadratic (here κ ≤ 1 + 1/lambda_rel) it converges R-linearly with no line search
# (Dai & Liao 2002).


class BarzilaiBorwein(Method):
    """The solver's state and step; the loop (history, tol, callback, progress) is `run`'s."""

    name = "bb-tikhonov"

    def __init__(self, op: LinearOperator, data: np.ndarray, lambda_rel: float) -> None:
        self.op, self.data, self.lambda_rel = op, data, lambda_rel
        self.data_norm = float(np.linalg.norm(data))

    def setup(self) -> None:
        op = self.op
        norm_sq = op.lipschitz()  # ‖A‖², the power iteration's
        self.lambda_abs = self.lambda_rel * norm_sq
        self.alpha = 1.0 / (norm_sq + self.lambda_abs)
        self.t = np.zeros(op.input_shape, dtype=DTYPE)
        self.gradient = op.adjoint(self.data)
        self.gradient *= -1.0  # at t = 0: Aᵀ(A t − i) + λ t = −Aᵀ i
        self.previous = np.empty_like(self.t)
        self.step_ = np.empty_like(self.t)
        self.work = np.empty_like(self.t)
        self.misfit = np.empty(op.output_shape, dtype=DTYPE)

    @property
    def volume(self) -> np.ndarray:
        return self.t

    def step(self) -> StepReport:
        np.multiply(self.gradient, -self.alpha, out=self.step_)
        self.t += self.step_
        self.op.forward(self.t, out=self.misfit)
        self.misfit -= self.data
        self.gradient, self.previous = self.previous, self.gradient
        self.op.adjoint(self.misfit, out=self.gradient)
        np.multiply(self.t, self.lambda_abs, out=self.work)
        self.gradient += self.work
        np.subtract(self.gradient, self.previous, out=self.work)
        curvature = float(np.vdot(self.step_, self.work))
        step_sq = float(np.vdot(self.step_, self.step_))
        if curvature > 0.0:
            self.alpha = step_sq / curvature
        misfit_sq = float(np.vdot(self.misfit, self.misfit))
        objective = 0.5 * misfit_sq + 0.5 * self.lambda_abs * float(np.vdot(self.t, self.t))
        volume_norm = float(np.linalg.norm(self.t))
        return StepReport(
            objective,
            math.sqrt(misfit_sq) / self.data_norm,
            math.sqrt(step_sq) / volume_norm if volume_norm else math.inf,
        )


def bb_tikhonov(
    op: LinearOperator,
    data: np.ndarray,
    *,
    lambda_rel: float,
    max_iterations: int,
    tol: float,
    callback: Callback | None = None,
    progress: bool | None = None,
) -> SolverResult:
    """`SOLVER`'s entry point, as `recon.solvers.tikhonov`'s."""
    data = checked("bb-tikhonov", "data", data, op.output_shape)
    method = BarzilaiBorwein(op, data, lambda_rel)
    return run(method, max_iterations=max_iterations, tol=tol, callback=callback, progress=progress)


SOLVER = SolverSpec(
    name="bb-tikhonov",
    solve=bb_tikhonov,
    summary="Tikhonov (½‖t‖²) by Barzilai–Borwein gradient steps, no constraint",
    default_lambda_rel=0.003,
    # t, its gradient and the previous one, the step, a work array; the top eigenvector the
    # power iteration leaves on the operator; the result's copy. The misfit; the data's check.
    memory=SolverMemory(scene=7, data=1),
    setup_pairs=7,  # the power iteration (as Tikhonov's CG) and the first adjoint
)
POINTS_MM = [[0.2, -0.1, 12.0], [-0.3, 0.2, 16.0], [0.1, 0.3, 20.0]]


@pytest.fixture(scope="module")
def points_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Three points, acquired by `zcam acquire` on the loopback stage with the virtual camera
    (an mseq-2-5 mask of 0.08 mm onto 48 × 64 pixels of 0.05 mm at 12 gaps, the stage exact),
    and its ideal calibration."""
    folder = tmp_path_factory.mktemp("points")
    data = _profile_data()
    data["mask"] = {"kind": "mseq", "order": 5, "pitch_mm": 0.08}
    data["sensor"] = {"pixel_pitch_mm": 0.05, "shape": [48, 64], "bit_depth": 12}
    data["plan"]["n_positions"] = 12
    data["sim"].pop("truth")
    data["sim"]["scene"] = {"kind": "points", "positions_mm": POINTS_MM}
    data["recon"].update(depth_near_mm=10.0, depth_far_mm=25.0, scene_margin=0)
    from zcam.config import toml_text

    (folder / "points.toml").write_text(toml_text.dumps(data), encoding="utf-8")
    run, calibration = folder / "run", folder / "calibration.json"
    register_stage(STAGE)  # as the autouse fixture does, for this module-wide run
    try:
        assert (
            main(["-q", "acquire", str(folder / "points.toml"), "--out", str(run), "--home"]) == 0
        )
        assert main(["-q", "calibrate", str(run), "--ideal", "--out", str(calibration)]) == 0
    finally:
        STAGE_BACKENDS.unregister(STAGE.kind)
    return run, calibration


def _scipy(op: LinearOperator) -> scipy.sparse.linalg.LinearOperator:
    """The operator as scipy's (float64, flattened), for its own solvers."""

    def forward(values: np.ndarray) -> np.ndarray:
        return op.forward(values.reshape(op.input_shape).astype(DTYPE)).ravel().astype(float)

    def adjoint(values: np.ndarray) -> np.ndarray:
        return op.adjoint(values.reshape(op.output_shape).astype(DTYPE)).ravel().astype(float)

    shape = (math.prod(op.output_shape), math.prod(op.input_shape))
    return scipy.sparse.linalg.LinearOperator(shape, forward, adjoint, dtype=float)


def test_the_third_solver_reaches_the_minimum_scipy_finds_through_the_api(
    points_run: tuple[Path, Path],
) -> None:
    """Against scipy: ‖A‖ by ARPACK (svds), and the minimiser by LSQR, damped by √λ, on the
    same operator and data; and against the simulator's points."""
    run, calibration = points_run
    result = reconstruct(run, calibration, solver=SOLVER.name, iterations=60, progress=False)
    summary = result.summary
    assert (summary["solver"], summary["lambda_rel"]) == (SOLVER.name, SOLVER.default_lambda_rel)
    assert summary["iterations"] <= 60  # or sooner, once the objective stops changing (tol 0)
    setup = prepare(run, calibration, ReconOptions(solver=SOLVER.name))
    problem = problem_from_plan(load_frames(setup), setup.geometry, setup.mask, setup.plan)
    matrix = _scipy(problem.operator)
    norm = scipy.sparse.linalg.svds(matrix, k=1, return_singular_vectors=False)[0]
    lambda_abs = SOLVER.default_lambda_rel * float(norm) ** 2
    assert summary["lambda_abs"] == pytest.approx(lambda_abs, rel=1e-3)
    data = problem.data.ravel().astype(float)
    minimiser = scipy.sparse.linalg.lsqr(
        matrix, data, damp=math.sqrt(lambda_abs), atol=1e-10, btol=1e-10
    )[0]
    misfit = matrix.matvec(minimiser) - data
    minimum = 0.5 * misfit @ misfit + 0.5 * lambda_abs * minimiser @ minimiser
    assert summary["history"]["objective"][-1] == pytest.approx(minimum, rel=1e-4)
    found = result.model_volume.ravel()
    assert np.linalg.norm(found - minimiser) <= 1e-3 * np.linalg.norm(minimiser)
    assert result.truth_mm is not None
    reports = locate_points(result.model_volume, result.scene_grid, result.truth_mm)
    assert all(report.within(lateral_voxels=1, axial_voxels=2) for report in reports)


def test_zcam_reconstruct_runs_the_third_solver_with_its_estimate(
    points_run: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--solver bb-tikhonov`: the volume the API makes, and a `--dry-run` estimate whose share
    for the solver (against a twin declaring nothing) holds what tracemalloc sees it allocate."""
    import dataclasses
    import tracemalloc

    run, calibration = points_run
    argv = ["-q", "reconstruct", str(run), "--calibration", str(calibration)]
    out = tmp_path / "volume"
    assert main([*argv, "--solver", SOLVER.name, "--iters", "60", "--out", str(out)]) == 0
    capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["solver"] == SOLVER.name and summary["stop_reason"] in (
        "tolerance",
        "max_iterations",
    )
    api = reconstruct(run, calibration, solver=SOLVER.name, iterations=60, progress=False)
    from zcam.rig.storage.volumes import open_volume

    np.testing.assert_allclose(open_volume(out).model_volume, api.model_volume, rtol=1e-5)

    wide = ["--scene-margin", "40", "--iters", "3", "--dry-run", "--json"]
    assert main([*argv, "--solver", SOLVER.name, *wide]) == 0
    estimate = json.loads(capsys.readouterr().out)["estimate"]
    assert estimate["iterations"] == 3
    twin = dataclasses.replace(SOLVER, name="bb-nothing", memory=SolverMemory(scene=0, data=0))
    register_solver(twin)
    try:
        assert main([*argv, "--solver", twin.name, *wide]) == 0
    finally:
        unregister_solver(twin.name)
    baseline = json.loads(capsys.readouterr().out)["estimate"]
    modeled = estimate["phases_bytes"]["solve"] - baseline["phases_bytes"]["solve"]
    setup = prepare(run, calibration, ReconOptions(solver=SOLVER.name, scene_margin=40))
    problem = problem_from_plan(load_frames(setup), setup.geometry, setup.mask, setup.plan)
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        SOLVER.solve(problem.operator, problem.data, lambda_rel=0.003, max_iterations=3, tol=0.0)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    measured = peak - before
    assert 0.8 * modeled <= measured <= 1.1 * modeled + 2**18, (measured, modeled)


def test_an_unknown_solver_is_refused_in_one_line_listing_the_third(
    points_run: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    run, calibration = points_run
    argv = ["reconstruct", str(run), "--calibration", str(calibration), "--dry-run"]
    assert main([*argv, "--solver", "sparsa,bb-tikhonovv"]) == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert line.endswith(f"--solver: expected {solver_choices()}, got 'bb-tikhonovv'")
    assert "'bb-tikhonov'" in line
    unregister_solver(SOLVER.name)
    try:
        without = solver_choices()
        with pytest.raises(InputError) as refused:
            reconstruct(run, calibration, solver=SOLVER.name)
    finally:
        register_solver(SOLVER)
    assert "bb-tikhonov" not in without and "'sparsa'" in without
    assert str(refused.value) == f"solver: expected {without}, got 'bb-tikhonov'"
