"""`zcam selftest PROFILE`: the first tier of the device contracts, on the rig a profile names.

The stage contract's first tier (rig.devices.contract.stage) runs on the profile's stage and the
camera contract's (rig.devices.contract.camera) on its camera, each check on a device opened
afresh, as `zcam stage` and `zcam acquire` open them. Nothing in that tier injects a fault or
commands a target outside the soft limits: its moves lie a quarter of the soft range inside
each limit, and the refused targets are refused before anything is sent. A bench stage homes
only with `home=True` (`--home`); without it, the checks that need a homed stage are not
applicable. An emulated stage (`port = "sim"`) is a fresh emulator for every check, homed. The
report says, for every check, whether it passed, failed (naming the rule and what happened) or
did not apply (and why).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from zcam.config.profile import Profile, load_profile
from zcam.rig.devices.contract import Check, Outcome, Tier, run_checks
from zcam.rig.devices.contract import camera as camera_contract
from zcam.rig.devices.contract import stage as stage_contract


@dataclass(frozen=True)
class Result:
    """One check on one device: its outcome and the rule it checks."""

    device: str
    outcome: Outcome
    rule: str

    @property
    def word(self) -> str:
        """`pass`, `FAIL` or `n/a`."""
        passed = self.outcome.passed
        return "n/a" if passed is None else "pass" if passed else "FAIL"

    def line(self) -> str:
        """`pass  stage moves: RULE`, `FAIL  stage moves: RULE: WHAT HAPPENED`, or
        `n/a   stage homing: WHY`."""
        what = self.outcome.detail if self.outcome.passed is not True else self.rule
        return f"{self.word:5} {self.device} {self.outcome.check}: {what}"

    def to_json(self) -> dict[str, Any]:
        return {
            "device": self.device,
            "check": self.outcome.check,
            "rule": self.rule,
            "passed": self.outcome.passed,
            "detail": self.outcome.detail,
        }


@dataclass(frozen=True)
class SelftestReport:
    """What `selftest` found, check by check."""

    results: list[Result]

    @property
    def failed(self) -> list[Result]:
        return [r for r in self.results if r.outcome.passed is False]

    def summary(self) -> str:
        """`13 passed, 1 failed (stage moves), 3 not applicable`."""
        counts = [sum(r.outcome.passed is p for r in self.results) for p in (True, False, None)]
        failed = ", ".join(f"{r.device} {r.outcome.check}" for r in self.failed)
        return (
            f"{counts[0]} passed, {counts[1]} failed{f' ({failed})' if failed else ''}, "
            f"{counts[2]} not applicable"
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "results": [r.to_json() for r in self.results],
            "passed": not self.failed,
            "summary": self.summary(),
        }


def _results(device: str, checks: list[Check[Any]], subject: Any) -> list[Result]:
    rules = {check.name: check.rule for check in checks}
    return [
        Result(device, outcome, rules[outcome.check])
        for outcome in run_checks(checks, subject, tiers=(Tier.BASIC,))
    ]


def selftest(
    profile: Profile | str | Path,
    *,
    home: bool = False,
    devices: tuple[str, ...] = ("stage", "camera"),
) -> SelftestReport:
    """Run the first tier of the stage and camera contracts on the profile's devices (see the
    module docstring); `devices` chooses which."""
    if not isinstance(profile, Profile):
        profile = load_profile(profile)
    results: list[Result] = []
    if "stage" in devices:
        subject = stage_contract.profile_subject(profile, home=home)
        results += _results("stage", stage_contract.BASIC_CHECKS, subject)
    if "camera" in devices:
        results += _results(
            "camera", camera_contract.BASIC_CHECKS, camera_contract.profile_subject(profile)
        )
    return SelftestReport(results)
