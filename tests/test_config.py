"""Profiles: bundled names and paths, strict validation, one readable line per problem."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import pydantic
import pytest

from zcam.config import toml_text
from zcam.config.base import Settings
from zcam.config.profile import Profile, ProfileError, bundled_profiles, load_profile, parse_profile


def problems(text: str) -> list[str]:
    with pytest.raises(ProfileError) as caught:
        parse_profile(text, source="rig.toml")
    return caught.value.lines


def test_bundled_sim_profile_loads_by_name_and_by_path():
    by_name = load_profile("sim")
    assert "sim" in bundled_profiles()
    from zcam.config.profile import PROFILE_DIR

    assert load_profile(PROFILE_DIR / "sim.toml") == by_name
    assert by_name.mask.kind == "mseq" and by_name.mask.order == 8
    assert by_name.stage.kind == "grbl"


def test_issue_example_line_for_reversed_soft_limits():
    lines = problems('[stage]\nkind = "grbl"\nsoft_limits_mm = [5, 2]\n')
    assert lines == [
        "rig.toml: stage.soft_limits_mm: expected [min, max] with min < max, got [5, 2]"
    ]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("[sensr]\n", "rig.toml: sensr: unknown key"),
        ('[stage]\nkind = "grbl"\nprot = "/dev/x"\n', "rig.toml: stage.prot: unknown key"),
        (
            '[stage]\nkind = "grbll"\n',
            "rig.toml: stage.kind: expected one of 'grbl', 'micromanager', 'zaber', got 'grbll'",
        ),
        (
            "[plan]\ngap_near_mm = 10\ngap_far_mm = 5\n",
            "rig.toml: plan.gap_near_mm: expected gap_near_mm < gap_far_mm",
        ),
        (
            "[sensor]\npixel_pitch_mm = -1\n",
            "rig.toml: sensor.pixel_pitch_mm: expected at least 0.0001, got -1",
        ),
        ('[mask]\nkind = "mura"\nsize = 8\n', "rig.toml: mask.size: expected a prime"),
        (
            '[recon]\ndepth_near_mm = "a"\n',
            "rig.toml: recon.depth_near_mm: expected a number, got 'a'",
        ),
        ("[plan\n", "rig.toml: not valid TOML"),
        (
            "[geometry]\ngap_per_stage_mm = 0\n",
            "rig.toml: geometry.gap_per_stage_mm: expected a finite, non-zero gain",
        ),
    ],
)
def test_each_problem_is_one_line_naming_file_and_field(text, expected):
    lines = problems(text)
    assert len(lines) == 1
    assert lines[0].startswith(expected), lines[0]


def test_soft_limits_that_would_drive_the_sensor_into_the_mask_are_refused():
    lines = problems(
        "[geometry]\ngap_at_stage_zero_mm = 2.0\ngap_per_stage_mm = -1.0\n"
        '[stage]\nkind = "grbl"\nsoft_limits_mm = [0.0, 3.0]\n'
    )
    assert lines == [
        "rig.toml: stage.soft_limits_mm: expected soft limits that keep the sensor at least "
        "geometry.min_safe_gap_mm (0.5 mm) behind the mask, but 3.0 mm gives a gap of -1 mm "
        "through geometry"
    ]


def test_several_problems_give_several_lines():
    lines = problems("[sensor]\npixel_pitch_mm = 0\nbit_depth = 13\n[typo]\n")
    assert len(lines) == 3
    assert {line.split(": ")[1] for line in lines} == {
        "sensor.pixel_pitch_mm",
        "sensor.bit_depth",
        "typo",
    }


def test_unknown_bundled_name_lists_the_bundled_ones():
    with pytest.raises(ProfileError, match=r"no such profile .*bundled: .*sim"):
        load_profile("no-such-profile")


def test_toml_text_round_trips_every_bundled_profile():
    for name in bundled_profiles():
        if name.startswith("bench-"):
            continue  # templates a bench user must fill in first (tests/test_stage_cli.py)
        profile = load_profile(name)
        text = toml_text.dumps(profile.model_dump(mode="json"))
        assert Profile.model_validate(tomllib.loads(text)) == profile


def test_defaults_fill_in_missing_blocks():
    profile = parse_profile('description = "defaults"\n')
    assert profile == Profile(description="defaults")
    assert profile.plan.spacing == "inverse"


# --- every value is strict and finite (issue 12 §6) ---------------------------------------------


def _settings_classes() -> list[type[Settings]]:
    """Every settings block zcam.config defines (subclasses of Settings, recursively)."""
    found, todo = [], [Settings]
    while todo:
        for sub in todo.pop().__subclasses__():
            public = sub.__module__.startswith("zcam.config.") and not sub.__name__.startswith("_")
            if public and sub not in found:
                found.append(sub)
            todo.append(sub)
    return sorted(found, key=lambda cls: cls.__name__)


EXAMPLES: dict[str, dict[str, Any]] = {
    "FileMask": {"pitch_mm": 0.03, "path": "/masks/mask.png"},
    "FileScene": {"path": "/scenes/scene.toml"},
    "SceneFile": {"objects": [{"kind": "points"}]},
    "OpenCVCamera": {"gain": 1.0, "frame_shape": [10, 20]},
    "BaslerCamera": {
        "serial_number": "40012345",
        "user_name": "rig",
        "pixel_format": "Mono12",
        "gain_db": 1.0,
        "black_level": 2.0,
        "roi_px": [0, 0, 64, 48],
        "emulator_images": "/frames",
    },
    "MicroManagerCamera": {
        "config_file": "/mm/rig.cfg",
        "micromanager_path": "/mm",
        "device": "Camera",
    },
    "GrblStage": {
        "steps_per_mm": 800.0,
        "home_position_mm": 12.0,
        "controller_settings": {"$22": 1.0},
    },
    "ZaberStage": {"home_position_mm": 0.0},
    "StageBlock": {"home_position_mm": 12.0},
    "MicroManagerStage": {
        "config_file": "/mm/rig.cfg",
        "micromanager_path": "/mm",
        "device": "Z",
        "soft_limits_mm": [0.5, 9.0],
        "home_direction": "negative",
        "home_position_mm": 0.0,
    },
    "SerialStageBlock": {"home_position_mm": 12.0},
    "ReconSettings": {"lambda_rel": 0.01, "roi": [0, 0, 64, 48]},
    "PlanSettings": {"spacing": "explicit", "gaps_mm": [5.0, 6.0]},
    "PointsScene": {"weights": [1.0]},
    "SpheresScene": {"weights": [1.0]},
    "PlaneScene": {"pattern": "file", "path": "/textures/t.png"},
    "CloudScene": {"path": "/clouds/c.npy"},
    "CameraFaults": {"drop_captures": [1], "stale_captures": [2], "saturate_captures": [3]},
    "StageFaults": {
        "drop_reply_to": 1,
        "corrupt_reply_to": 2,
        "stall_on_move": 3,
        "reset_at": 4,
        "disconnect_after": 5,
        "reset_before": 6,
    },
    "Profile": {"sim": {}},
}
"""Inputs that give every field of a block a value (the defaults leave some at None or empty)."""

PROBES: dict[type, list[tuple[Any, set[str]]]] = {
    float: [
        (math.inf, {"finite_number"}),
        (-math.inf, {"finite_number"}),
        (math.nan, {"finite_number"}),
        (True, {"float_type"}),
        ("0.5", {"float_type"}),
    ],
    int: [
        (True, {"int_type"}),
        (1.5, {"int_type"}),
        ("1", {"int_type"}),
        (2**64, {"less_than", "less_than_equal", "int_parsing_size"}),
    ],
    bool: [(1, {"bool_type"}), ("true", {"bool_type"})],
    str: [(5, {"string_type", "literal_error", "value_error"})],
    Path: [(5, {"value_error"})],
}
"""For each type of value: wrong inputs, and the pydantic error types that say why (a wrong
input refused for another reason, such as True read as 1 and then out of range, fails)."""
OWN_CHECK = {
    ("OpenCVCamera", "source"),
    ("SensorSettings", "bit_depth"),
    ("ReconSettings", "lambda_rel"),  # a number or "auto", one message for both
}
"""Fields whose own validator refuses a wrong type first (a `value_error` naming the type)."""
ALSO_VALID = {("OpenCVCamera", "source"): ("1",), ("ReconSettings", "scene_margin"): (5,)}
"""Probes that are right for a field of two types (a camera source is an index or a path)."""


def _leaves(value: Any, loc: tuple[Any, ...]) -> list[tuple[tuple[Any, ...], type]]:
    """(location, type) of every scalar inside a field's value (into lists, not into blocks)."""
    if isinstance(value, tuple | list):
        return [leaf for i, item in enumerate(value) for leaf in _leaves(item, (*loc, i))]
    if isinstance(value, dict):
        return [leaf for key, item in value.items() for leaf in _leaves(item, (*loc, key))]
    if isinstance(value, pydantic.BaseModel) or value is None:
        return []
    kind = next(t for t in (bool, int, float, str, Path) if isinstance(value, t))
    return [(loc, kind)]


def _replaced(data: Any, loc: tuple[Any, ...], new: Any) -> Any:
    if not loc:
        return new
    head, rest = loc[0], loc[1:]
    if isinstance(data, dict):
        return {**data, head: _replaced(data[head], rest, new)}
    items = list(data)
    items[head] = _replaced(items[head], rest, new)
    return items


@pytest.mark.parametrize("cls", _settings_classes(), ids=lambda cls: cls.__name__)
def test_every_value_of_every_block_is_strict_and_finite(cls):
    data = cls.model_validate(EXAMPLES.get(cls.__name__, {})).model_dump(mode="json")
    example = cls.model_validate(data)
    probed = set()
    for name in cls.model_fields:
        for loc, kind in _leaves(getattr(example, name), (name,)):
            probed.add(name)
            for wrong, reasons in PROBES[kind]:
                if wrong in ALSO_VALID.get((cls.__name__, name), ()):
                    continue
                with pytest.raises(pydantic.ValidationError) as caught:
                    cls.model_validate(_replaced(data, loc, wrong))
                errors = caught.value.errors()
                found = {e["type"] for e in errors if tuple(e["loc"])[: len(loc)] == loc}
                if (cls.__name__, name) in OWN_CHECK:
                    reasons = {*reasons, "value_error"}
                assert found & reasons, f"{cls.__name__}.{loc} = {wrong!r}: {caught.value}"

    def is_block(value: Any) -> bool:  # a block, or a list of blocks (SceneFile.objects)
        items = value if isinstance(value, tuple) and value else (value,)
        return all(isinstance(item, pydantic.BaseModel) for item in items)

    unprobed = {
        name for name in cls.model_fields.keys() - probed if not is_block(getattr(example, name))
    }
    assert not unprobed, f"give {cls.__name__}.{sorted(unprobed)} a value in EXAMPLES"


def test_an_integer_where_a_float_is_meant_is_still_a_float():
    profile = parse_profile('[stage]\nkind = "grbl"\nreply_timeout_s = 1\nsoft_limits_mm = [4, 11]')
    assert profile.stage.reply_timeout_s == 1.0 and isinstance(profile.stage.reply_timeout_s, float)
    assert profile.stage.soft_limits_mm == (4.0, 11.0)
