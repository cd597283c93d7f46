"""The package's shape: one namespace, a lazy Python API, and the import rule of DESIGN.md §1.

- `import zcam` and `help(zcam)` show the API without importing the numerics;
- `zcam --help` imports neither matplotlib nor scipy.signal;
- the import-linter contracts in pyproject.toml hold, and a deliberate violation of the rule
  (recon importing rig, sim importing the model, two modules importing each other) breaks
  them: the contracts can fail.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import zcam

REPO = Path(__file__).resolve().parents[1]
SUBPACKAGES = ("config", "recon", "calib", "rig", "sim")
API = {
    "open_run",
    "acquire",
    "import_stack",
    "calibrate",
    "Calibration",
    "reconstruct",
    "Reconstruction",
    "open_volume",
    "analyze",
    "InputError",
    "RigError",
}


def _python(code: str) -> str:
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd="/"
    )
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_the_api_is_listed_and_every_name_resolves():
    assert API <= set(zcam.__all__) and API <= set(dir(zcam))
    for name in zcam.__all__:
        assert getattr(zcam, name).__module__.startswith("zcam."), name
    text = _python("import pydoc, zcam; print(pydoc.render_doc(zcam, renderer=pydoc.plaintext))")
    for name in API:
        assert name in text, name
    assert "Parameters" in text


def test_import_zcam_and_the_cli_parser_stay_light():
    loaded = json.loads(
        _python(
            "import json, sys, zcam, zcam.rig.cli as cli; cli.build_parser(); "
            "print(json.dumps(sorted(sys.modules)))"
        )
    )
    heavy = [
        m for m in loaded if m.split(".")[0] in {"matplotlib", "scipy", "numpy", "cv2", "zarr"}
    ]
    assert heavy == []


def test_zcam_help_imports_neither_matplotlib_nor_scipy_signal():
    code = (
        "import json, sys, contextlib, io\n"
        "from zcam.rig.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    try:\n"
        "        main(['--help'])\n"
        "    except SystemExit as stop:\n"
        "        assert stop.code == 0\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    loaded = set(json.loads(_python(code)))
    assert "matplotlib" not in loaded and "scipy.signal" not in loaded


def test_every_subpackage_lives_under_the_zcam_namespace():
    for name in SUBPACKAGES:
        module = __import__(f"zcam.{name}", fromlist=["_"])
        assert Path(module.__file__).parent.name == name
    top_level = _python(
        "import importlib.metadata as m; "
        "print(m.distribution('zcam').read_text('top_level.txt') or '')"
    ).split()
    assert top_level in ([], ["zcam"])


def _lint_imports(root: Path) -> subprocess.CompletedProcess[str]:
    executable = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    assert executable, "import-linter is a test dependency (pip install '.[test]')"
    return subprocess.run(
        [executable, str(root / "pyproject.toml"), "--no-cache"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=root,
        env={**os.environ, "PYTHONPATH": str(root / "site"), "COLUMNS": "200"},
    )


@pytest.fixture(scope="module")
def source_copy(tmp_path_factory) -> Path:
    """The package's sources as an importable `zcam` folder, and the project's pyproject."""
    root = tmp_path_factory.mktemp("architecture")
    package = root / "site" / "zcam"
    package.mkdir(parents=True)
    for name in SUBPACKAGES:
        shutil.copytree(REPO / name, package / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "__init__.py", package / "__init__.py")
    shutil.copy(REPO / "pyproject.toml", root / "pyproject.toml")
    return root


def test_the_import_contracts_hold(source_copy):
    result = _lint_imports(source_copy)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


@pytest.mark.slow
@pytest.mark.parametrize(
    ("module", "line", "contract"),
    [
        ("recon/grids.py", "import zcam.rig.workflows.acquire", "config ← recon ← calib ← rig"),
        ("sim/render.py", "import zcam.recon.kernel", "sim imports only config and recon.masks"),
        ("rig/storage/runs.py", "import zcam.rig.engine", "inside rig"),
        ("rig/workflows/demo.py", "import zcam.sim.truth", "rig reaches sim only"),
        ("config/sim.py", "import zcam.config.profile", "no import cycles"),
        ("rig/devices/factory.py", "import zcam.rig.devices.simulated", "no import cycles"),
        ("recon/analysis/figures.py", "import zcam.recon.analysis.pipeline", "no import cycles"),
    ],
)
def test_a_deliberate_violation_breaks_a_contract(source_copy, tmp_path, module, line, contract):
    broken = tmp_path / "broken"
    shutil.copytree(source_copy, broken)
    path = broken / "site" / "zcam" / module
    path.write_text(path.read_text(encoding="utf-8") + f"\n{line}\n", encoding="utf-8")
    result = _lint_imports(broken)
    assert result.returncode != 0
    broken_lines = [row for row in result.stdout.splitlines() if " BROKEN" in row]
    assert any(contract in row for row in broken_lines), result.stdout
