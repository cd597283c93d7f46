"""Shared test fixtures: the independent fixture archives, and a private kernel cache.

Tests never import this module (bare `pytest`, `python -m pytest` and IDE runners put different
folders on sys.path); they request its fixtures by name.

The independent fixtures (`../shared/fixtures` beside the project, README there) live in
`$ZCAM_FIXTURES` when that is set. They are required in CI: where the folder or an archive is
absent, a test that needs it fails when the environment variable `CI` is set (CI=true, as CI
services set it; empty, `0`, `false` and `no` count as unset) and is skipped otherwise, with a
message naming the path and ZCAM_FIXTURES either way.

An autouse check fails every test in which a simulated sensor reached the mask (true gap ≤ 0).

Figures that tests draw (projections.png, slices.png, the calibration report's scale.png,
drift.png and residual_*.png) are kept for people to look at: `keep_figure(png, name)` checks
that the PNG decodes and is drawn, and copies it as `name` into `$ZCAM_TEST_FIGURES` when that
is set, else `test-figures/` at the repository root (ignored by git).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NoReturn

import numpy as np
import pytest

PROJECT = Path(__file__).resolve().parents[1]
DEFAULT_FIXTURES = PROJECT.parent / "shared" / "fixtures"


def fixtures_folder() -> Path:
    """`$ZCAM_FIXTURES` if set, else `../shared/fixtures` beside the project."""
    configured = os.environ.get("ZCAM_FIXTURES")
    return Path(configured) if configured else DEFAULT_FIXTURES


def running_in_ci() -> bool:
    """True where the environment variable CI is set to anything but empty, 0, false or no."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def fixture_absent(path: Path) -> NoReturn:
    """Fail (in CI) or skip (elsewhere) a test whose independent fixture `path` is absent."""
    message = (
        f"independent fixture {path} is absent (set ZCAM_FIXTURES to the fixtures folder, or "
        f"put it at ../shared/fixtures beside the project)"
    )
    if running_in_ci():
        pytest.fail(f"{message}; CI requires it (CI is set)", pytrace=False)
    pytest.skip(message)


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    """The independent fixtures folder; absent, the requesting test fails in CI, else skips."""
    folder = fixtures_folder()
    if not folder.is_dir():
        fixture_absent(folder)
    return folder


@pytest.fixture(scope="session")
def load_fixture(fixtures_dir: Path) -> Callable[[str], dict[str, np.ndarray]]:
    """`load_fixture(name)`: the arrays of `fig5/<name>.npz` in the fixtures folder.

    An absent archive fails the calling test in CI and skips it elsewhere, like an absent
    folder.
    """

    def load(name: str) -> dict[str, np.ndarray]:
        path = fixtures_dir / "fig5" / f"{name}.npz"
        if not path.is_file():
            fixture_absent(path)
        with np.load(path) as archive:
            return {key: archive[key] for key in archive.files}

    return load


def kept_figures_folder() -> Path:
    """`$ZCAM_TEST_FIGURES` if set, else `test-figures/` at the repository root."""
    configured = os.environ.get("ZCAM_TEST_FIGURES")
    return Path(configured) if configured else PROJECT / "test-figures"


@pytest.fixture(scope="session")
def keep_figure() -> Callable[[Path, str], np.ndarray]:
    """`keep_figure(png, name)`: the decoded RGB(A) image (rows, columns, channels) of a PNG a
    test wrote, after checking it is drawn (not one colour), copied as `name` into the figures
    folder (`kept_figures_folder`)."""
    import matplotlib.image

    folder = kept_figures_folder()
    folder.mkdir(parents=True, exist_ok=True)

    def keep(png: Path, name: str) -> np.ndarray:
        image = np.asarray(matplotlib.image.imread(png))
        assert image.ndim == 3 and image.shape[2] in (3, 4), (png, image.shape)
        assert np.ptp(image[..., :3]) > 0.5, f"{png}: one colour"
        shutil.copyfile(png, folder / name)
        return image

    return keep


def pytest_sessionstart(session: pytest.Session) -> None:
    """Let the children the tests start receive Ctrl-C. A shell without job control starts a
    background job (`.ci/run &`, `nohup … &`) with SIGINT ignored, and an ignored signal stays
    ignored through exec; the tests of Ctrl-C (`zcam stage move`, `serve`, `sim serve`) would
    then wait for an exit that never comes. A handled signal is reset to the default at exec."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(autouse=True, scope="session")
def _private_folders(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Keep the kernel caches out of the user's home, and the port lock files and control
    sockets (rig.devices.ownership) out of the user's runtime folder, so a bench `serve` never
    meets a test."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("ZCAM_CACHE_DIR", str(tmp_path_factory.mktemp("zcam-cache")))
        patch.setenv("ZCAM_RUNTIME_DIR", str(tmp_path_factory.mktemp("rt")))
        yield


@pytest.fixture(autouse=True)
def _true_gap_never_reaches_the_mask(
    tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch
) -> Iterator[None]:
    """Fail any test whose simulated sensor reached a true gap ≤ 0 (at or past the mask).

    Every simulated stage records the smallest true gap its carriage reached when it closes
    (zcam.rig.devices.factory.record_true_gap), in this process or a `zcam` subprocess, to the
    file named by ZCAM_SIM_TRUE_GAP_LOG.
    """
    log_path = tmp_path_factory.mktemp("true-gap") / "gaps.jsonl"
    monkeypatch.setenv("ZCAM_SIM_TRUE_GAP_LOG", str(log_path))
    yield
    if not log_path.exists():
        return
    records = [json.loads(line) for line in log_path.read_text(encoding="utf-8").splitlines()]
    crossed = [r for r in records if not r["min_true_gap_mm"] > 0]
    if crossed:
        pytest.fail(f"the simulated sensor reached the mask (true gap <= 0): {crossed}")
