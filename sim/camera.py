"""The virtual camera: renders the scene at the emulated stage's true gap and drift.

It satisfies rig.camera.Camera structurally (this module does not import rig). At each capture
it reads the true carriage travel from `carriage_mm()` (the emulator's physical position, steps
error and backlash included), maps it to the true gap and drift with the `Truth`, renders the
noiseless frame and exposes it through the sensor model (sim.sensor) with the camera's exposure
(s) and gain. `capture(n)` returns the float32 mean of n noisy frames, or with `raw=True` and
n = 1 the frame in its integer dtype. Noiseless frames are cached by (true gap, drift), the most
recent FRAME_CACHE_BYTES of them, so a capture at a position already rendered for the present
scene renders nothing; setting a scene equal to the present one (same points and weights, same
plane objects) keeps the cache.

Faults (config.sim.CameraFaults), by capture number counted from 0:
- dropped: no frame; after frame_timeout_s · time_scale it raises `FrameTimeout`;
- stale: the previously delivered frame again (the previous position's image), once, with
  `frame_counter` unchanged;
- saturated: the signal is multiplied by 1000 before exposure, so the frame clips.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import numpy as np

from zcam.config.camera import SimCamera
from zcam.config.errors import InputError
from zcam.config.profile import Profile
from zcam.config.sim import SimSettings
from zcam.recon.masks import mask_from_settings
from zcam.sim.render import Renderer, SensorGeometry
from zcam.sim.scenes import Scene, point_source, scene_from_settings
from zcam.sim.sensor import SensorModel
from zcam.sim.truth import Truth

SATURATION_FACTOR = 1000.0
FRAME_CACHE_BYTES = 64 * 2**20


class FrameTimeout(TimeoutError):
    """No frame within the frame timeout (the rig wraps it in its CameraTimeout)."""


class VirtualCamera:
    """A simulated camera behind the mask, on the emulated stage."""

    name = "sim"

    def __init__(
        self,
        profile: Profile,
        carriage_mm: Callable[[], float],
        truth: Truth,
        scene: Scene | None = None,
        base_dir: Path | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self._sim = profile.sim or SimSettings()
        camera = profile.camera if isinstance(profile.camera, SimCamera) else SimCamera()
        self._frame_timeout_s = camera.frame_timeout_s
        self._gain = camera.gain
        self._exposure_s = profile.plan.exposure_s
        self._carriage_mm = carriage_mm
        self.truth = truth
        self._renderer = Renderer(
            mask_from_settings(profile.mask, base_dir),
            SensorGeometry.from_settings(profile.sensor),
            self._sim.render,
        )
        self._sensor = SensorModel(self._sim.noise, profile.sensor.bit_depth)
        self._scene = scene if scene is not None else scene_from_settings(self._sim.scene, base_dir)
        self._rng = np.random.default_rng([self._sim.seed, 0xCA])
        self._sleep = sleep
        self._open = False
        self._captures = 0
        self._shutter_closed = False
        self._frames = 0
        self._last_raw: np.ndarray | None = None
        self._frames_by_position: OrderedDict[tuple[float, float, float], np.ndarray] = (
            OrderedDict()
        )
        self._renders = 0

    @property
    def shape(self) -> tuple[int, int]:
        """Frame shape (rows, columns)."""
        return self._renderer.sensor.shape

    @property
    def dtype(self) -> np.dtype:
        """Raw frame dtype."""
        return self._sensor.dtype

    @property
    def live(self) -> bool:
        """A live camera's stand-in: its frames can be stale (`stale_captures`)."""
        return True

    @property
    def frame_counter(self) -> int:
        """Frames delivered since `open` (a stale frame does not count)."""
        return self._frames

    @property
    def render_count(self) -> int:
        """Noiseless frames rendered so far (captures served from the cache do not count)."""
        return self._renders

    @property
    def sensor_model(self) -> SensorModel:
        return self._sensor

    def open(self) -> None:
        self._open = True
        self._frames = 0

    def close(self) -> None:
        self._open = False

    def set_exposure(self, exposure_s: float) -> float:
        if not exposure_s > 0:
            raise InputError(f"exposure_s: expected > 0, got {exposure_s}")
        self._exposure_s = float(exposure_s)
        return self._exposure_s

    def exposure(self) -> float:
        return self._exposure_s

    def set_gain(self, gain: float) -> float:
        if not gain >= 0:
            raise InputError(f"gain: expected >= 0, got {gain}")
        self._gain = float(gain)
        return self._gain

    def gain(self) -> float:
        return self._gain

    def set_shutter(self, closed: bool) -> None:
        """Close (dark frames: dark offset and noise only) or open the simulated shutter."""
        self._shutter_closed = bool(closed)

    def set_scene(self, scene: Scene) -> None:
        """Render another scene from now on (a measurement scene, or the calibration source)."""
        if not _same_scene(scene, self._scene):
            self._scene = scene
            self._frames_by_position.clear()

    def set_point_source(self, depth_mm: float) -> None:
        """Render one point source on the axis at `depth_mm` (calibration stacks)."""
        self.set_scene(point_source(depth_mm))

    def irradiance(self) -> np.ndarray:
        """The noiseless frame at the stage's present true position (mean irradiance, float32)."""
        gap_mm = self.truth.true_gap_mm(self._carriage_mm())
        drift = self.truth.drift_px(gap_mm)
        key = (gap_mm, *drift)
        cache = self._frames_by_position
        if key in cache:
            cache.move_to_end(key)
            return cache[key]
        frame = self._renderer.render(self._scene, gap_mm, drift, self.truth.tilt)
        self._renders += 1
        cache[key] = frame
        while len(cache) > 1 and len(cache) * frame.nbytes > FRAME_CACHE_BYTES:
            cache.popitem(last=False)
        return frame

    def capture(self, n_average: int = 1, raw: bool = False) -> np.ndarray:
        """Mean of `n_average` frames (float32), or one raw frame in `dtype` with `raw=True`."""
        if not self._open:
            raise RuntimeError("sim camera: capture before open()")
        if n_average < 1 or (raw and n_average != 1):
            raise InputError(f"n_average: expected >= 1 (exactly 1 with raw=True), got {n_average}")
        index = self._captures
        self._captures += 1
        faults = self._sim.camera_faults
        if index in faults.drop_captures:
            self._sleep(self._frame_timeout_s * self._sim.time_scale)
            raise FrameTimeout(
                f"sim camera: no frame within {self._frame_timeout_s} s (capture {index})"
            )
        if index in faults.stale_captures and self._last_raw is not None:
            stale = self._last_raw.copy()
            return stale if raw else stale.astype(np.float32)
        signal = np.zeros(self.shape, np.float32) if self._shutter_closed else self.irradiance()
        if index in faults.saturate_captures:
            signal = signal * np.float32(SATURATION_FACTOR)
        self._sleep(self._exposure_s * n_average * self._sim.time_scale)
        total = np.zeros(self.shape, dtype=np.float64)
        for _ in range(n_average):
            frame = self._sensor.expose(signal, self._exposure_s, self._gain, self._rng)
            total += frame
            self._frames += 1
        self._last_raw = frame
        return frame.copy() if raw else (total / n_average).astype(np.float32)

    def discard(self, n_frames: int) -> None:
        """Drop `n_frames` buffered frames (nothing is rendered)."""
        if n_frames < 0:
            raise InputError(f"n_frames: expected >= 0, got {n_frames}")
        self._frames += n_frames


def _same_scene(a: Scene, b: Scene) -> bool:
    """Whether two scenes render alike: equal points and weights, the same plane objects."""
    return a is b or (
        a.planes == b.planes
        and np.array_equal(a.positions_mm, b.positions_mm)
        and np.array_equal(a.weights, b.weights)
    )
