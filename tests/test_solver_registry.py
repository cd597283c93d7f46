"""The solver registry (`recon.registry`): a solver defined here runs everywhere a built-in does.

A third solver (Landweber's iteration, written below against `recon.solvers`' loop) is
registered by this module alone and reconstructed through `zcam reconstruct --solver`, with its
memory estimate; unknown names are refused in one line listing the registered ones, wherever
they come from. The estimate's model of each built-in solver's arrays (its `SolverMemory`)
is checked against the peak that tracemalloc sees while the solver runs on a real problem.

Stack: three points rendered by the simulator through an mseq-2-5 mask onto a 48 × 64 sensor
at 12 gaps, imported and given an ideal calibration (as tests/test_reconstruct_cli.py does).
"""

from __future__ import annotations

import dataclasses
import json
import re
import tracemalloc

import numpy as np
import pytest

from zcam.config.errors import InputError
from zcam.config.recon import ReconOptions
from zcam.recon.grids import inverse_gaps_mm
from zcam.recon.masks import mask_from_name
from zcam.recon.operator import DTYPE
from zcam.recon.reconstruct import problem_from_plan
from zcam.recon.registry import (
    register_solver,
    solver_choices,
    solver_names,
    solver_spec,
    unregister_solver,
)
from zcam.recon.solvers import (
    Method,
    SolverMemory,
    SolverSpec,
    StepReport,
    _check_problem,
    _norm,
    run,
)
from zcam.rig.cli import main as zcam
from zcam.rig.storage.runs import open_run
from zcam.rig.workflows.reconstruct import load_frames, prepare
from zcam.sim.render import Renderer, SensorGeometry
from zcam.sim.scenes import Scene

PITCH_MM = 0.05
POINTS_MM = np.array([[0.2, -0.1, 12.0], [-0.3, 0.2, 16.0], [0.1, 0.3, 20.0]])


class Landweber(Method):
    """t ← max(t − Aᵀ(A t − i)/L, 0): projected gradient, a step function and nothing else."""

    name = "landweber"

    def __init__(self, op, data):
        self.op, self.data, self.lambda_abs = op, data, 0.0

    def setup(self):
        self.step_size = 1.0 / self.op.lipschitz()
        self.x = np.zeros(self.op.input_shape, dtype=DTYPE)
        self.misfit = np.empty(self.op.output_shape, dtype=DTYPE)
        self.gradient = np.empty(self.op.input_shape, dtype=DTYPE)

    @property
    def volume(self):
        return self.x

    def step(self):
        self.op.forward(self.x, out=self.misfit)
        self.misfit -= self.data
        self.op.adjoint(self.misfit, out=self.gradient)
        self.gradient *= -self.step_size
        self.x += self.gradient
        np.maximum(self.x, 0.0, out=self.x)
        objective = 0.5 * _norm(self.misfit) ** 2
        return StepReport(objective, _norm(self.misfit) / _norm(self.data), 0.0)


def landweber(op, data, *, lambda_rel, max_iterations, tol, callback=None, progress=None):
    data = _check_problem("landweber", op, data, lambda_rel)
    return run(
        Landweber(op, data),
        max_iterations=max_iterations,
        tol=tol,
        callback=callback,
        progress=progress,
    )


LANDWEBER = SolverSpec(
    name="landweber",
    solve=landweber,
    summary="non-negative least squares by projected Landweber steps",
    default_lambda_rel=1.0,
    memory=SolverMemory(scene=40, data=3),
    setup_pairs=6,
)


@pytest.fixture(scope="module")
def registered():
    register_solver(LANDWEBER)
    yield LANDWEBER
    unregister_solver("landweber")


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("registry")
    gaps = inverse_gaps_mm(5.0, 10.0, 12)
    renderer = Renderer(mask_from_name("mseq-2-5", 0.08), SensorGeometry((48, 64), PITCH_MM))
    frames = np.stack([renderer.render(Scene(POINTS_MM, np.ones(3)), g) for g in gaps])
    np.savez(
        tmp / "stack.npz", frames=frames.astype(np.float32), gaps_mm=gaps, pixel_pitch_mm=PITCH_MM
    )
    imported = ["import", str(tmp / "stack.npz"), "--out", str(tmp / "run"), "--mask"]
    assert zcam(["-q", *imported, "mseq-2-5", "--mask-pitch-mm", "0.08"]) == 0
    assert zcam(["-q", "calibrate", str(tmp / "run"), "--ideal", "--out", str(tmp / "c.json")]) == 0
    return tmp


def reconstruct(stack, *extra):
    argv = ["-q", "reconstruct", str(stack / "run"), "--calibration", str(stack / "c.json")]
    return zcam([*argv, "--depth-range-mm", "10", "25", "--scene-margin", "0", *extra])


def test_a_solver_registered_by_a_test_runs_through_the_command_line(registered, stack, capsys):
    assert "landweber" in solver_names()
    assert reconstruct(stack, "--solver", "landweber", "--dry-run", "--json") == 0
    estimate = json.loads(capsys.readouterr().out)["estimate"]
    assert reconstruct(stack, "--solver", "sparsa", "--dry-run", "--json") == 0
    default = json.loads(capsys.readouterr().out)["estimate"]
    scene = int(np.prod(estimate["scene_shape"]))
    rank = default["deflation_rank"]
    # 40 scene volumes declared against SpaRSA's 6 and its eigenvectors (half as many again
    # transiently, and their column norms)
    held = 6 + rank + -(-rank // 2) + 1
    assert estimate["phases_bytes"]["solve"] - default["phases_bytes"]["solve"] == pytest.approx(
        (40 - held) * 4 * scene + (3 - 5) * 4 * int(np.prod(estimate["data_shape"])), rel=1e-6
    )
    out = stack / "landweber"
    assert reconstruct(stack, "--solver", "landweber", "--iters", "5", "--out", str(out)) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["solver"] == "landweber" and summary["iterations"] == 5
    assert summary["lambda_rel"] == 1.0  # its registered default
    objective = summary["history"]["objective"]
    assert objective[-1] < objective[0]


def test_an_unknown_solver_is_refused_in_one_line_listing_the_registered_ones(stack, capsys):
    assert reconstruct(stack, "--solver", "nosuch", "--dry-run") == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert line.endswith(f"--solver: expected {solver_choices()}, got 'nosuch'")
    assert all(repr(name) in line for name in solver_names())
    with pytest.raises(InputError, match=re.escape(f"solver: expected {solver_choices()}, got")):
        solver_spec("nosuch")
    with pytest.raises(InputError, match="already registered"):
        register_solver(solver_spec("sparsa"))


def test_a_profile_naming_an_unknown_solver_is_refused_naming_the_run(stack):
    """The profile checks only that the name could be one (config does not import recon)."""
    run = open_run(stack / "run")
    recon = run.profile.recon.model_copy(update={"solver": "nosuch"})
    run = dataclasses.replace(run, profile=run.profile.model_copy(update={"recon": recon}))
    with pytest.raises(InputError, match=r"run: recon\.solver: expected one of .*sparsa"):
        prepare(run, stack / "c.json")


def test_a_solver_that_needs_the_resampled_model_says_so(stack, capsys):
    assert reconstruct(stack, "--solver", "admm", "--dry-run") == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert "solver admm: solves the resampled model only, got model sensor" in line
    assert "--model resampled" in line


NULL = SolverSpec(
    name="null-memory",
    solve=landweber,
    summary="holds nothing: the estimate's baseline",
    default_lambda_rel=1.0,
    memory=SolverMemory(scene=0, data=0),
    setup_pairs=0,
)


@pytest.mark.parametrize("name", ["tikhonov", "fista", "tv", "sparsa", "admm", "admm-tv"])
def test_the_estimate_holds_what_each_solver_allocates(stack, name):
    """The solver's share of the estimate (its phases less those of a solver holding nothing)
    against tracemalloc's peak while it runs, from a cold operator (eigenpairs included)."""
    options = ReconOptions(model="resampled", depth_range_mm=(10.0, 25.0), scene_margin=0)
    setup = prepare(stack / "run", stack / "c.json", options.updated(solver=name))
    register_solver(NULL)
    try:
        baseline = prepare(stack / "run", stack / "c.json", options.updated(solver="null-memory"))
    finally:
        unregister_solver("null-memory")
    modeled = max(
        setup.estimate.phases_bytes[phase] - baseline.estimate.phases_bytes["solve"]
        for phase in setup.estimate.phases_bytes
        if phase in ("solve", "eigen")
    )
    problem = problem_from_plan(load_frames(setup), setup.geometry, setup.mask, setup.plan)
    spec = solver_spec(name)
    rank = {"rank": setup.estimate.deflation_rank} if spec.eigenpairs else {}
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        spec.solve(
            problem.operator,
            problem.data,
            lambda_rel=spec.default_lambda_rel,
            max_iterations=3,
            tol=0,
            progress=False,
            **rank,
        )
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    measured = peak - before
    assert measured <= 1.1 * modeled + 2**20, (measured, modeled)
    assert measured >= 0.5 * modeled, (measured, modeled)
