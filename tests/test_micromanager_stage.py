"""The Micro-Manager Z stage backend (rig.devices.micromanager_stage) on pymmcore-plus's UniMMCore
with the Python Z stage of tests/mm_devices.py (no C++ adapter installed): it passes the first
tier of the stage contract, and zcam's soft limits, safe gap and unhomed refusal hold above
MMCore (the device itself would go anywhere it is sent). Skipped, saying so, without the
`micromanager` extra.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("pymmcore_plus", reason="the micromanager extra (pymmcore-plus) is absent")

from zcam.config.optics import GeometrySettings
from zcam.config.profile import ProfileError, load_profile
from zcam.rig.cli import main
from zcam.rig.devices.contract import Tier, run_checks
from zcam.rig.devices.contract import stage as stage_contract
from zcam.rig.devices.factory import open_stage
from zcam.rig.devices.micromanager_stage import MicroManagerStageDriver
from zcam.rig.errors import StageLimit, StageNotHomed

STAGE_CFG = """\
#py pyDevice,Camera,mm_devices,ZcamTestCamera
#py pyDevice,Z,mm_devices,ZcamTestStage
Property,Core,Initialize,1
#py Property,Core,Camera,Camera
#py Property,Core,Focus,Z
"""
PROFILE = """
[geometry]
gap_at_stage_zero_mm = 12.0
gap_per_stage_mm = -1.0

[stage]
kind = "micromanager"
config_file = "rig.cfg"
soft_limits_mm = [0.5, 9.0]
home_direction = "negative"
home_position_mm = 0.0
"""


@pytest.fixture
def profile_path(tmp_path: Path) -> Path:
    (tmp_path / "rig.cfg").write_text(STAGE_CFG, encoding="utf-8")
    path = tmp_path / "rig.toml"
    path.write_text(PROFILE, encoding="utf-8")
    return path


def test_the_micromanager_z_stage_passes_the_first_tier_of_the_stage_contract(
    profile_path: Path,
) -> None:
    subject = stage_contract.profile_subject(load_profile(profile_path), home=True)
    outcomes = run_checks(stage_contract.CHECKS, subject, tiers=(Tier.BASIC,))
    assert [o for o in outcomes if o.passed is False] == []
    passed = {o.check for o in outcomes if o.passed}
    assert {"identity", "unhomed", "soft_limits", "homing", "moves", "stop_at_rest"} <= passed


def test_zcam_keeps_its_limits_above_mmcore(profile_path: Path) -> None:
    profile = load_profile(profile_path)
    with open_stage(profile) as stage:
        assert isinstance(stage, MicroManagerStageDriver)
        core = stage.core
        assert core is not None and stage.label == "Z"
        assert stage.firmware.startswith("mm_devices ZcamTestStage")
        core.setPosition("Z", 4000.0)  # the device goes wherever it is sent
        with pytest.raises(StageNotHomed, match="home"):
            stage.move_to(5.0)
        assert core.getPosition("Z") == 4000.0
        stage.home()
        for target_mm in (0.499, 9.001, float("nan")):
            with pytest.raises(StageLimit, match="outside the soft limits"):
                stage.move_to(target_mm)
        assert core.getPosition("Z") == 0.0
        assert stage.move_to(7.25) == pytest.approx(7.25) and core.getPosition("Z") == 7250.0
    guarded = MicroManagerStageDriver(
        profile.stage,
        geometry=GeometrySettings(
            gap_at_stage_zero_mm=12.0, gap_per_stage_mm=-1.0, min_safe_gap_mm=4.0
        ),
    )
    with guarded:
        guarded.home()
        with pytest.raises(StageLimit, match=r"below geometry\.min_safe_gap_mm"):
            guarded.move_to(8.5)  # inside the soft limits, 3.5 mm from the mask
        assert guarded.move_to(7.5) == pytest.approx(7.5)


def test_zcam_stage_moves_the_micromanager_z_stage(
    profile_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["stage", str(profile_path), "move", "3.5", "--home", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["position_mm"] == pytest.approx(3.5) and report["gap_mm"] == pytest.approx(8.5)
    assert report["reference"].startswith("homed (")
    assert main(["stage", str(profile_path), "move", "3.5"]) == 1  # a new core: not homed
    assert "add --home" in capsys.readouterr().err
    assert main(["stage", str(profile_path), "unlock"]) == 2
    assert "has no unlock" in capsys.readouterr().err


def test_a_micromanager_stage_must_state_its_limits_and_home(tmp_path: Path) -> None:
    (tmp_path / "rig.cfg").write_text(STAGE_CFG, encoding="utf-8")
    path = tmp_path / "bare.toml"
    path.write_text('[stage]\nkind = "micromanager"\nconfig_file = "rig.cfg"\n', encoding="utf-8")
    with pytest.raises(ProfileError) as caught:
        load_profile(path)
    assert caught.value.lines == [
        "bare.toml: stage.soft_limits_mm: required for a real stage (kind 'micromanager'); write "
        "it in the profile, it has no safe default (also required: home_direction, "
        "home_position_mm)"
    ]
