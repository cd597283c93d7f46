"""`zcam selftest`: the first tier of the stage and camera contracts on a profile's devices.

On the bundled simulated rig (a fresh GRBL emulator per check, the virtual camera), on a Zaber
profile whose port is the pty of the stock emulator `zcam sim serve zaber` serves, and on an
emulator with a fault (every second move stalls), which breaks the move rules: the report names
them. Whatever the outcome, no emulator's carriage left the soft limits, but for the homing
travel beyond them on the home side: the emulators' own recorded extent says so (the simulated
rig's, through the true-gap log every simulated stage writes when it closes; the served
Zaber's, read from it).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from zcam.config.profile import PROFILE_DIR, load_profile
from zcam.rig.cli import main
from zcam.sim.emulators import make_emulator

ZABER = """
[geometry]
gap_at_stage_zero_mm = 12.0
gap_per_stage_mm = -1.0

[stage]
kind = "zaber"
port = "{port}"
soft_limits_mm = [0.5, 9.0]
microsteps_per_mm = 20997.375
reply_timeout_s = 1.0
"""


def _spans() -> list[tuple[float, float]]:
    """The carriage extent of every simulated stage closed so far in this test."""
    path = Path(os.environ["ZCAM_SIM_TRUE_GAP_LOG"])
    lines = path.read_text(encoding="utf-8").splitlines() if path.exists() else []
    return [tuple(json.loads(line)["carriage_span_mm"]) for line in lines]  # type: ignore[misc]


def _inside(span: tuple[float, float], profile_name: str | Path) -> bool:
    stage = load_profile(profile_name).stage
    low, high = stage.soft_limits_mm
    switch_mm = stage.switch_reading_mm
    return min(low, switch_mm) - 1e-6 <= span[0] <= span[1] <= max(high, switch_mm) + 1e-6


def test_selftest_sim_passes_and_never_leaves_the_soft_limits(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["selftest", "sim", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    results = report["results"]
    assert {r["device"] for r in results} == {"stage", "camera"}
    assert [r for r in results if r["passed"] is False] == []
    moved = {r["check"] for r in results if r["device"] == "stage" and r["passed"]}
    assert {"unhomed", "soft_limits", "homing", "moves", "stop_at_rest"} <= moved
    spans = _spans()
    assert len(spans) >= len(moved)
    assert all(_inside(span, "sim") for span in spans), spans
    assert min(low for low, _ in spans) < 6.0  # the moves reached into the soft range


def test_selftest_of_a_zaber_profile_on_the_served_emulator(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with make_emulator("zaber", time_scale=0.05) as emulator:  # what zcam sim serve zaber runs
        profile = tmp_path / "zaber.toml"
        profile.write_text(ZABER.format(port=emulator.port), encoding="utf-8")
        assert main(["selftest", str(profile), "--stage"]) == 0  # a bench stage: no homing
        lines = capsys.readouterr().out.splitlines()
        assert any(line.startswith("n/a   stage moves: the stage needs homing") for line in lines)
        assert emulator.carriage_span_mm() == (0.0, 0.0)  # nothing moved unasked
        assert main(["selftest", str(profile), "--stage", "--home"]) == 0
        out = capsys.readouterr().out
        assert "pass  stage homing" in out and "pass  stage moves" in out, out
        assert "FAIL" not in out
        assert _inside(emulator.carriage_span_mm(), profile), emulator.carriage_span_mm()


def test_selftest_names_the_rule_that_a_faulty_emulator_breaks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = (PROFILE_DIR / "sim.toml").read_text(encoding="utf-8")
    profile = tmp_path / "stalling.toml"
    profile.write_text(text + "\n[sim.stage_faults]\nstall_on_move = 2\n", encoding="utf-8")
    assert main(["selftest", str(profile), "--stage"]) == 1
    captured = capsys.readouterr()
    failed = [line for line in captured.out.splitlines() if line.startswith("FAIL")]
    assert any(
        line.startswith(
            "FAIL  stage moves: Each move returns at rest at its target, read back within the "
            "tolerance: raised StageAlarm"
        )
        for line in failed
    ), captured.out
    assert "pass  stage soft_limits" in captured.out and "pass  stage homing" in captured.out
    err = captured.err.strip().splitlines()  # the driver's warnings, then the summary
    assert all(line.startswith("zcam: ") for line in err), err
    assert err[-1].startswith("zcam: selftest: ") and "stage moves" in err[-1]
    spans = _spans()
    assert spans and all(_inside(span, "sim") for span in spans), spans
