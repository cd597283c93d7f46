"""Device contracts that anyone can run, as python-microscope ships its `testsuite`.

A contract is a list of `Check`s, each one rule every device of a kind must honour, run against
a subject that makes the device (a backend on its emulator, a new backend, the real device on
the bench). Checks come in two tiers:

- `Tier.BASIC` needs nothing but the device: no fault injection, nothing a bench device could
  not do (a camera's contract never needs light; a stage's stays inside its soft limits). It is
  what `zcam selftest` runs on the rig in front of you.
- `Tier.FAULTS` also needs the subject to inject faults (an emulator's, or a test's own device),
  and checks that each is reported as the rule says and that the device recovers after it.

A check raises `ContractFailure` naming the rule broken, or `NotApplicable` when the subject
cannot exercise it (a fault its harness cannot inject, a feature the device lacks); `run_checks`
turns that into `Outcome`s for a report. In pytest, parametrize over the checks and call each
one: a failure is an assertion (`ContractFailure` is an AssertionError), and a test turns
`NotApplicable` into a skip with its reason. The camera contract is
`zcam.rig.devices.contract.camera`; a stage contract sits beside it.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

S = TypeVar("S")


class Tier(enum.Enum):
    BASIC = "basic"
    FAULTS = "faults"


class ContractFailure(AssertionError):
    """A device broke a rule of its contract (the message names the rule and what happened)."""


class NotApplicable(Exception):
    """The subject cannot exercise this check; the message says why."""


@dataclass(frozen=True)
class Check(Generic[S]):
    """One rule of a contract: `run(subject)` returns when the device honours it."""

    name: str
    tier: Tier
    rule: str
    run: Callable[[S], None]


@dataclass(frozen=True)
class Outcome:
    """What one check found: `passed` is None when it did not apply."""

    check: str
    tier: Tier
    passed: bool | None
    detail: str = ""


def require(condition: bool, rule: str, found: str) -> None:
    """Raise `ContractFailure` ("RULE: FOUND") unless `condition` holds."""
    if not condition:
        raise ContractFailure(f"{rule}: {found}")


def run_checks(
    checks: Sequence[Check[S]], subject: S, tiers: Sequence[Tier] = (Tier.BASIC,)
) -> list[Outcome]:
    """Run the checks of the given tiers against `subject`, one `Outcome` each; an exception
    other than the contract's own is a failure too (it names its type)."""
    outcomes = []
    for check in checks:
        if check.tier not in tiers:
            continue
        try:
            check.run(subject)
        except NotApplicable as skipped:
            outcomes.append(Outcome(check.name, check.tier, None, str(skipped)))
        except ContractFailure as failure:
            outcomes.append(Outcome(check.name, check.tier, False, str(failure)))
        except Exception as error:
            detail = f"{check.rule}: raised {error.__class__.__name__}: {error}"
            outcomes.append(Outcome(check.name, check.tier, False, detail))
        else:
            outcomes.append(Outcome(check.name, check.tier, True))
    return outcomes
