"""Linear operators of the z-stack model: the 3D convolution, plane subsets, compositions.

Conventions (DESIGN.md §3, `recon.kernel`):

- `ConvolutionOperator` maps the scene volume t (shape N_t, mass of t″ per voxel of the scene
  grid) to the resampled measurement i_t (shape N_i, point values on the measurement grid):

      (A t)[n] = Σ_m t[m] · k̄[n − m + N_t − 1]        per axis, N_k = N_i + N_t − 1,

  the 'valid' part of the linear convolution t * k̄. Its adjoint is the correlation
  (Aᵀ y)[m] = Σ_n y[n] · k̄[n − m + N_t − 1].
- Both run as circular convolutions of length L = next_fast_len(N_k, real=True) per axis: the
  valid part is untouched by wrap-around for any L ≥ N_k (not N_k + N_t − 1). K = rfftn(k̄) at
  L is computed once (complex64, plane by plane) and is, with one complex work array of the
  same shape, all the operator holds at L. The transforms are pruned and run one axis at a
  time in the work array (x over the input's rows, y over its planes, z over everything, and
  back over the output window only), about half the cost of two full rfftn/irfftn pairs. The
  adjoint is rev(valid(rev(y) * k̄)) (a correlation is a reversed convolution), so conj(K) is
  never stored; the transforms are scipy.fft with `workers` threads.
- `PlaneSubset` is S_z ∘ A: it keeps a chosen subset of measurement planes (a static sensor is
  a subset of the stack); its adjoint zero-fills the other planes.
- `Composed(outer, inner)` is outer ∘ inner, for the sensor-exact model P ∘ K.
- Every operator is real, float32 in and out. The public `forward`/`adjoint`/`normal` check
  shapes and finiteness (ValueError naming the argument) and accept `out=`; subclasses
  implement the unchecked `_forward`/`_adjoint`. `lipschitz()` is the largest eigenvalue of
  AᵀA (the Lipschitz constant of the gradient of ½‖A t − y‖²) by power iteration, and
  `norm_estimate()` its square root, ‖A‖; `top_eigenpair()` adds its eigenvector, and
  `top_eigenpairs(k)` the k largest by Lanczos with the next eigenvalue (the solvers' deflated
  step), kept in the kernel cache on disk (`recon.kernel_cache`) under the operator's
  `fingerprint()`, so the next reconstruction with the same operator (another run of a time
  series, a sweep's next λ or worker) loads them instead of paying the Lanczos setup again.
- BLAS runs on one thread while zcam computes eigenpairs and runs a solver
  (`single_threaded_blas`): zcam's threads are the FFTs' `workers`, and OpenBLAS's idle threads
  busy-wait after each call, taking the cores those run on.
- `dottest(A)` checks that `adjoint` is the adjoint of `forward` (⟨A x, y⟩ = ⟨x, Aᵀ y⟩ for
  random x, y); every new operator should pass it.
"""

from __future__ import annotations

import hashlib
import math
import os
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from typing import Any

import numpy as np
import scipy.fft
import scipy.sparse.linalg
from threadpoolctl import threadpool_limits

from zcam.config.errors import InputError
from zcam.config.files import software_version
from zcam.recon import kernel_cache
from zcam.recon.grids import MeasurementGrid, SceneGrid
from zcam.recon.kernel import kernel as build_kernel
from zcam.recon.masks import Mask

DTYPE = np.dtype(np.float32)
Shape = tuple[int, ...]


def single_threaded_blas() -> AbstractContextManager:
    """Limit every loaded BLAS (numpy's and scipy's OpenBLAS, MKL, BLIS) to one thread inside
    the `with` block, and restore each one's count after it (threadpoolctl).

    zcam's BLAS calls are memory-bound products with a few vectors (the deflated step's
    projections on k eigenvectors, Lanczos's orthogonalization), which a second thread does
    not speed up; but after each call OpenBLAS's worker threads busy-wait, taking the cores
    that the FFTs' `workers` need next. On 2 cores that made the deflated FISTA iteration at the
    paper's size 0.18 s instead of 0.14 s (benchmarks/time_to_solution.py).
    """
    return threadpool_limits(limits=1, user_api="blas")


def checked(where: str, name: str, array: np.ndarray, shape: Shape) -> np.ndarray:
    """`array` as float32 of `shape` with finite values, else ValueError naming `name`."""
    values = np.asarray(array)
    if values.shape != shape:
        raise InputError(f"{where}: {name}: expected shape {shape}, got {values.shape}")
    if not np.issubdtype(values.dtype, np.floating) and not np.issubdtype(values.dtype, np.integer):
        raise InputError(f"{where}: {name}: expected real numbers, got dtype {values.dtype}")
    values = values.astype(DTYPE, copy=False)
    if not np.isfinite(values).all():
        raise InputError(f"{where}: {name}: expected finite values, got NaN or inf")
    return values


def _output(where: str, out: np.ndarray | None, shape: Shape) -> np.ndarray:
    if out is None:
        return np.empty(shape, dtype=DTYPE)
    if not isinstance(out, np.ndarray) or out.shape != shape or out.dtype != DTYPE:
        got = (out.shape, out.dtype) if isinstance(out, np.ndarray) else type(out).__name__
        raise InputError(f"{where}: out: expected a float32 array of shape {shape}, got {got}")
    return out


class LinearOperator(ABC):
    """A real linear map from arrays of `input_shape` to arrays of `output_shape` (float32)."""

    input_shape: Shape
    output_shape: Shape
    dtype: np.dtype = DTYPE

    def __init__(self, input_shape: Shape, output_shape: Shape) -> None:
        self.input_shape = tuple(int(n) for n in input_shape)
        self.output_shape = tuple(int(n) for n in output_shape)
        self._lipschitz: dict[tuple[float, int, int], tuple[float, np.ndarray]] = {}
        self._eigenpairs: dict[tuple[int, float], tuple[np.ndarray, np.ndarray]] = {}
        self._normal_buffer: np.ndarray | None = None
        self._fingerprint: str | None = None
        self._probe_image: np.ndarray | None = None

    @abstractmethod
    def _forward(self, x: np.ndarray, out: np.ndarray) -> None:
        """Write A x into `out` (no checks)."""

    @abstractmethod
    def _adjoint(self, y: np.ndarray, out: np.ndarray) -> None:
        """Write Aᵀ y into `out` (no checks)."""

    def forward(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """A x, shape `output_shape`."""
        return self._checked(
            "forward", self._forward, "x", x, self.input_shape, out, self.output_shape
        )

    def adjoint(self, y: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Aᵀ y, shape `input_shape`."""
        return self._checked(
            "adjoint", self._adjoint, "y", y, self.output_shape, out, self.input_shape
        )

    def normal(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """AᵀA x, shape `input_shape` (one reused intermediate of `output_shape`)."""
        return self._checked(
            "normal", self._normal, "x", x, self.input_shape, out, self.input_shape
        )

    def _checked(
        self,
        method: str,
        apply: Callable[[np.ndarray, np.ndarray], None],
        name: str,
        values: np.ndarray,
        shape: Shape,
        out: np.ndarray | None,
        out_shape: Shape,
    ) -> np.ndarray:
        """`apply(values, result)` after checking `values` (of `shape`) and `out`."""
        where = f"{type(self).__name__}.{method}"
        values = checked(where, name, values, shape)
        result = _output(where, out, out_shape)
        apply(values, result)
        return result

    def _normal(self, x: np.ndarray, out: np.ndarray) -> None:
        if self._normal_buffer is None:
            self._normal_buffer = np.empty(self.output_shape, dtype=DTYPE)
        self._forward(x, self._normal_buffer)
        self._adjoint(self._normal_buffer, out)

    def lipschitz(self, *, rtol: float = 1e-4, max_iterations: int = 300, seed: int = 0) -> float:
        """Largest eigenvalue of AᵀA (= ‖A‖²) by power iteration, cached per arguments.

        Stops when the estimate ‖AᵀA x‖/‖x‖ (a lower bound that rises to the eigenvalue)
        changes by less than `rtol` relative.
        """
        return self.top_eigenpair(rtol=rtol, max_iterations=max_iterations, seed=seed)[0]

    def top_eigenpair(
        self, *, rtol: float = 1e-4, max_iterations: int = 300, seed: int = 0
    ) -> tuple[float, np.ndarray]:
        """(λ₁, v₁): the largest eigenvalue of AᵀA and its unit eigenvector (float32, input
        shape, signed so its sum is ≥ 0), by the power iteration of `lipschitz`, cached."""
        key = (rtol, max_iterations, seed)
        if key not in self._lipschitz:
            with single_threaded_blas():
                self._lipschitz[key] = self._power_iteration(rtol, max_iterations, seed)
        return self._lipschitz[key]

    def top_eigenpairs(
        self, count: int, *, rtol: float = 1e-2, persist: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """The `count` + 1 largest eigenvalues of AᵀA (descending, float64) and the unit
        eigenvectors of the first `count` (float32, shape (count, *input_shape)), by Lanczos
        (ARPACK's eigsh on a basis of `lanczos_basis_size(count)` vectors, started from AᵀA
        applied to the fingerprint's seeded probe, so the same problem gives the same vectors),
        to `rtol` relative; cached per arguments, and with `persist` in the disk cache under
        the operator's `fingerprint()`."""
        key = (count, rtol)
        if key in self._eigenpairs:
            return self._eigenpairs[key]
        path = None
        if persist:
            name = f"{self.fingerprint()};k{count};rtol{rtol!r}"
            digest = hashlib.sha256(name.encode()).hexdigest()[:32]
            path = kernel_cache.default_cache_dir() / f"eigen-{digest}.npz"
            expected = {
                "values": ((count + 1,), "float64"),
                "vectors": ((count, *self.input_shape), "float32"),
            }
            stored = kernel_cache.load_arrays(path, expected) if path.exists() else None
            if stored is not None:
                self._probe_image = None
                self._eigenpairs[key] = (stored["values"], stored["vectors"])
                return self._eigenpairs[key]
        with single_threaded_blas():
            values, vectors = self._lanczos(count, rtol)
        self._eigenpairs[key] = (values, vectors)
        if path is not None:
            kernel_cache.save_arrays(path, {"values": values, "vectors": vectors})
        return values, vectors

    def _lanczos(self, count: int, rtol: float) -> tuple[np.ndarray, np.ndarray]:
        """eigsh from one power step on the seeded probe: the start is already weighted towards
        the top of the spectrum, so a smaller basis converges (at the paper's size, rank 8:
        16 evaluations on 15 vectors, against 20 on 19 from the probe itself)."""
        size = math.prod(self.input_shape)
        start = self._taken_probe_image().ravel()
        norm = float(np.linalg.norm(start))
        if norm == 0.0:
            start = self._probe().ravel()
            norm = float(np.linalg.norm(start))
        start /= norm
        buffer = np.empty(self.input_shape, dtype=DTYPE)

        def apply(vector: np.ndarray) -> np.ndarray:
            self._normal(vector.astype(DTYPE, copy=False).reshape(self.input_shape), buffer)
            return buffer.ravel().copy()

        normal = scipy.sparse.linalg.LinearOperator((size, size), matvec=apply, dtype=DTYPE)
        values, vectors = scipy.sparse.linalg.eigsh(
            normal,
            k=count + 1,
            which="LA",
            tol=rtol,
            v0=start,
            ncv=min(size, lanczos_basis_size(count)),
        )
        order = np.argsort(values)[::-1]
        top = np.ascontiguousarray(vectors[:, order[:count]].T, dtype=DTYPE)
        return values[order].astype(np.float64), top.reshape(count, *self.input_shape)

    def _probe(self) -> np.ndarray:
        return np.random.default_rng(12345).standard_normal(self.input_shape).astype(DTYPE)

    def _taken_probe_image(self) -> np.ndarray:
        """AᵀA of the seeded probe: the one `fingerprint()` kept, handed over and no longer
        held, or evaluated now."""
        image, self._probe_image = self._probe_image, None
        if image is None:
            image = np.empty(self.input_shape, dtype=DTYPE)
            self._normal(self._probe(), image)
        return image

    def fingerprint(self) -> str:
        """SHA-256 (hex) of what the operator computes: its class, shapes and zcam's version,
        and the bytes of AᵀA applied to a seeded random probe. Two operators with the same
        fingerprint give bit-identical results on that probe, which for different linear maps
        is not a coincidence that happens; one normal evaluation, cached. The image is kept
        until the next Lanczos solve starts from it (or finds its eigenpairs on disk)."""
        if self._fingerprint is None:
            image = self._taken_probe_image()
            digest = hashlib.sha256()
            digest.update(f"{type(self).__name__};{self.input_shape};{self.output_shape};".encode())
            digest.update(f"zcam{software_version()};".encode())
            digest.update(image.tobytes())
            self._fingerprint = digest.hexdigest()
            self._probe_image = image
        return self._fingerprint

    def norm_estimate(self, **options: Any) -> float:
        """‖A‖ = √lipschitz()."""
        return math.sqrt(self.lipschitz(**options))

    def _power_iteration(
        self, rtol: float, max_iterations: int, seed: int
    ) -> tuple[float, np.ndarray]:
        x = np.random.default_rng(seed).standard_normal(self.input_shape).astype(DTYPE)
        x /= np.linalg.norm(x)
        image = np.empty_like(x)
        estimate = 0.0
        for _ in range(max_iterations):
            self._normal(x, image)
            previous, estimate = estimate, float(np.linalg.norm(image))
            if estimate == 0.0:
                return 0.0, x
            np.multiply(image, 1.0 / estimate, out=x)
            if abs(estimate - previous) <= rtol * estimate:
                break
        if x.sum(dtype=np.float64) < 0:
            np.negative(x, out=x)
        return estimate, x


def lanczos_basis_size(count: int) -> int:
    """ARPACK's Lanczos basis for `count` eigenvectors and the next eigenvalue: 2·count + 3
    vectors up to count 4, count + 7 above (`LinearOperator._lanczos`)."""
    return count + 3 + min(count, 4)


def fft_shape(kernel_shape: Sequence[int]) -> Shape:
    """L = next_fast_len(N_k, real=True) per axis."""
    return tuple(scipy.fft.next_fast_len(int(n), real=True) for n in kernel_shape)


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity: taskset, a container's cpuset), which
    can be fewer than the machine's `os.cpu_count()`; the default number of FFT threads."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # no affinity on macOS and Windows
        return os.cpu_count() or 1


def _fft_workers(workers: int | None) -> int:
    count = usable_cores() if workers is None else workers
    if count < 1:
        raise InputError(f"workers: expected ≥ 1, got {count}")
    return count


def _in_place(transform, values: np.ndarray, axis: int, workers: int) -> None:
    """Apply a complex-to-complex scipy.fft `transform` along `axis` of `values`, in place."""
    result = transform(values, axis=axis, overwrite_x=True, workers=workers)
    if not np.shares_memory(result, values):
        values[...] = result


def kernel_spectrum(kernel: np.ndarray, fft_shape: Shape, workers: int) -> np.ndarray:
    """rfftn of the kernel zero-padded to `fft_shape`, complex64, built plane by plane.

    Each kernel plane is transformed in 2D into its slot of the spectrum, then the z axis in
    place, so nothing beyond the spectrum and one plane is ever held.
    """
    lz, ly, lx = fft_shape
    spectrum = np.zeros((lz, ly, lx // 2 + 1), dtype=np.complex64)
    for j, plane in enumerate(kernel):
        spectrum[j] = scipy.fft.rfft2(plane, s=(ly, lx), workers=workers)
    _in_place(scipy.fft.fft, spectrum, 0, workers)
    return spectrum


class ConvolutionOperator(LinearOperator):
    """A: t (scene, N_t) → valid part of t * k̄ (measurement, N_i = N_k − N_t + 1), via FFTs at L.

    Only K = rfftn(k̄) at L (complex64) and one complex work array of the same shape are held.
    The transforms are pruned, one axis at a time in the work array: the input occupies only
    N_in of L per axis and only the valid window of the output is read, so the x transforms run
    over the input's (or output's) rows, the y transforms over its planes, and only the z
    transform over the whole array. The adjoint (a correlation) is the same valid convolution
    of the reversed data, reversed: (Aᵀ y) = rev(valid(rev(y) * k̄)), with the output window at
    N_i − 1, so conj(K) is never stored.
    """

    def __init__(
        self, kernel: np.ndarray, scene_shape: Sequence[int], *, workers: int | None = None
    ) -> None:
        kernel = np.asarray(kernel)
        if kernel.ndim != 3:
            raise InputError(f"kernel: expected a 3D array, got shape {kernel.shape}")
        kernel = checked("ConvolutionOperator", "kernel", kernel, kernel.shape)
        scene = tuple(int(n) for n in scene_shape)
        if len(scene) != 3 or not all(
            1 <= n <= k for n, k in zip(scene, kernel.shape, strict=True)
        ):
            raise InputError(
                f"scene_shape: expected 3 sizes from 1 to the kernel's {kernel.shape}, got {scene}"
            )
        super().__init__(scene, tuple(k - n + 1 for k, n in zip(kernel.shape, scene, strict=True)))
        self.kernel_shape: Shape = kernel.shape
        self.fft_shape: Shape = fft_shape(kernel.shape)
        self.workers = _fft_workers(workers)
        self._spectrum = kernel_spectrum(kernel, self.fft_shape, self.workers)
        self._work = np.empty_like(self._spectrum)
        self._spectrum_peak = max(float(np.abs(plane).max()) for plane in self._spectrum)

    @classmethod
    def for_model(
        cls,
        mask: Mask,
        measurement: MeasurementGrid,
        scene: SceneGrid,
        *,
        falloff: bool = True,
        workers: int | None = None,
        **kernel_options: Any,
    ) -> ConvolutionOperator:
        """The operator of `recon.kernel.kernel(mask, measurement, scene, falloff=...)`."""
        values = build_kernel(mask, measurement, scene, falloff=falloff, **kernel_options)
        return cls(values, scene.shape, workers=workers)

    def lipschitz_bound(self) -> float:
        """max |K|² over the spectrum at L: an upper bound on ‖A‖² (A is a window of the
        circular convolution at L, whose norm is max |K|)."""
        return self._spectrum_peak**2

    def _valid_convolution(self, values: np.ndarray, out: np.ndarray, reverse: bool) -> None:
        """out = valid(values * k̄), values at offset 0; both reversed on every axis if `reverse`."""
        work, workers = self._work, self.workers
        lx = self.fft_shape[2]
        nz, ny, nx = values.shape
        oz, oy, ox = out.shape
        flip = slice(None, None, -1) if reverse else slice(None)
        source = values[flip, flip, flip]
        work[nz:] = 0.0
        work[:nz, ny:] = 0.0
        for z in range(nz):
            work[z, :ny] = scipy.fft.rfft(source[z], n=lx, axis=1, workers=workers)
        _in_place(scipy.fft.fft, work[:nz], 1, workers)
        _in_place(scipy.fft.fft, work, 0, workers)
        np.multiply(work, self._spectrum, out=work)
        _in_place(scipy.fft.ifft, work, 0, workers)
        window = work[nz - 1 : nz - 1 + oz]
        _in_place(scipy.fft.ifft, window, 1, workers)
        target = out[flip, flip, flip]
        for z in range(oz):
            rows = scipy.fft.irfft(
                window[z, ny - 1 : ny - 1 + oy], n=lx, axis=1, workers=workers, overwrite_x=True
            )
            target[z] = rows[:, nx - 1 : nx - 1 + ox]

    def _forward(self, x: np.ndarray, out: np.ndarray) -> None:
        self._valid_convolution(x, out, reverse=False)

    def _adjoint(self, y: np.ndarray, out: np.ndarray) -> None:
        self._valid_convolution(y, out, reverse=True)


class PlaneSubset(LinearOperator):
    """S_z ∘ A: the planes `planes` (indices along axis 0 of A's output) of A's measurement."""

    def __init__(self, operator: LinearOperator, planes: Sequence[int]) -> None:
        chosen = [int(p) for p in planes]
        n_planes = operator.output_shape[0]
        if (
            not chosen
            or len(set(chosen)) != len(chosen)
            or not all(0 <= p < n_planes for p in chosen)
        ):
            raise InputError(
                f"planes: expected distinct plane indices in [0, {n_planes}), got {list(planes)}"
            )
        super().__init__(operator.input_shape, (len(chosen), *operator.output_shape[1:]))
        self.operator = operator
        self.planes = np.array(chosen, dtype=np.intp)
        self._full_forward = np.empty(operator.output_shape, dtype=DTYPE)
        self._full_adjoint = np.zeros(operator.output_shape, dtype=DTYPE)

    def _forward(self, x: np.ndarray, out: np.ndarray) -> None:
        self.operator._forward(x, self._full_forward)
        np.take(self._full_forward, self.planes, axis=0, out=out)

    def _adjoint(self, y: np.ndarray, out: np.ndarray) -> None:
        self._full_adjoint[self.planes] = y
        self.operator._adjoint(self._full_adjoint, out)


class Composed(LinearOperator):
    """outer ∘ inner: x → outer(inner(x)), adjoint innerᵀ(outerᵀ(y))."""

    def __init__(self, outer: LinearOperator, inner: LinearOperator) -> None:
        if outer.input_shape != inner.output_shape:
            raise InputError(
                f"Composed: outer input shape {outer.input_shape} must equal inner output "
                f"shape {inner.output_shape}"
            )
        super().__init__(inner.input_shape, outer.output_shape)
        self.outer, self.inner = outer, inner
        self._middle = np.empty(inner.output_shape, dtype=DTYPE)

    def _forward(self, x: np.ndarray, out: np.ndarray) -> None:
        self.inner._forward(x, self._middle)
        self.outer._forward(self._middle, out)

    def _adjoint(self, y: np.ndarray, out: np.ndarray) -> None:
        self.outer._adjoint(y, self._middle)
        self.inner._adjoint(self._middle, out)


class DotTestError(AssertionError):
    """`dottest` found ⟨A x, y⟩ ≠ ⟨x, Aᵀ y⟩ beyond its tolerance: the adjoint is wrong."""


def dottest(
    operator: LinearOperator,
    *,
    rng: np.random.Generator | int | None = None,
    rtol: float | None = 1e-5,
) -> float:
    """The dot test of `operator`: the relative mismatch of ⟨A x, y⟩ and ⟨x, Aᵀ y⟩.

    x (`input_shape`) and y (`output_shape`) are drawn twice from `rng` (a Generator, a seed,
    or None for fresh entropy) and passed as float32: once uniform in [0, 1), where inner
    products do not cancel, so a wrong scale or a missing term of the adjoint shows in full;
    once standard normal, so a wrong sign or a misplaced entry cannot average out. The inner
    products are taken in float64, and each mismatch is

        |⟨A x, y⟩ − ⟨x, Aᵀ y⟩| / max(‖A x‖ ‖y‖, ‖x‖ ‖Aᵀ y‖)

    (at most 2 by Cauchy–Schwarz, whatever `adjoint` computes; 0 for a true adjoint up to
    rounding, and when both sides vanish). The operators of this module score about 1e-9 to
    1e-7 in float32.

    Returns the larger of the two mismatches. Raises `DotTestError` (an AssertionError, so a
    test reports it as a failure) when it exceeds `rtol`; `rtol=None` only measures.
    """
    generator = np.random.default_rng(rng)
    mismatches = []
    for draw in (generator.random, generator.standard_normal):
        x = draw(operator.input_shape).astype(operator.dtype)
        y = draw(operator.output_shape).astype(operator.dtype)
        ax = operator.forward(x).astype(np.float64)
        aty = operator.adjoint(y).astype(np.float64)
        lhs = float(np.vdot(ax, y.astype(np.float64)))
        rhs = float(np.vdot(x.astype(np.float64), aty))
        scale = max(
            float(np.linalg.norm(ax) * np.linalg.norm(y)),
            float(np.linalg.norm(x) * np.linalg.norm(aty)),
        )
        mismatches.append(abs(lhs - rhs) / scale if scale > 0 else 0.0)
    mismatch = max(mismatches)
    if rtol is not None and not mismatch <= rtol:
        raise DotTestError(
            f"{type(operator).__name__}: dot test failed: ⟨A x, y⟩ and ⟨x, Aᵀ y⟩ differ by "
            f"{mismatch:.3g} relative (uniform draw {mismatches[0]:.3g}, normal draw "
            f"{mismatches[1]:.3g}), above rtol {rtol:g}: the adjoint does not match forward"
        )
    return mismatch
