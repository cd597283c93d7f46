"""Solvers on synthetic problems built with the real operator and an M-sequence mask kernel.

References: known simulator truth (the volume that generated noiseless data), a dense direct
solve in float64 of the Tikhonov normal equations, exact scaling laws of the problem, the
minimum another solver reaches on the same problem, numpy's FFTs, and a hand count of pieces.
ADMM (`recon.admm`) and SpaRSA (`recon.sparsa`) take the tests the other solvers take.
"""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from zcam.config.recon import ReconSettings
from zcam.recon import admm as admm_module
from zcam.recon.admm import admm
from zcam.recon.grids import MeasurementGrid, SceneGrid
from zcam.recon.kernel import kernel
from zcam.recon.masks import mask_from_name
from zcam.recon.operator import ConvolutionOperator, LinearOperator
from zcam.recon.registry import solve
from zcam.recon.solvers import (
    StopReason,
    TotalVariationProx,
    _gradient,
    _gradient_adjoint,
    constant_pieces,
    fista,
    run,
    tikhonov,
    total_variation,
)
from zcam.recon.sparsa import sparsa


def model(depth_near_mm: float, depth_far_mm: float):
    measurement = MeasurementGrid.from_stack(4.0, 8.0, 8, 0.06, (24, 24))
    scene = SceneGrid.for_measurement(measurement, depth_near_mm, depth_far_mm, (12, 12))
    values = kernel(
        mask_from_name("mseq-2-5", 0.03), measurement, scene, falloff=True, cache_dir=False
    )
    return values, scene.shape


@pytest.fixture(scope="module")
def three_planes():
    values, shape = model(7.0, 9.0)
    return ConvolutionOperator(values, shape, workers=1), values


@pytest.fixture(scope="module")
def two_planes():
    values, shape = model(7.5, 8.5)
    return ConvolutionOperator(values, shape, workers=1)


@pytest.fixture(scope="module")
def sparse_truth(three_planes):
    op, _ = three_planes
    rng = np.random.default_rng(0)
    truth = np.zeros(op.input_shape, dtype=np.float32)
    chosen = rng.choice(truth.size, 12, replace=False)
    truth.flat[chosen] = rng.uniform(0.5, 1.5, chosen.size)
    return truth, op.forward(truth)


@pytest.fixture(scope="module")
def blocks(two_planes):
    truth = np.zeros(two_planes.input_shape, dtype=np.float32)
    truth[0, 2:7, 3:9] = 1.0
    truth[1, 1:4, 8:11] = 0.8
    clean = two_planes.forward(truth)
    rng = np.random.default_rng(1)
    noise = rng.standard_normal(clean.shape).astype(np.float32)
    data = clean + 0.2 * np.linalg.norm(clean) / np.sqrt(clean.size) * noise
    return truth, data


def relative_error(estimate: np.ndarray, truth: np.ndarray) -> float:
    return float(np.linalg.norm(estimate - truth) / np.linalg.norm(truth))


@pytest.mark.parametrize("step", ["lipschitz", "backtracking", "deflated"])
def test_fista_recovers_sparse_nonnegative_volume(three_planes, sparse_truth, step):
    op, _ = three_planes
    truth, data = sparse_truth
    result = fista(op, data, lambda_rel=1e-4, max_iterations=1000, tol=0, progress=False, step=step)
    assert relative_error(result.volume, truth) <= 1e-2
    assert result.volume.min() >= 0.0
    assert result.iterations == 1000 == len(result.history["objective"])
    assert result.stop_reason is StopReason.MAX_ITERATIONS
    assert result.lambda_abs == pytest.approx(1e-4 * np.abs(op.adjoint(data)).max(), rel=1e-6)
    assert result.history["objective"][-1] < result.history["objective"][0]


def dense(op) -> np.ndarray:
    size = int(np.prod(op.input_shape))
    columns = [
        op.forward(np.eye(1, size, j, dtype=np.float32).reshape(op.input_shape)).ravel()
        for j in range(size)
    ]
    return np.stack(columns, axis=1).astype(np.float64)


def test_tikhonov_cg_matches_dense_solve(three_planes, sparse_truth):
    op, _ = three_planes
    _, data = sparse_truth
    result = tikhonov(op, data, lambda_rel=1e-2, max_iterations=300, tol=1e-9, progress=False)
    matrix = dense(op)
    gram = matrix.T @ matrix
    assert result.lambda_abs == pytest.approx(1e-2 * np.linalg.eigvalsh(gram)[-1], rel=1e-3)
    gram += result.lambda_abs * np.eye(matrix.shape[1])
    direct = np.linalg.solve(gram, matrix.T @ data.ravel().astype(np.float64))
    assert relative_error(result.volume.ravel(), direct) <= 1e-4
    assert result.stop_reason in (StopReason.TOLERANCE, StopReason.CONVERGED)


def test_tv_beats_unregularized_on_piecewise_constant_phantom(two_planes, blocks):
    truth, data = blocks
    options = dict(max_iterations=300, tol=0, progress=False)
    plain = total_variation(two_planes, data, lambda_rel=0.0, **options)
    regularized = total_variation(two_planes, data, lambda_rel=1.5e-4, **options)
    assert relative_error(regularized.volume, truth) <= 0.95 * relative_error(plain.volume, truth)
    assert regularized.volume.min() >= 0.0
    objective = regularized.history["objective"]
    assert objective[-1] < objective[0]


def admm_tv(op, data, **options):
    return admm(op, data, penalty="tv", **options)


def admm_tikhonov(op, data, **options):
    return admm(op, data, penalty="tikhonov", **options)


SOLVERS = {
    "fista": (fista, 1e-4),
    "tv": (total_variation, 1e-4),
    "tikhonov": (tikhonov, 1e-2),
    "sparsa": (sparsa, 1e-4),
    "admm": (admm, 1e-4),
    "admm-tv": (admm_tv, 1e-4),
    "admm-tikhonov": (admm_tikhonov, 1e-2),
}
"""Every built-in solver, with a λ_rel for the synthetic problems."""


@pytest.mark.parametrize("name", list(SOLVERS))
def test_lambda_rel_is_invariant_to_data_scale(two_planes, blocks, name):
    solver, lambda_rel = SOLVERS[name]
    _, data = blocks
    options = dict(lambda_rel=lambda_rel, max_iterations=30, tol=0, progress=False)
    base = solver(two_planes, data, **options)
    scaled = solver(two_planes, 1000.0 * data, **options)
    assert relative_error(scaled.volume / 1000.0, base.volume) <= 1e-4
    assert scaled.lambda_abs == pytest.approx(
        base.lambda_abs * (1.0 if "tikhonov" in name else 1000.0), rel=1e-4
    )


@pytest.mark.parametrize("name", ["fista", "sparsa", "admm", "admm-tv"])
def test_lambda_rel_is_invariant_to_operator_scale(three_planes, sparse_truth, name):
    solver, _ = SOLVERS[name]
    op, values = three_planes
    _, data = sparse_truth
    options = dict(lambda_rel=1e-3, max_iterations=60, tol=0, progress=False)
    base = solver(op, data, **options)
    louder = solver(ConvolutionOperator(10.0 * values, op.input_shape, workers=1), data, **options)
    assert relative_error(10.0 * louder.volume, base.volume) <= 1e-4


def test_loop_stops_on_tolerance_and_on_callback(three_planes, sparse_truth):
    op, _ = three_planes
    _, data = sparse_truth
    loose = fista(op, data, lambda_rel=1e-3, max_iterations=500, tol=1e-3, progress=False)
    assert loose.stop_reason is StopReason.TOLERANCE
    objective = np.array(loose.history["objective"])
    relative_change = np.abs(np.diff(objective)) / np.abs(objective[1:])
    assert relative_change[-1] <= 1e-3 < relative_change[:-1].min()
    assert 2 < loose.iterations < 500
    seen = []

    def stop_at_three(iteration, state):
        seen.append((iteration, state.report.objective))
        return iteration == 3

    stopped = fista(op, data, max_iterations=50, tol=0, callback=stop_at_three, progress=False)
    assert stopped.stop_reason is StopReason.CALLBACK and stopped.iterations == 3
    assert [objective for _, objective in seen] == stopped.history["objective"]


def blas_threads() -> set[int]:
    return {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"}


class RecordingBlasThreads(LinearOperator):
    """`operator`, noting the BLAS thread counts at each of its applications."""

    def __init__(self, operator: LinearOperator) -> None:
        super().__init__(operator.input_shape, operator.output_shape)
        self.operator, self.seen = operator, set()

    def _forward(self, x, out):
        self.seen |= blas_threads()
        self.operator._forward(x, out)

    def _adjoint(self, y, out):
        self.seen |= blas_threads()
        self.operator._adjoint(y, out)


@pytest.mark.parametrize("solver", ["fista", "tikhonov", "tv", "sparsa"])
def test_blas_runs_on_one_thread_while_a_solver_runs_and_is_restored_after(
    three_planes, sparse_truth, solver
):
    """Setup included (the deflated step's Lanczos); its busy-waiting threads would take the
    cores the FFT workers need."""
    op, _ = three_planes
    _, data = sparse_truth
    recording = RecordingBlasThreads(op)
    with threadpool_limits(limits=2, user_api="blas"):
        solve(recording, data, ReconSettings(solver=solver, iterations=3), progress=False)
        assert blas_threads() == {2}
    assert recording.seen == {1}


def test_zero_data_gives_zero_volume(three_planes):
    op, _ = three_planes
    zero = np.zeros(op.output_shape, dtype=np.float32)
    for name in ("fista", "sparsa", "admm", "admm-tv"):
        assert not SOLVERS[name][0](op, zero, max_iterations=5, progress=False).volume.any()
    result = tikhonov(op, zero, max_iterations=5, progress=False)
    assert result.stop_reason is StopReason.CONVERGED and not result.volume.any()


def test_progress_bar_only_when_asked_or_on_a_terminal(three_planes, sparse_truth, capsys):
    op, _ = three_planes
    _, data = sparse_truth
    fista(op, data, max_iterations=3, progress=None)
    assert capsys.readouterr().err == ""
    fista(op, data, max_iterations=3, progress=True)
    assert "fista" in capsys.readouterr().err
    fista(op, data, max_iterations=3, progress=False)
    assert capsys.readouterr().err == ""


def test_tv_gradient_adjoint_dot_test():
    rng = np.random.default_rng(5)
    volume = rng.standard_normal((3, 5, 4))
    field = rng.standard_normal((3, 3, 5, 4))
    gradient, divergence = np.empty_like(field), np.empty_like(volume)
    _gradient(volume, gradient)
    _gradient_adjoint(field, divergence)
    assert np.vdot(gradient, field) == pytest.approx(np.vdot(volume, divergence), rel=1e-12)
    assert np.allclose(gradient[1, :, 1:-1], volume[:, 2:] - volume[:, 1:-1])


def test_tv_penalty_is_isotropic_sum_of_gradient_magnitudes():
    prox = TotalVariationProx((3, 3, 3))
    volume = np.zeros((3, 3, 3), dtype=np.float32)
    volume[1, 1, 1] = 1.0
    assert prox.penalty(volume) == pytest.approx(np.sqrt(3.0) + 3.0)


def test_tv_prox_lowers_its_objective_below_the_truth():
    rng = np.random.default_rng(0)
    truth = np.zeros((4, 20, 20), dtype=np.float32)
    truth[:, 5:15, 4:12] = 1.0
    noisy = truth + 0.2 * rng.standard_normal(truth.shape).astype(np.float32)
    prox = TotalVariationProx(truth.shape, iterations=50)
    denoised = noisy.copy()
    prox(denoised, 0.1)

    def objective(volume):
        return 0.5 * np.sum((volume - noisy) ** 2) + 0.1 * prox.penalty(volume)

    assert objective(denoised) < objective(truth) < objective(np.maximum(noisy, 0))
    assert relative_error(denoised, truth) < 0.5 * relative_error(noisy, truth)


def test_solve_follows_recon_settings(three_planes, sparse_truth):
    op, _ = three_planes
    _, data = sparse_truth
    settings = ReconSettings(solver="tikhonov", lambda_rel=0.05, iterations=4)
    result = solve(op, data, settings, tol=0, progress=False)
    assert result.solver == "tikhonov" and result.iterations == 4
    assert result.lambda_abs == pytest.approx(0.05 * op.lipschitz())


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_data_is_rejected(three_planes, bad):
    op, _ = three_planes
    data = np.ones(op.output_shape, dtype=np.float32)
    data[0, 1, 2] = bad
    for solver, _ in SOLVERS.values():
        with pytest.raises(ValueError, match="data: expected finite"):
            solver(op, data, progress=False)


def test_bad_arguments_are_rejected(three_planes):
    op, _ = three_planes
    data = np.ones(op.output_shape, dtype=np.float32)
    with pytest.raises(ValueError, match="data: expected shape"):
        fista(op, data[:-1], progress=False)
    with pytest.raises(ValueError, match="lambda_rel"):
        fista(op, data, lambda_rel=-1.0, progress=False)
    with pytest.raises(ValueError, match="max_iterations"):
        tikhonov(op, data, max_iterations=0, progress=False)
    with pytest.raises(ValueError, match="tol"):
        fista(op, data, tol=float("nan"), progress=False)
    with pytest.raises(ValueError, match="inner_iterations"):
        total_variation(op, data, inner_iterations=0, progress=False)


def test_top_eigenpairs_match_a_dense_eigensolver(two_planes):
    gram = dense(two_planes)
    gram = gram.T @ gram
    eigenvalues, vectors = np.linalg.eigh(gram)
    top, vector = two_planes.top_eigenpair()
    assert top == pytest.approx(eigenvalues[-1], rel=1e-3)
    assert abs(float(np.vdot(vector.ravel(), vectors[:, -1]))) == pytest.approx(1.0, abs=1e-4)
    assert vector.sum() > 0 and vector.min() > -1e-6 * vector.max()  # Perron: a kernel ≥ 0
    values, top_vectors = two_planes.top_eigenpairs(3, rtol=1e-6)
    np.testing.assert_allclose(values, eigenvalues[::-1][:4], rtol=1e-4)
    overlaps = np.abs(top_vectors.reshape(3, -1) @ vectors[:, ::-1][:, :3])
    np.testing.assert_allclose(overlaps, np.eye(3), atol=1e-3)


def test_the_disk_caches_fingerprint_costs_a_cold_eigen_solve_no_extra_evaluation(
    tmp_path, monkeypatch
):
    """Lanczos starts from AᵀA of the fingerprint's probe, so fingerprinting (to look the
    eigenpairs up on disk) and solving evaluate AᵀA as often as solving alone, with the same
    eigenvalues."""
    monkeypatch.setenv("ZCAM_CACHE_DIR", str(tmp_path))
    values, shape = model(7.5, 8.5)
    evaluations = {}
    results = {}
    for persist in (False, True):
        op = ConvolutionOperator(values, shape, workers=1)
        calls = []

        def counted(x, out, calls=calls, normal=op._normal):
            calls.append(1)
            normal(x, out)

        monkeypatch.setattr(op, "_normal", counted)
        results[persist] = op.top_eigenpairs(3, rtol=1e-6, persist=persist)
        evaluations[persist] = len(calls)
    assert list(tmp_path.glob("kernels/eigen-*.npz")), "persist=True wrote no cache entry"
    assert evaluations[True] == evaluations[False] > 3
    np.testing.assert_array_equal(results[True][0], results[False][0])


def test_eigenpairs_come_back_from_the_disk_cache_for_the_same_operator_only(tmp_path, monkeypatch):
    """A second, separately built operator with the same kernel loads the first's eigenpairs
    (its Lanczos never runs); one whose kernel differs in one value computes its own, which
    match a dense solve; a damaged cache file is recomputed."""
    from zcam.recon import kernel_cache

    monkeypatch.setenv("ZCAM_CACHE_DIR", str(tmp_path))
    values, shape = model(7.5, 8.5)
    first = ConvolutionOperator(values, shape, workers=1)
    expected = first.top_eigenpairs(3, rtol=1e-6)
    [entry] = tmp_path.glob("kernels/eigen-*.npz")
    assert kernel_cache.cache_info().files == kernel_cache.cache_info().eigenpair_sets == 1
    again = ConvolutionOperator(values.copy(), shape, workers=2)
    assert again.fingerprint() == first.fingerprint()

    def no_lanczos(*args):
        raise AssertionError("the eigenpairs should have come from the disk cache")

    monkeypatch.setattr(again, "_lanczos", no_lanczos)
    loaded = again.top_eigenpairs(3, rtol=1e-6)
    np.testing.assert_array_equal(loaded[0], expected[0])
    np.testing.assert_array_equal(loaded[1], expected[1])

    changed = values.copy()
    changed.flat[values.argmax()] *= 1.5
    other = ConvolutionOperator(changed, shape, workers=1)
    assert other.fingerprint() != first.fingerprint()
    gram = dense(other)
    eigenvalues = np.linalg.eigvalsh(gram.T @ gram)[::-1][:4]
    np.testing.assert_allclose(other.top_eigenpairs(3, rtol=1e-6)[0], eigenvalues, rtol=1e-4)
    assert len(list(tmp_path.glob("kernels/eigen-*.npz"))) == 2

    entry.write_bytes(entry.read_bytes()[:100])
    fresh = ConvolutionOperator(values, shape, workers=1)
    np.testing.assert_allclose(fresh.top_eigenpairs(3, rtol=1e-6)[0], expected[0], rtol=1e-6)
    assert kernel_cache.clear_cache() == 2


@pytest.mark.parametrize("rank", [1, 3])
def test_deflated_prox_solves_its_metric_problem(rank):
    """The rank-k metric prox against L-BFGS-B on the same bound-constrained problem."""
    import scipy.optimize

    from zcam.recon.solvers import DeflatedMetric

    rng = np.random.default_rng(3)
    basis, _ = np.linalg.qr(rng.standard_normal((30, rank)))
    vectors = basis.T.reshape(rank, 2, 3, 5).astype(np.float32)
    values = np.array([50.0, 20.0, 8.0, 2.0])[-(rank + 1) :]
    metric = DeflatedMetric(values, vectors)
    a, b = metric.a, metric.b
    y = rng.standard_normal((2, 3, 5)).astype(np.float32)
    gradient = rng.standard_normal(y.shape).astype(np.float32)
    out, scratch = np.empty_like(y), np.empty_like(y)
    metric.proximal_step(y, gradient, 0.3, out, scratch)
    v = vectors.reshape(rank, -1).astype(np.float64)

    def objective(x):
        d = x - y.ravel()
        projected = v @ d
        value = float(gradient.ravel() @ d) + 0.5 * (a * d @ d + b @ projected**2) + 0.3 * x.sum()
        return value, gradient.ravel() + a * d + v.T @ (b * projected) + 0.3

    reference = scipy.optimize.minimize(
        objective,
        np.zeros(y.size),
        jac=True,
        method="L-BFGS-B",
        bounds=[(0, None)] * y.size,
        options={"ftol": 1e-15, "gtol": 1e-12},
    ).x
    np.testing.assert_allclose(out.ravel(), reference, atol=1e-5)
    assert out.min() >= 0 and (out == 0).any() and (out > 0).any()


def test_deflated_prox_on_its_candidate_voxels_meets_the_optimality_conditions():
    """The prox searches its root on the voxels its bound leaves (a few per cent here); from a
    root left by other steps (another scale, another gradient) it must still return the exact
    prox: x ≥ 0 and the KKT conditions of the metric problem, q = ∇f + H(x − y) + λ, q = 0 on
    the support and q ≥ 0 off it, and Vᵀx as it returns."""
    from zcam.recon.solvers import DeflatedMetric

    rng = np.random.default_rng(5)
    rank, shape = 4, (4, 25, 100)
    basis, _ = np.linalg.qr(rng.standard_normal((np.prod(shape), rank)))
    vectors = basis.T.reshape(rank, *shape).astype(np.float32)
    metric = DeflatedMetric(np.array([400.0, 40.0, 9.0, 3.0, 1.0]), vectors)
    v = vectors.reshape(rank, -1).astype(np.float64)
    y = np.where(rng.random(shape) < 0.05, rng.random(shape), 0.0).astype(np.float32)
    out, scratch = np.empty_like(y), np.empty_like(y)
    supports = []
    for scale, seed in [(1.0, 0), (0.02, 1), (3.0, 2), (0.05, 3)]:
        metric.set_scale(scale)
        gradient = np.random.default_rng(seed).standard_normal(shape).astype(np.float32)
        weight = 1.5
        along = metric.proximal_step(y, gradient, weight, out, scratch)
        x, step = out.ravel().astype(np.float64), (out - y).ravel().astype(np.float64)
        q = gradient.ravel() + scale * step + v.T @ (metric.b * (v @ step)) + weight
        tolerance = 1e-4 * np.abs(q).max()
        assert out.min() >= 0
        assert np.abs(q[x > 0]).max() <= tolerance
        assert q[x == 0].min() >= -tolerance
        np.testing.assert_allclose(along, v @ x, rtol=1e-4, atol=1e-6)
        supports.append(np.count_nonzero(x) / x.size)
    assert 0 < max(supports) < 0.2


def test_deflated_step_reaches_the_same_minimum_in_fewer_iterations(three_planes, sparse_truth):
    op, _ = three_planes
    _, data = sparse_truth
    noisy = data + 0.01 * np.abs(data).max() * np.random.default_rng(2).standard_normal(
        data.shape
    ).astype(np.float32)
    options = dict(lambda_rel=1e-3, tol=0, progress=False)
    reference = fista(op, noisy, max_iterations=800, step="deflated", **options)
    plain = fista(op, noisy, max_iterations=800, step="lipschitz", **options)
    best = min(reference.history["objective"][-1], plain.history["objective"][-1])
    assert relative_error(reference.volume, plain.volume) <= 1e-2  # the same answer

    def iterations_to(history, level):
        return int(np.argmax(np.array(history["objective"]) <= level)) + 1

    level = best * (1 + 1e-3)
    assert 2 * iterations_to(reference.history, level) <= iterations_to(plain.history, level)


def test_restart_resets_the_momentum_and_keeps_the_answer(three_planes, sparse_truth):
    from zcam.recon.solvers import Fista, l1_norm, prox_nonnegative_l1

    op, _ = three_planes
    _, data = sparse_truth
    method = Fista(
        op,
        data,
        1e-3,
        name="fista",
        prox=prox_nonnegative_l1,
        penalty=l1_norm,
        step="lipschitz",
        restart=True,
    )
    restarted = run(method, max_iterations=1000, tol=0, progress=False)
    plain = fista(
        op, data, lambda_rel=1e-3, max_iterations=1000, tol=0, step="lipschitz", progress=False
    )
    assert method.restarts > 0
    assert relative_error(restarted.volume, plain.volume) <= 1e-2


def test_sparsa_recovers_the_sparse_volume_and_takes_a_start(three_planes, sparse_truth):
    op, _ = three_planes
    truth, data = sparse_truth
    result = sparsa(op, data, lambda_rel=1e-4, max_iterations=400, tol=0, progress=False)
    assert relative_error(result.volume, truth) <= 1e-2
    assert result.volume.min() >= 0.0
    restarted = sparsa(
        op, data, lambda_rel=1e-4, max_iterations=5, tol=0, progress=False, initial=result.volume
    )
    assert restarted.history["objective"][0] <= result.history["objective"][-1] * (1 + 1e-6)


def test_sparsa_reaches_fistas_minimum_in_fewer_iterations(three_planes, sparse_truth):
    """The default against FISTA's deflated step on the same problem and the same metric (14
    against 23 iterations here; benchmarks/time_to_solution.py measures the paper's size)."""
    op, _ = three_planes
    _, data = sparse_truth
    noisy = data + 0.01 * np.abs(data).max() * np.random.default_rng(2).standard_normal(
        data.shape
    ).astype(np.float32)
    options = dict(lambda_rel=1e-3, tol=0, progress=False, max_iterations=800)
    reference = fista(op, noisy, **options)
    fast = sparsa(op, noisy, **options)
    best = min(min(reference.history["objective"]), min(fast.history["objective"]))
    assert relative_error(fast.volume, reference.volume) <= 1e-2

    def iterations_to(history, level):
        return int(np.argmax(np.array(history["objective"]) <= level)) + 1

    level = best * (1 + 1e-3)
    assert iterations_to(fast.history, level) < iterations_to(reference.history, level)


def test_warm_started_fista_and_cg_continue_from_their_start(three_planes, sparse_truth):
    op, _ = three_planes
    _, data = sparse_truth
    options = dict(tol=0, progress=False)
    solution = tikhonov(op, data, lambda_rel=1e-2, max_iterations=300, **options)
    again = tikhonov(
        op, data, lambda_rel=1e-2, max_iterations=3, initial=solution.volume, **options
    )
    assert relative_error(again.volume, solution.volume) <= 1e-4
    first = fista(op, data, lambda_rel=1e-3, max_iterations=400, **options)
    more = fista(op, data, lambda_rel=1e-3, max_iterations=3, initial=first.volume, **options)
    assert more.history["objective"][-1] <= first.history["objective"][-1] * (1 + 1e-5)


def test_admm_tikhonov_matches_the_dense_solve(three_planes, sparse_truth):
    """No constraint, a quadratic penalty: ADMM against the float64 normal equations."""
    op, _ = three_planes
    _, data = sparse_truth
    result = admm(
        op, data, lambda_rel=1e-2, penalty="tikhonov", max_iterations=1500, tol=0, progress=False
    )
    matrix = dense(op)
    gram = matrix.T @ matrix + result.lambda_abs * np.eye(matrix.shape[1])
    direct = np.linalg.solve(gram, matrix.T @ data.ravel().astype(np.float64))
    assert relative_error(result.volume.ravel(), direct) <= 1e-3


@pytest.mark.parametrize("penalty", ["l1", "tv"])
def test_admm_reaches_the_other_solvers_minimum(two_planes, blocks, penalty):
    _, data = blocks
    options = dict(lambda_rel=1.5e-4, tol=0, progress=False)
    reference = (fista if penalty == "l1" else total_variation)(
        two_planes, data, max_iterations=3000, **options
    )
    result = admm(two_planes, data, penalty=penalty, max_iterations=1500, **options)
    best = min(reference.history["objective"])
    assert abs(result.history["objective"][-1] - best) <= 1e-3 * best
    assert result.volume.min() >= 0.0


def test_admm_residual_balancing_recovers_from_a_bad_start(three_planes, sparse_truth, monkeypatch):
    """Penalties started 1000× above the mean-power rule: balancing brings them back and the
    objective much nearer the minimum than the same start kept fixed."""
    op, _ = three_planes
    _, data = sparse_truth
    reference = min(
        fista(op, data, lambda_rel=1e-3, max_iterations=2000, tol=0).history["objective"]
    )
    monkeypatch.setitem(admm_module.INITIAL_RELATIVE_PENALTY, admm_module.AdmmPenalty.L1, 3e3)
    gaps = {}
    for until in (0, admm_module.BALANCE_UNTIL):
        monkeypatch.setattr(admm_module, "BALANCE_UNTIL", until)
        method = admm_module.Admm(op, data, 1e-3, admm_module.AdmmPenalty.L1)
        result = run(method, max_iterations=600, tol=0, progress=False)
        gaps[until] = result.history["objective"][-1] / reference - 1
        if until:
            assert method.balances > 0
            assert method.mu["support"] < 1e-2 * 3e3 * method.rms_gain**2
    assert gaps[admm_module.BALANCE_UNTIL] < 0.1 * gaps[0]


def test_admm_refuses_a_model_whose_crop_is_not_a_diagonal(three_planes, sparse_truth):
    op, _ = three_planes
    _, data = sparse_truth
    with pytest.raises(ValueError, match="admm: needs the resampled model"):
        admm(RecordingBlasThreads(op), data, progress=False)


def test_admm_transforms_and_total_variation_match_independent_ones():
    rng = np.random.default_rng(7)
    values = rng.standard_normal((4, 6, 10)).astype(np.float32)
    spectrum = np.empty((4, 6, 6), dtype=np.complex64)
    admm_module._rfftn(values, spectrum, workers=1)
    np.testing.assert_allclose(spectrum, np.fft.rfftn(values), rtol=1e-4, atol=1e-4)
    back = np.empty_like(values)
    admm_module._irfftn(spectrum.copy(), back, workers=1)
    np.testing.assert_allclose(back, values, atol=1e-5)
    volume = np.abs(rng.standard_normal((3, 5, 7))).astype(np.float32)
    method = admm_module.Admm.__new__(admm_module.Admm)
    method.w, method.planes_work = volume, np.empty((4, 5, 7), dtype=np.float32)
    assert method._total_variation() == pytest.approx(
        TotalVariationProx(volume.shape).penalty(volume), rel=1e-5
    )


def test_constant_pieces_counts_the_flat_regions_off_zero():
    volume = np.zeros((2, 6, 6), dtype=np.float32)
    volume[0, :2, :2] = 1.0
    volume[0, 4:, 4:] = 1.0
    volume[1, 1:3, 1:3] = 0.5
    volume[1, 3, 3] = 0.7
    assert constant_pieces(volume) == 4.0
