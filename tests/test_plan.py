"""Plans: spacing, geometry mapping, approach side, limit checks and duration estimates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from zcam.config.errors import InputError
from zcam.config.optics import GeometrySettings
from zcam.config.plan import PlanSettings
from zcam.config.profile import validate_profile
from zcam.rig.devices.timing import move_duration_s
from zcam.rig.plan import (
    check_backlash,
    check_limits,
    checked_plan,
    estimate_duration_s,
    expand_plan,
    plan_gaps_mm,
    plan_summary,
    profile_duration_s,
)

NOMINAL = GeometrySettings()


def test_inverse_spacing_is_uniform_in_inverse_gap():
    plan = PlanSettings(gap_near_mm=5.0, gap_far_mm=10.0, n_positions=5)
    expected = [1.0 / (1 / 5 + k * (1 / 10 - 1 / 5) / 4) for k in range(5)]
    np.testing.assert_allclose(plan_gaps_mm(plan), expected, rtol=1e-12)


def test_linear_and_explicit_spacing():
    linear = PlanSettings(gap_near_mm=5.0, gap_far_mm=7.0, n_positions=3, spacing="linear")
    np.testing.assert_allclose(plan_gaps_mm(linear), [5.0, 6.0, 7.0])
    explicit = PlanSettings(spacing="explicit", gaps_mm=(8.0, 7.0, 6.0))
    np.testing.assert_allclose(plan_gaps_mm(explicit), [8.0, 7.0, 6.0])


def test_plan_round_trips_through_json():
    plan = PlanSettings(spacing="explicit", gaps_mm=(8.0, 6.0), n_dark=2, retries=4)
    assert PlanSettings.model_validate_json(plan.model_dump_json()) == plan


@pytest.mark.parametrize("gain", [1.0, -1.0, 0.5])
@pytest.mark.parametrize("approach", ["from_near", "from_far"])
def test_targets_map_through_geometry_and_approach_from_one_side(gain, approach):
    geometry = GeometrySettings(
        gap_at_stage_zero_mm=12.0 if gain < 0 else 1.0, gap_per_stage_mm=gain
    )
    plan = PlanSettings(
        gap_near_mm=5.0, gap_far_mm=10.0, n_positions=4, approach=approach, overshoot_mm=0.1
    )
    events = expand_plan(plan, geometry)
    for event in events:
        # The target reproduces the planned gap through D = D0 + g·s.
        assert geometry.gap_mm(event.target_mm) == pytest.approx(event.gap_mm, abs=1e-12)
        # The approach point is overshoot_mm of stage travel away, on the near (from_near) side.
        approach_gap = geometry.gap_mm(event.approach_mm)
        assert abs(event.approach_mm - event.target_mm) == pytest.approx(0.1)
        if approach == "from_near":
            assert approach_gap < event.gap_mm
        else:
            assert approach_gap > event.gap_mm
    gaps = [e.gap_mm for e in events]
    assert gaps == sorted(gaps, reverse=approach == "from_far")
    assert [e.sequence for e in events] == list(range(4))
    assert sorted(e.index for e in events) == [0, 1, 2, 3]


def test_darks_come_first_at_the_first_frame_position():
    events = expand_plan(PlanSettings(n_positions=3, n_dark=2), NOMINAL)
    assert [(e.kind, e.index, e.sequence) for e in events] == [
        ("dark", 0, 0),
        ("dark", 1, 1),
        ("frame", 0, 2),
        ("frame", 1, 3),
        ("frame", 2, 4),
    ]
    assert events[0].target_mm == events[2].target_mm == 5.0


def test_limit_check_names_the_first_offending_approach_position():
    # Near gap 4.02 is inside [4, 11], but its approach 0.05 mm nearer is not.
    events = expand_plan(
        PlanSettings(gap_near_mm=4.02, gap_far_mm=10.5, n_positions=3, overshoot_mm=0.05), NOMINAL
    )
    with pytest.raises(
        InputError, match=r"frame 0 .*approach position 3\.9700 mm.*\[4\.0, 11\.0\]"
    ):
        check_limits(events, (4.0, 11.0))
    check_limits(events, (3.96, 11.0))


def test_limit_check_refuses_a_target_beyond_the_far_limit():
    events = expand_plan(PlanSettings(gap_near_mm=5.0, gap_far_mm=11.04, n_positions=3), NOMINAL)
    # The approach (10.99 mm) is inside, the target is not.
    with pytest.raises(InputError, match=r"frame 2 .*target position 11\.0400 mm"):
        check_limits(events, (4.0, 11.0))


def test_backlash_larger_than_overshoot_is_refused():
    plan = PlanSettings(overshoot_mm=0.02)
    with pytest.raises(InputError, match="overshoot_mm"):
        check_backlash(plan, 0.03)
    check_backlash(plan, 0.02)


def test_checked_plan_refuses_an_overshoot_below_the_stage_backlash():
    def profile(backlash_mm):
        return validate_profile(
            {
                "plan": {"gap_near_mm": 5.0, "gap_far_mm": 10.0, "overshoot_mm": 0.05},
                "stage": {
                    "kind": "grbl",
                    "soft_limits_mm": [4.0, 11.0],
                    "backlash_mm": backlash_mm,
                },
            }
        )

    with pytest.raises(InputError, match=r"overshoot_mm: expected at least stage\.backlash_mm"):
        checked_plan(profile(0.06))
    assert len(checked_plan(profile(0.05)).frames) == profile(0.05).plan.n_positions


def test_estimate_is_the_sum_of_moves_settles_and_exposures():
    plan = PlanSettings(
        spacing="explicit",
        gaps_mm=(6.0, 7.0),
        overshoot_mm=0.5,
        settle_s=0.1,
        exposure_s=0.01,
        n_average=3,
    )
    events = expand_plan(plan, NOMINAL)
    # Start at 0: moves 5.5, 0.5 (to 6), 0.5 back to 6.5, 0.5 (to 7). Motion at 2 mm/s.
    expected = (5.5 + 0.5 + 0.5 + 0.5) / 2.0 + 2 * 0.1 + 2 * 0.01 * (3 + 1)
    got = estimate_duration_s(events, lambda d: d / 2.0, discard_frames=1, start_mm=0.0)
    assert got == pytest.approx(expected, rel=1e-12)


def test_profile_estimate_uses_the_stage_motion_profile():
    profile = validate_profile(
        {
            "plan": {
                "spacing": "explicit",
                "gaps_mm": [6.0, 7.0],
                "overshoot_mm": 0.5,
                "settle_s": 0.0,
            },
            "stage": {
                "kind": "grbl",
                "soft_limits_mm": [4.0, 11.0],
                "max_speed_mm_s": 4.0,
                "accel_mm_s2": 20.0,
            },
        }
    )
    events = checked_plan(profile).events
    # From rest at the first approach: 0.5 (to 6), 0.5 back to 6.5, 0.5 (to 7); each move is
    # triangular (0.5 < v²/a = 0.8): 2·sqrt(0.5/20).
    move_s = 2 * math.sqrt(0.5 / 20.0)
    assert move_duration_s(0.5, 4.0, 20.0) == pytest.approx(move_s)
    expected = 3 * move_s + 2 * profile.plan.exposure_s * (1 + profile.camera.discard_frames)
    assert profile_duration_s(profile, events) == pytest.approx(expected, rel=1e-12)


def test_the_estimate_takes_the_slower_of_the_profile_and_the_stated_controller(capsys):
    def profile(controller: dict[str, float]):
        stage = {
            "kind": "grbl",
            "soft_limits_mm": [4.0, 11.0],
            "max_speed_mm_s": 5.0,
            "accel_mm_s2": 50.0,
            "controller_settings": controller,
        }
        plan = {"spacing": "explicit", "gaps_mm": [6.0, 9.0], "overshoot_mm": 0.5}
        return validate_profile({"plan": plan | {"settle_s": 0.0}, "stage": stage})

    def expected_s(speed: float, accel: float, settings) -> float:
        moves = (0.5, 2.5, 0.5)  # from rest at the first approach: to 6, back to 8.5, to 9
        exposures = 2 * settings.plan.exposure_s
        return sum(move_duration_s(d, speed, accel) for d in moves) + exposures

    slower = profile({"$112": 120.0, "$122": 10.0})  # 2 mm/s, 10 mm/s²
    faster = profile({"$112": 600.0, "$122": 80.0})
    unstated = profile({})
    for settings, speed, accel in ((slower, 2.0, 10.0), (faster, 5.0, 50.0), (unstated, 5.0, 50.0)):
        events = checked_plan(settings).events
        got = profile_duration_s(settings, events)
        assert got == pytest.approx(expected_s(speed, accel, settings), rel=1e-12)
    motion = plan_summary(slower, checked_plan(slower))["motion"]
    assert motion == {
        "max_speed_mm_s": 2.0,
        "accel_mm_s2": 10.0,
        "speed_from": 'stage.controller_settings "$112"',
        "accel_from": 'stage.controller_settings "$122"',
    }
    assert plan_summary(unstated, checked_plan(unstated))["motion"]["accel_from"] == (
        "stage.accel_mm_s2"
    )


def test_checked_plan_refuses_the_profile_before_any_device_exists():
    profile = validate_profile(
        {
            "plan": {"gap_near_mm": 3.0, "gap_far_mm": 8.0},
            "stage": {"kind": "grbl", "soft_limits_mm": [4.0, 11.0]},
        }
    )
    with pytest.raises(InputError, match="frame 0"):
        checked_plan(profile)
