"""`zcam live` in a real browser: headless Chromium driven by Selenium (issue 27).

The rig is the simulated bench: `zcam sim serve grbl` in a process of its own (set up over its
pty as a user would, as tests/test_readme_bench.py does), the virtual camera rendering a point
source 100 mm out at the stage's reading, and `zcam live` as a real subprocess on a free port,
whose printed address the browser opens. The tests that judge motion by the controller's true
position (a stop's deceleration, a command that holds the port) serve the same emulator in the
test process instead (tests/test_bringup.py's bench: the profile's rates, resetting when its
port opens), so its position can be sampled. Everything is decided by events: the tests wait
for states of the page's DOM (explicit waits) and of the emulator, never for a time.

Independent checks: the centroid and width against the simulator's noiseless render at the
frame's reading (scipy's center of mass and second moments), the frames' mean against the
sensor model's expected ADU at each exposure, a jog against the reading `zcam stage status`
gets through the port's owner, a followed run against its journal and its stored frames, a stop
against the emulator's sampled position, and the lock file for who owns the port.

Screenshots of the page idle, while the stage moves and while it follows a run are kept as
test figures (conftest's `keep_figure`: test-figures/ or $ZCAM_TEST_FIGURES).
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import serial
from selenium import webdriver
from selenium.common.exceptions import TimeoutException
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.support.ui import WebDriverWait

from zcam.config.profile import load_profile
from zcam.rig.devices import ownership
from zcam.rig.live.analysis import frame_stats, point_source, preview
from zcam.rig.live.feed import LiveFrame
from zcam.rig.storage.runs import open_run, read_journal
from zcam.sim.emulators import grbl_emulator_settings
from zcam.sim.grbl import GrblEmulator

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")

CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1400,1500",
)
WAIT_S = 90.0
SHOWN = ("connection", "message", "frame-seq", "stage-mode", "stage-action", "stage-last")
SHOWN += ("camera-error", "run-status", "run-note", "run-problems")
BOARD_SETUP = ("$22=1", "$20=1", "$21=1", "$102=800")
STEP_MM = 1 / 800
READING_OFFSET_MM = 13.0
"""Reading = MPos + 13: homing toward positive to home_position_mm 12 with a 1 mm pull-off."""
PROFILE = """
[mask]
kind = "mseq"
order = 8
pitch_mm = 0.03

[sensor]
pixel_pitch_mm = 0.0768
shape = [114, 171]
bit_depth = 12

[geometry]
gap_at_stage_zero_mm = 0.0

[plan]
gap_near_mm = 5.0
gap_far_mm = 10.0
n_positions = {n_positions}
exposure_s = 0.005
overshoot_mm = 0.05
settle_s = 0.0

[stage]
kind = "grbl"
port = "{port}"
steps_per_mm = 800.0
soft_limits_mm = [4.0, 11.0]
home_direction = "positive"
home_position_mm = 12.0
{rates}
[stage.controller_settings]
"$20" = 1
"$21" = 1
"$22" = 1
{homing}
[camera]
kind = "sim"

[sim]
seed = 0
time_scale = {time_scale}

[sim.noise]
full_well_e = 20000.0
read_noise_e = 5.0528

[sim.truth]
gap_error_mm = 0.2
drift_px = 3.0

[sim.scene]
kind = "points"
positions_mm = [[0.0, 0.0, 100.0]]
weights = [100.0]
"""
SLOW_MM_S, SLOW_ACCEL_MM_S2 = 1.0, 10.0
CREEP_MM_S = 0.2
"""A move across the soft range at this speed (the controller homes at its own rates) lasts
40 s: the command that makes it holds the port all that while."""
FAST_HOMING = '"$24" = 600.0\n"$25" = 1200.0\n'


def write_profile(
    path: Path,
    port: str,
    *,
    n_positions: int = 8,
    time_scale: float = 1.0,
    speed_mm_s: float | None = None,
) -> Path:
    """The bench profile on `port`; `time_scale` stretches the virtual camera's 5 ms exposure
    (a run's frames then take their time without saturating); `speed_mm_s` sets the stage's
    speed (with SLOW_ACCEL_MM_S2, and fast homing) instead of the profile's default."""
    rates = homing = ""
    if speed_mm_s is not None:
        rates = f"max_speed_mm_s = {speed_mm_s}\naccel_mm_s2 = {SLOW_ACCEL_MM_S2}\n"
        homing = FAST_HOMING
    text = PROFILE.format(
        port=port, n_positions=n_positions, time_scale=time_scale, rates=rates, homing=homing
    )
    path.write_text(text, encoding="utf-8")
    return path


def zcam(*argv: str, **kwargs: Any) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "zcam", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def stage_status(profile: Path) -> dict[str, Any]:
    """`zcam stage PROFILE status --json`, through whatever owns the port."""
    done = subprocess.run(
        [sys.executable, "-m", "zcam", "stage", str(profile), "status", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    status: dict[str, Any] = json.loads(done.stdout)
    return status


class SimServe:
    """`zcam sim serve grbl` in its own process, set up once over its pty as a user would."""

    def __init__(self) -> None:
        self.process = zcam("sim", "serve", "grbl", "--time-scale", "0.02")
        try:
            assert self.process.stdout is not None
            self.port = self.process.stdout.readline().strip()
            assert self.port.startswith("/dev/"), self.port
            with serial.Serial(self.port, 115200, timeout=10.0) as link:
                banner = link.read_until(b"for help]\r\n")  # it resets as its port opens
                assert banner.endswith(b"for help]\r\n"), banner
                for line in BOARD_SETUP:
                    link.write(line.encode() + b"\r\n")
                    assert link.read_until(b"ok\r\n").endswith(b"ok\r\n"), line
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        self.process.terminate()
        self.process.communicate(timeout=30)


def slow_emulator(tmp_path: Path, speed_mm_s: float) -> tuple[GrblEmulator, Path]:
    """The bench's emulator in this process at `speed_mm_s`, resetting when its port opens,
    and the profile on its pty."""
    template = write_profile(tmp_path / "template.toml", "/dev/null", speed_mm_s=speed_mm_s)
    settings = load_profile(template).stage
    emulator = GrblEmulator(grbl_emulator_settings(settings, auto_reset=True))
    emulator.start()
    return emulator, write_profile(tmp_path / "rig.toml", emulator.port, speed_mm_s=speed_mm_s)


class Live:
    """`zcam live PROFILE --port 0` as a subprocess: its address, its log, Ctrl-C to end it."""

    def __init__(self, profile: Path, log: Path) -> None:
        self.profile = profile
        self.log = log
        self._log_file = log.open("w", encoding="utf-8")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "zcam", "live", str(profile), "--port", "0"],
            stdout=subprocess.PIPE,
            stderr=self._log_file,
            text=True,
        )
        assert self.process.stdout is not None
        self.url = self.process.stdout.readline().strip()
        if not (self.url.startswith("http://127.0.0.1:") and "/?token=" in self.url):
            self.close()
            pytest.fail(f"zcam live printed {self.url!r}: {log.read_text()}", pytrace=False)
        self.base, self.token = self.url.split("/?token=")

    def close(self) -> int:
        """Ctrl-C: the page's server ends, the port is given back; the exit code."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._log_file.close()
        return self.process.returncode


def http_status(url: str, headers: dict[str, str] | None = None, data: bytes | None = None) -> int:
    request = urllib.request.Request(url, data=data, headers=headers or {})
    try:
        with urllib.request.urlopen(request, timeout=60) as response:
            return int(response.status)
    except urllib.error.HTTPError as error:
        return int(error.code)


class Page:
    """The page in the browser, with explicit waits for its DOM states."""

    def __init__(self, driver: webdriver.Chrome, url: str) -> None:
        self.driver = driver
        driver.get(url)
        self.wait(lambda: self.js("return document.body.dataset.connected") == "yes", "connected")

    def js(self, script: str, *args: Any) -> Any:
        return self.driver.execute_script(script, *args)

    def text(self, element_id: str) -> str:
        return str(self.js("return document.getElementById(arguments[0]).textContent", element_id))

    def texts(self, *ids: str) -> list[str]:
        """Several elements' texts read at one moment (from one painted frame)."""
        script = "return arguments[0].map((id) => document.getElementById(id).textContent)"
        return [str(t) for t in self.js(script, list(ids))]

    def wait(self, condition: Callable[[], Any], what: str) -> Any:
        """Wait for `condition`; on a timeout, fail saying what the page showed."""

        def check(_driver: Any) -> Any:
            return condition()

        try:
            return WebDriverWait(self.driver, WAIT_S, poll_frequency=0.05).until(check, what)
        except TimeoutException:
            pytest.fail(f"waited {WAIT_S} s for {what}; {self.describe()}", pytrace=False)

    def describe(self) -> str:
        """What the page shows and what its console said (for a failure's message)."""
        shown = dict(zip(SHOWN, self.texts(*SHOWN), strict=True))
        console = [entry["message"] for entry in self.driver.get_log("browser")]
        return f"the page showed {shown}; its console: {console}"

    def click(self, element_id: str) -> None:
        script = "return document.getElementById(arguments[0]).disabled"
        self.wait(lambda: not self.js(script, element_id), f"{element_id} enabled")
        self.js("document.getElementById(arguments[0]).click()", element_id)

    def type(self, element_id: str, value: str) -> None:
        self.js("document.getElementById(arguments[0]).value = arguments[1]", element_id, value)

    def frames(self) -> int:
        return int(self.js("return Number(document.body.dataset.frames || 0)"))

    def next_frame(self) -> None:
        """Wait until a frame newer than the one shown now has been painted."""
        seen = self.frames()
        self.wait(lambda: self.frames() > seen, "a new frame")

    def stage_idle(self) -> None:
        self.wait(lambda: self.text("stage-action") == "idle", "the stage idle")

    def message(self) -> str:
        return self.text("message")

    def request(self, button: str, expect: str = "") -> str:
        """Click a button that posts a request; the page's message once the reply is in."""
        self.js("document.getElementById('message').textContent = ''")
        self.click(button)
        self.wait(lambda: self.message() != "", f"the reply to {button}")
        text = self.message()
        assert expect in text, text
        return text

    def home(self) -> None:
        if self.text("stage-homed") != "yes":
            self.request("btn-home", "homing")
            self.stage_idle()
            self.wait(lambda: self.text("stage-homed") == "yes", "homed")

    def move_to(self, reading_mm: float) -> None:
        self.type("move-reading", str(reading_mm))
        self.request("btn-move", "moving to")
        self.stage_idle()
        self.wait(lambda: self.text("stage-reading") == f"{reading_mm:.4f}", f"at {reading_mm}")

    def screenshot(self, path: Path) -> Path:
        self.driver.save_screenshot(str(path))
        return path


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[webdriver.Chrome]:
    """Headless Chromium, or a skip where it or chromedriver is not installed."""
    if CHROMIUM is None or CHROMEDRIVER is None:
        pytest.skip(
            "headless Chromium and chromedriver are needed "
            "(apt-get install chromium chromium-driver, as .ci/run does)"
        )
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('chromium')}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=options, service=Service(str(CHROMEDRIVER)))
    yield driver
    driver.quit()


class Bench:
    """`zcam sim serve grbl`, a profile on its pty and `zcam live` on it."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.emulator = SimServe()
        self.profile = write_profile(folder / "rig.toml", self.emulator.port)
        try:
            self.live = Live(self.profile, folder / "live.log")
        except BaseException:
            self.emulator.close()
            raise

    def close(self) -> None:
        code = self.live.close()
        self.emulator.close()
        assert code == 130, self.live.log.read_text()


@pytest.fixture(scope="module")
def bench(browser: webdriver.Chrome, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bench]:
    rig = Bench(tmp_path_factory.mktemp("live-bench"))
    yield rig
    rig.close()


@pytest.fixture
def page(bench: Bench, browser: webdriver.Chrome) -> Page:
    return Page(browser, bench.live.url)


def test_frame_figures_match_numpy_at_full_depth() -> None:
    rng = np.random.default_rng(7)
    frame = rng.integers(0, 4096, size=(60, 90), dtype=np.uint16)
    frame[3, 4] = frame[10, 20] = 4095
    stats = frame_stats(frame, 12)
    assert (stats.min_adu, stats.max_adu) == (frame.min(), frame.max())
    assert stats.mean_adu == pytest.approx(frame.mean(), rel=1e-12)
    assert stats.saturated_px == np.count_nonzero(frame >= 4095)
    counts, _ = np.histogram(frame, bins=1024, range=(0, 4096))
    assert stats.bin_adu == 4 and np.array_equal(stats.histogram, counts)
    eight = frame_stats((frame >> 4).astype(np.uint8), 8)
    assert np.array_equal(eight.histogram, np.bincount((frame >> 4).ravel(), minlength=256))


def test_the_point_source_is_the_centroid_and_spread_above_the_border_background() -> None:
    rows, cols = np.indices((120, 160))
    blob = 900.0 * np.exp(-((cols - 71.3) ** 2 / (2 * 9.0**2) + (rows - 52.8) ** 2 / (2 * 6.0**2)))
    frame = np.rint(64.0 + blob).astype(np.uint16)
    source = point_source(frame, pixel_pitch_mm=0.01)
    assert source is not None
    assert (source.x_px, source.y_px) == (
        pytest.approx(71.3, abs=0.02),
        pytest.approx(52.8, abs=0.02),
    )
    assert (source.sigma_x_px, source.sigma_y_px) == (
        pytest.approx(9.0, abs=0.05),
        pytest.approx(6.0, abs=0.05),
    )
    assert source.width_px == pytest.approx(np.hypot(9.0, 6.0), abs=0.05)
    assert source.x_mm == pytest.approx((71.3 - 79.5) * 0.01, abs=2e-4)
    assert source.background_adu == 64.0 and (source.peak_x_px, source.peak_y_px) == (71, 53)
    assert point_source(np.full((40, 40), 64, np.uint16), 0.01) is None  # no light


def test_the_preview_is_block_means_with_a_bit_for_every_saturated_block() -> None:
    rng = np.random.default_rng(3)
    frame = rng.integers(100, 3000, size=(64, 96), dtype=np.uint16)
    frame[5, 7] = frame[40, 90] = 4095
    shown = preview(frame, 4, 100.0, 4095.0, 4095)
    means = frame.reshape(16, 4, 24, 4).mean(axis=(1, 3))
    expected = np.clip((means - 100.0) * 255.0 / 3995.0, 0, 255)
    assert shown.gray.shape == (16, 24)
    assert np.abs(shown.gray.astype(float) - expected).max() <= 0.5 + 255 / 3995 / 2
    bits = np.unpackbits(np.frombuffer(shown.saturated_bits, np.uint8))[: 16 * 24].reshape(16, 24)
    assert set(zip(*np.nonzero(bits), strict=True)) == {(1, 1), (10, 22)}


def test_a_taken_address_is_refused_in_one_line_before_any_device_opens() -> None:
    with socket.create_server(("0.0.0.0", 0)) as taken:
        port = taken.getsockname()[1]
        command = ["zcam", "live", "sim-point", "--host", "0.0.0.0", "--port", str(port)]
        done = subprocess.run(
            [sys.executable, "-m", *command],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert done.returncode == 2 and done.stdout == ""  # no address printed
    warning, refusal = done.stderr.splitlines()
    assert warning.startswith("zcam: warning: --host 0.0.0.0: the page is reachable from other")
    assert refusal.startswith(f"zcam: --host 0.0.0.0 --port {port}: cannot listen there (")
    log = os.environ.get("ZCAM_SIM_TRUE_GAP_LOG", "")
    assert log and not Path(log).exists()  # no simulated stage was opened (and closed)


def _wait_for(condition: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        assert time.monotonic() < deadline, f"waited {WAIT_S} s for {what}"
        time.sleep(0.01)


def test_a_followed_run_is_shown_from_its_creation_to_its_end_each_frame_verified(
    tmp_path: Path,
) -> None:
    """The follower keeps following a run that is created but not yet started (its lock is
    held), hands over each frame as its journal line appears, checked against its sha256, and
    stops once the lock is let go; a frame whose chunk does not match is listed, not shown."""
    from zcam.rig.live.follow import RunFollower
    from zcam.rig.plan import checked_plan
    from zcam.rig.storage.runs import RunWriter

    profile = load_profile("sim-point")
    plan = checked_plan(profile)
    run = tmp_path / "run"
    shown: list[LiveFrame] = []
    writer = RunWriter.create(run, profile, plan, (20, 30), np.dtype(np.uint16))
    follower = RunFollower(run, shown.append, lambda: None)
    follower.start()
    try:
        _wait_for(lambda: follower.progress()["status"] == "created", "the created run seen")
        assert follower.following  # created, not started: it goes on
        writer.begin_session("start", {})
        rng = np.random.default_rng(5)
        frames = [rng.integers(0, 4096, (20, 30), dtype=np.uint16) for _ in range(3)]
        for event, frame in zip(plan.frames, frames, strict=False):
            writer.write_frame(event, frame, {"commanded_mm": 5.0, "readback_mm": 5.0})
        _wait_for(lambda: len(shown) == 3, "three frames shown")
        writer.end_session("interrupted", "stopped")
    finally:
        writer.close()
    _wait_for(lambda: not follower.following, "the end of the run seen")
    assert [f.run.index for f in shown if f.run] == [e.index for e in plan.frames[:3]]
    assert all(np.array_equal(f.pixels, frame) for f, frame in zip(shown, frames, strict=True))
    assert follower.progress()["status"] == "interrupted"
    assert follower.progress()["n_done"] == 3 and follower.progress()["problems"] == []
    chunk = run / "frames.zarr" / "0" / "c" / str(plan.frames[1].index) / "0" / "0"
    chunk.write_bytes(bytes(len(chunk.read_bytes())))
    again: list[LiveFrame] = []
    second = RunFollower(run, again.append, lambda: None)
    second.start()
    _wait_for(lambda: not second.following, "the damaged run read")
    assert [f.run.index for f in again if f.run] == [plan.frames[0].index, plan.frames[2].index]
    assert second.progress()["problems"] == [f"frame {plan.frames[1].index}: checksum mismatch"]


def simulator(profile: Path, reading_mm: float) -> Any:
    """The virtual camera of the profile, rendering at `reading_mm` (the simulator's truth)."""
    from zcam.rig.devices.simulated import camera_at_reading

    camera, _ = camera_at_reading(load_profile(profile), lambda: reading_mm)
    return camera.virtual


def truth_moments(irradiance: np.ndarray) -> tuple[float, float, float]:
    """(x, y, RMS width) in px of a noiseless frame: its center of mass and second moments."""
    from scipy import ndimage

    y_px, x_px = ndimage.center_of_mass(irradiance)
    rows, cols = np.indices(irradiance.shape)
    total = irradiance.sum()
    spread = ((cols - x_px) ** 2 + (rows - y_px) ** 2) * irradiance
    return float(x_px), float(y_px), float(np.sqrt(spread.sum() / total))


@pytest.mark.slow
@pytest.mark.e2e
def test_the_page_loads_with_its_token_and_refuses_without(bench: Bench, page: Page) -> None:
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    live = bench.live
    assert page.text("profile-name").endswith("rig.toml")  # loaded, its script running
    token = {"X-Zcam-Token": live.token}
    host = live.base.removeprefix("http://")
    for path in ("/", "/?token=" + "0" * len(live.token), "/api/state", "/static/live.js"):
        assert http_status(live.base + path) == 403, path
    assert http_status(live.base + "/api/state", token) == 200
    assert http_status(f"{live.base}/static/live.js?token={live.token}") == 200
    jog = json.dumps({"op": "jog", "value": 0.1}).encode()
    elsewhere = {**token, "Origin": "http://elsewhere.example", "Content-Type": "application/json"}
    assert http_status(live.base + "/api/stage", elsewhere, jog) == 403
    rebound = {**token, "Host": f"elsewhere.example:{host.split(':')[1]}"}
    assert http_status(live.base + "/api/state", rebound) == 403
    with urllib.request.urlopen(
        urllib.request.Request(live.base + "/api/state", headers=token)
    ) as r:
        assert "access-control-allow-origin" not in {k.lower() for k in r.headers}
    origin = f"http://{host}"
    with connect(f"ws://{host}/ws?token={live.token}", origin=origin) as socket:  # type: ignore[arg-type]
        assert json.loads(socket.recv(timeout=WAIT_S))["type"] == "state"
    for url, where in (
        (f"ws://{host}/ws", origin),
        (f"ws://{host}/ws?token={live.token}", "http://elsewhere.example"),
    ):
        with pytest.raises(InvalidStatus) as refused:
            connect(url, origin=where)  # type: ignore[arg-type]
        assert refused.value.response.status_code == 403


@pytest.mark.slow
@pytest.mark.e2e
def test_a_frame_appears_and_its_centroid_matches_the_simulator(
    bench: Bench, page: Page, keep_figure: Callable[[Path, str], np.ndarray]
) -> None:
    page.next_frame()
    x, y, width, reading = page.texts("src-x-px", "src-y-px", "src-width-px", "frame-stage")
    truth_x, truth_y, truth_width = truth_moments(
        simulator(bench.profile, float(reading)).irradiance()
    )
    assert float(x) == pytest.approx(truth_x, abs=0.5)
    assert float(y) == pytest.approx(truth_y, abs=0.5)
    assert float(width) == pytest.approx(truth_width, abs=1.0)
    keep_figure(page.screenshot(bench.folder / "idle.png"), "live-idle.png")


@pytest.mark.slow
@pytest.mark.e2e
def test_jog_moves_the_stage_by_the_step_and_a_gap_below_the_safe_gap_is_refused(
    bench: Bench, page: Page
) -> None:
    page.home()
    page.move_to(7.5)
    before_mm = stage_status(bench.profile)["position_mm"]
    page.type("jog-step", "0.25")
    page.request("btn-jog-plus", "jog +0.2500 mm")
    page.stage_idle()
    after_mm = stage_status(bench.profile)["position_mm"]
    assert after_mm - before_mm == pytest.approx(0.25, abs=STEP_MM)
    page.wait(
        lambda: page.text("stage-reading") == f"{after_mm:.4f}", "the page at the new reading"
    )
    page.type("jog-step", "0.1")
    page.request("btn-jog-minus", "jog -0.1000 mm")
    page.stage_idle()
    back_mm = stage_status(bench.profile)["position_mm"]
    assert back_mm - after_mm == pytest.approx(-0.1, abs=STEP_MM)
    page.type("move-gap", "0.3")
    refusal = page.request("btn-gap", "refused: move to gap 0.3000 mm")
    assert "outside the soft limits [4.0, 11.0] mm" in refusal
    assert "below geometry.min_safe_gap_mm (0.5 mm)" in refusal
    assert stage_status(bench.profile)["position_mm"] == back_mm  # nothing was sent
    assert "move_to 0.3" not in bench.live.log.read_text()


@pytest.mark.slow
@pytest.mark.e2e
def test_exposure_set_on_the_page_changes_the_mean_as_the_sensor_model_says(
    bench: Bench, page: Page
) -> None:
    page.home()
    page.move_to(6.0)
    means = {}
    for exposure_s in (0.004, 0.008):
        page.type("exposure-s", str(exposure_s))
        page.request("btn-exposure", f"exposure {exposure_s:g} s")
        page.wait(
            lambda e=exposure_s: page.text("frame-exposure") == str(e), f"a frame at {exposure_s} s"
        )
        page.next_frame()
        mean, shown_s, reading = page.texts("stat-mean", "frame-exposure", "frame-stage")
        assert float(shown_s) == exposure_s
        camera = simulator(bench.profile, float(reading))
        gain = load_profile(bench.profile).camera.gain
        expected = camera.sensor_model.expected_adu(camera.irradiance(), exposure_s, gain).mean()
        assert float(mean) == pytest.approx(expected, rel=2e-3, abs=0.5)
        means[exposure_s] = float(mean)
    offset = load_profile(bench.profile).sim.noise.dark_offset_adu
    assert (means[0.008] - offset) / (means[0.004] - offset) == pytest.approx(2.0, rel=0.01)
    page.type("exposure-s", "-1")
    refusal = page.request("btn-exposure", "refused")
    assert "plan.exposure_s: expected greater than 0, got -1" in refusal
    assert page.text("camera-exposure") == "0.008"


def _shown_run_frames(page: Page) -> list[tuple[str, int, int, float]]:
    rows = page.js(
        "return [...document.querySelectorAll('#run-frames tbody tr')].map((r) => "
        "[r.dataset.kind, Number(r.dataset.index), Number(r.dataset.sequence), "
        "r.children[4].textContent])"
    )
    return [(str(k), int(i), int(s), float(m)) for k, i, s, m in rows]


@pytest.mark.slow
@pytest.mark.e2e
def test_a_run_by_zcam_acquire_is_followed_frame_by_frame_and_stopped_from_the_page(
    bench: Bench, page: Page, keep_figure: Callable[[Path, str], np.ndarray]
) -> None:
    page.home()
    run = bench.folder / "run1"
    n_positions = 16
    profile = write_profile(  # each frame's exposure takes 0.5 s
        bench.folder / "rig-run.toml", bench.emulator.port, n_positions=n_positions, time_scale=100
    )
    page.type("run-path", str(run))
    page.request("btn-follow", "following")
    acquire = zcam("acquire", str(profile), "--out", str(run))
    try:
        page.wait(
            lambda: len(_shown_run_frames(page)) >= 2 or acquire.poll() is not None,
            "two frames of the run shown",
        )
        if acquire.poll() is not None:
            log = bench.live.log.read_text()[-3000:]
            pytest.fail(f"the run ended first; {page.describe()}; zcam live said: {log}")
        keep_figure(page.screenshot(bench.folder / "following.png"), "live-following-a-run.png")
        page.request("btn-run-stop", "stopped")
        _, err = acquire.communicate(timeout=300)
    finally:
        if acquire.poll() is None:
            acquire.kill()
            acquire.communicate()
    assert acquire.returncode == 130, err
    assert "interrupted" in err and "--resume" in err
    page.wait(lambda: "interrupted" in page.text("run-status"), "the run shown interrupted")
    journal = read_journal(run / "journal.jsonl")
    assert 2 <= len(journal) < n_positions
    shown = _shown_run_frames(page)
    assert [(k, i, s) for k, i, s, _ in shown] == [
        (e["kind"], e["index"], e["sequence"]) for e in journal
    ]
    stored = open_run(run)
    assert stored.status == "interrupted" and stored.verify() == []
    for _, index, _, mean in shown:  # the page's mean of each frame is the stored frame's
        assert mean == pytest.approx(float(np.asarray(stored.frames[index]).mean()), abs=0.006)
    assert page.text("run-progress-text") == f"{len(journal)} of {n_positions}"
    resumed = subprocess.run(
        [sys.executable, "-m", "zcam", "acquire", str(profile), "--out", str(run), "--resume"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert resumed.returncode == 0, resumed.stderr
    done = open_run(run)
    assert done.status == "completed" and len(done.journal) == n_positions and done.verify() == []
    page.request("btn-live", "live")
    page.next_frame()
    assert page.text("frame-origin") == "(camera)"


class Watch:
    """The emulator's true position sampled every millisecond, and when '!' reached it."""

    def __init__(self, emulator: GrblEmulator) -> None:
        self.emulator = emulator
        self.start = len(emulator.received)
        self.samples: list[tuple[float, float]] = []
        self.t_hold: float | None = None
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        while not self._done.is_set():
            self.samples.append((time.monotonic(), self.emulator.position_mm()))
            if self.t_hold is None and b"!" in self.emulator.received[self.start :]:
                self.t_hold = time.monotonic()
            time.sleep(0.001)

    def stop(self) -> None:
        self._done.set()
        self._thread.join()


@pytest.mark.slow
@pytest.mark.e2e
def test_stop_from_the_page_ends_a_long_move_within_the_deceleration(
    tmp_path: Path, browser: webdriver.Chrome, keep_figure: Callable[[Path, str], np.ndarray]
) -> None:
    emulator, profile = slow_emulator(tmp_path, SLOW_MM_S)
    live: Live | None = None
    try:
        live = Live(profile, tmp_path / "live.log")
        page = Page(browser, live.url)
        page.home()
        home_mpos = emulator.position_mm()
        page.type("move-reading", "4.0")
        page.request("btn-move", "moving to 4.0000 mm")
        ramp_mm = SLOW_MM_S**2 / (2 * SLOW_ACCEL_MM_S2)
        page.wait(
            lambda: emulator.state() == "Run" and home_mpos - emulator.position_mm() > 2 * ramp_mm,
            "the stage at speed",
        )
        assert page.js("return document.getElementById('stage-action').dataset.busy") == "yes"
        keep_figure(page.screenshot(tmp_path / "moving.png"), "live-moving.png")
        watch = Watch(emulator)
        page.request("btn-stop", "stopped at")
        page.stage_idle()
        watch.stop()
        assert watch.t_hold is not None
        after = [(t, p) for t, p in watch.samples if t >= watch.t_hold]
        travelled_mm = abs(after[-1][1] - after[0][1])
        assert 0.4 * ramp_mm < travelled_mm < 2.0 * ramp_mm, (travelled_mm, ramp_mm)
        for (t0, p0), (t1, p1) in itertools.pairwise(after):
            assert abs(p1 - p0) <= SLOW_MM_S * (t1 - t0) * 1.5 + 2 * STEP_MM
        assert emulator.state() == "Idle" and b"ALARM" not in emulator.sent
        rest_mm = emulator.position_mm() + READING_OFFSET_MM
        assert 4.0 < rest_mm < 12.0  # stopped on the way
        assert page.text("stage-last").startswith("stopped")
        shown_mm = float(page.text("stage-reading"))  # GRBL reports MPos to 0.001 mm
        assert shown_mm == pytest.approx(rest_mm, abs=0.001 / 2 + 1e-9)
    finally:
        if live is not None:
            assert live.close() == 130
        emulator.stop()


@pytest.mark.slow
@pytest.mark.e2e
def test_a_command_holding_the_port_is_only_stopped_from_the_page(
    tmp_path: Path, browser: webdriver.Chrome
) -> None:
    emulator, profile = slow_emulator(tmp_path, SLOW_MM_S)
    creeping = write_profile(tmp_path / "creep.toml", emulator.port, speed_mm_s=CREEP_MM_S)
    mover = zcam("stage", str(creeping), "move", "4.0", "--home")
    live: Live | None = None
    try:
        deadline = time.monotonic() + WAIT_S
        while emulator.state() != "Run" and time.monotonic() < deadline:
            time.sleep(0.005)
        assert emulator.state() == "Run"  # homed, then the long move began
        live = Live(profile, tmp_path / "live.log")
        page = Page(browser, live.url)
        page.wait(
            lambda: page.js("return document.getElementById('stage-mode').dataset.mode") == "held",
            "held",
        )
        assert f"(pid {mover.pid})" in page.text("stage-holder")
        page.type("jog-step", "0.1")
        assert page.js("return document.getElementById('btn-jog-plus').disabled")
        owner = ownership.holder(emulator.port)
        assert owner is not None and owner.pid == mover.pid  # the page never opened the port
        stopped = page.request("btn-stop", "stopped at")
        assert 4.0 < float(stopped.split()[-2]) < 12.0  # on the way, not at the target
        _, err = mover.communicate(timeout=60)
        assert mover.returncode == 130, err
        assert f'stopped by "zcam live {profile} --port 0"' in err
        page.wait(
            lambda: page.js("return document.getElementById('stage-mode').dataset.mode") == "owner",
            "owner",
        )
        owner = ownership.holder(emulator.port)
        assert owner is not None and owner.pid == live.process.pid  # nobody held it: it took it
    finally:
        if mover.poll() is None:
            mover.kill()
            mover.communicate()
        if live is not None:
            assert live.close() == 130
        emulator.stop()


@pytest.mark.slow
@pytest.mark.e2e
def test_the_page_works_through_zcam_stage_serve(tmp_path: Path, browser: webdriver.Chrome) -> None:
    emulator = SimServe()
    profile = write_profile(tmp_path / "rig.toml", emulator.port)
    service = zcam("stage", str(profile), "serve")
    live: Live | None = None
    try:
        assert service.stdout is not None
        assert " serving " in service.stdout.readline()
        live = Live(profile, tmp_path / "live.log")
        page = Page(browser, live.url)
        page.wait(
            lambda: (
                page.js("return document.getElementById('stage-mode').dataset.mode") == "service"
            ),
            "service",
        )
        page.home()
        page.move_to(6.0)
        owner = ownership.holder(emulator.port)
        assert owner is not None and owner.pid == service.pid  # the page never opened the port
        assert stage_status(profile)["position_mm"] == pytest.approx(6.0, abs=STEP_MM)
        released = subprocess.run(
            [sys.executable, "-m", "zcam", "stage", str(profile), "release"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert released.returncode == 0, released.stderr
        out, _ = service.communicate(timeout=60)
        assert service.returncode == 0
        requester = f'(from "zcam live {profile} --port 0" (pid {live.process.pid}))'
        assert f"home {requester}" in out and f"move_to 6.0 0.0 {requester}" in out
        page.wait(
            lambda: page.js("return document.getElementById('stage-mode').dataset.mode") == "owner",
            "owner",
        )
    finally:
        if service.poll() is None:
            service.kill()
            service.communicate()
        if live is not None:
            assert live.close() == 130
        emulator.close()


@pytest.mark.slow
@pytest.mark.e2e
def test_the_bundled_simulated_rig_runs_its_emulator_inside_the_page(
    tmp_path: Path, browser: webdriver.Chrome
) -> None:
    """`stage.port = "sim"`: no port to own; the page drives the emulator in its process and
    its virtual camera renders at the emulated carriage."""
    live = Live(Path("sim-point"), tmp_path / "live.log")  # nothing else to clean up
    try:
        page = Page(browser, live.url)
        page.wait(
            lambda: page.js("return document.getElementById('stage-mode').dataset.mode") == "sim",
            "sim",
        )
        page.next_frame()
        page.home()
        assert page.text("stage-reading") == "12.0000"  # sim-point's home_position_mm
        page.type("jog-step", "1.5")
        page.request("btn-jog-minus", "jog -1.5000 mm")
        page.stage_idle()
        page.wait(lambda: page.text("stage-reading") == "10.5000", "at 10.5 mm")
        assert page.text("stage-last") == "at 10.5000 mm"
        page.next_frame()
        page.wait(lambda: page.text("frame-stage") == "10.5000", "a frame taken at 10.5 mm")
        assert page.request("btn-stop", "stopped at") == "stopped at 10.5000 mm"
    finally:
        assert live.close() == 130
