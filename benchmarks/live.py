"""`zcam live`: from a frame's capture to its paint in the page, at 1024×1280 Mono16.

The bundled `sim-point` rig (the emulator, the virtual camera with its point source), its
sensor made 1024 × 1280 pixels at 16 bits of the same extent; a headless Chromium (Selenium)
opens the page at 1400 × 1000, so frames are binned 2 × 2 for display. The page records, for
each frame, when it was captured (the server's clock, when the camera returned it), encoded
(statistics, point source, preview), received over the WebSocket, drawn, and painted (the
animation frame after `putImageData`), on the same machine's clock. Two runs:

- camera: `zcam live` as a subprocess, the virtual camera capturing as fast as the page takes
  frames; printed, over `--frames` frames after a warm-up: capture → painted, median and 95th
  percentile (target: median ≤ 150 ms), its parts, the camera's own capture time (the virtual
  camera: rendering the noise of a 1.3 Mpx frame), the page's and the camera's frame rates;
- replay: the same server in this process with the camera replaced by eight of its frames
  handed to the hub as fast as the page takes them (a frame source as the runner's sink would
  be), so the frame rate is the page's own, not the camera's.

With each, the median's ratio to the 150 ms target and the load average.

    nice python benchmarks/live.py [--frames 200] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.support.ui import WebDriverWait

from zcam.config.profile import load_profile, resolve_profile_path
from zcam.rig.devices.simulated import camera_at_reading
from zcam.rig.live.feed import LiveFrame
from zcam.rig.live.server import listening_socket, make_server, new_token, page_address
from zcam.rig.live.session import LiveSession

TARGET_MS = 150.0
SHAPE = (1024, 1280)
WARM_UP = 20
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1400,1000",
)


def _profile(folder: Path) -> Path:
    """sim-point with a 1024 × 1280, 16-bit sensor of the same extent (8.76 mm tall)."""
    text = resolve_profile_path("sim-point").read_text(encoding="utf-8")
    pitch_mm = 0.0768 * 114 / SHAPE[0]
    for old, new in (
        ("shape = [114, 171]", f"shape = [{SHAPE[0]}, {SHAPE[1]}]"),
        ("bit_depth = 12", "bit_depth = 16"),
        ("pixel_pitch_mm = 0.0768", f"pixel_pitch_mm = {pitch_mm:.6f}"),
    ):
        assert old in text, old
        text = text.replace(old, new)
    path = folder / "live-bench.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _painted(url: str, folder: Path, n_frames: int) -> list[dict[str, Any]]:
    """The page's records of `n_frames` frames after the warm-up."""
    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium") or "chromium"
    for flag in FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={folder / 'chromium'}")
    driver = webdriver.Chrome(options=options, service=Service(shutil.which("chromedriver")))
    try:
        driver.get(url)
        total = WARM_UP + n_frames
        WebDriverWait(driver, 900, poll_frequency=0.2).until(
            lambda d: d.execute_script("return window.zcamLive.painted.length") >= total
        )
        records: list[dict[str, Any]] = driver.execute_script("return window.zcamLive.painted")
        return records[WARM_UP:total]
    finally:
        driver.quit()


def camera_run(folder: Path, n_frames: int) -> list[dict[str, Any]]:
    """`zcam live` as a subprocess on the virtual camera."""
    command = [sys.executable, "-m", "zcam", "live", str(_profile(folder)), "--port", "0"]
    live = subprocess.Popen(
        [*command, "--max-fps", "1000"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert live.stdout is not None
        return _painted(live.stdout.readline().strip(), folder, n_frames)
    finally:
        live.send_signal(signal.SIGINT)
        live.wait(timeout=60)


def replay_run(folder: Path, n_frames: int) -> list[dict[str, Any]]:
    """The server in this process, fed eight frames of the virtual camera over and over."""
    profile = load_profile(_profile(folder))
    camera, _ = camera_at_reading(profile, lambda: 7.5)
    camera.open()
    frames = [camera.capture(1, raw=True) for _ in range(8)]
    session = LiveSession(profile, "replay", max_fps=1000)
    session.open()
    assert session.camera is not None
    session.camera.stop()
    running = threading.Event()
    running.set()

    def replay() -> None:
        k = 0
        while running.is_set():
            if session.feed.wait_for_demand(0.5):
                session.feed.publish(LiveFrame(frames[k % len(frames)], time.time(), 0.0))
                k += 1

    sock = listening_socket("127.0.0.1", 0)
    token = new_token()
    server = make_server(session, sock, token, "127.0.0.1")
    threads = [
        threading.Thread(target=replay, daemon=True),
        threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True),
    ]
    for thread in threads:
        thread.start()
    try:
        return _painted(page_address(sock, "127.0.0.1", token), folder, n_frames)
    finally:
        running.clear()
        server.should_exit = True
        for thread in threads:
            thread.join(timeout=30)
        session.close()
        sock.close()


def figures(painted: list[dict[str, Any]]) -> dict[str, float]:
    def median_ms(start: str, end: str) -> float:
        return float(np.median([p[end] - p[start] for p in painted]))

    latency_ms = np.array([p["painted"] - p["captured"] for p in painted])
    span_s = (painted[-1]["painted"] - painted[0]["painted"]) / 1000
    camera_fps = [p["camera_fps"] for p in painted if p["camera_fps"] is not None]
    return {
        "frames": float(len(painted)),
        "median_ms": float(np.median(latency_ms)),
        "p95_ms": float(np.percentile(latency_ms, 95)),
        "capture_to_encoded_ms": median_ms("captured", "encoded"),
        "encoded_to_received_ms": median_ms("encoded", "received"),
        "received_to_painted_ms": median_ms("received", "painted"),
        "camera_capture_ms": float(np.median([p["capture_s"] for p in painted]) * 1000),
        "page_fps": (len(painted) - 1) / span_s,
        "camera_fps": float(np.median(camera_fps)) if camera_fps else float("nan"),
        "ratio_to_target": float(np.median(latency_ms)) / TARGET_MS,
        "load_average_1min": os.getloadavg()[0],
    }


def _show(name: str, f: dict[str, float]) -> None:
    print(f"{name}: {f['frames']:.0f} frames after {WARM_UP}")
    print(f"  capture → painted   median {f['median_ms']:6.1f} ms   p95 {f['p95_ms']:6.1f} ms")
    print(f"    capture → encoded        {f['capture_to_encoded_ms']:6.1f} ms")
    print(f"    encoded → received       {f['encoded_to_received_ms']:6.1f} ms")
    print(f"    received → painted       {f['received_to_painted_ms']:6.1f} ms")
    print(f"  camera's own capture       {f['camera_capture_ms']:6.1f} ms")
    print(f"  page sustains              {f['page_fps']:6.1f} frames/s")
    print(f"  camera captures            {f['camera_fps']:6.1f} frames/s")
    print(
        f"  median / {TARGET_MS:.0f} ms target      {f['ratio_to_target']:6.2f}   "
        f"(load average {f['load_average_1min']:.2f})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    results = {}
    for name, run in (("camera", camera_run), ("replay", replay_run)):
        with tempfile.TemporaryDirectory() as tmp:
            results[name] = figures(run(Path(tmp), args.frames))
    if args.json:
        print(json.dumps(results, indent=2))
        return
    rows, cols = SHAPE
    print(f"zcam live, {rows}×{cols} Mono16 (medians unless said)")
    for name, result in results.items():
        _show(name, result)


if __name__ == "__main__":
    main()
