"""What an installed zcam tells its reader: `help(zcam)` points to a DESIGN.md that ships with
the package (CI runs the suite against a non-editable install), and the classes the API hands
out say what they hold, how to get one and what they do."""

from __future__ import annotations

import importlib.resources
import re
from pathlib import Path

import pytest

import zcam

REPOSITORY_DESIGN = Path(__file__).resolve().parent.parent / "docs" / "DESIGN.md"


def test_the_design_contract_cited_by_help_ships_with_the_package():
    assert 'importlib.resources.files("zcam") / "docs" / "DESIGN.md"' in zcam.__doc__
    installed = importlib.resources.files("zcam") / "docs" / "DESIGN.md"
    assert installed.is_file()
    assert installed.read_text(encoding="utf-8") == REPOSITORY_DESIGN.read_text(encoding="utf-8")


@pytest.mark.parametrize(
    ("name", "getter"),
    [("Calibration", "zcam.calibrate"), ("Run", "zcam.open_run"), ("Profile", "zcam.load_profile")],
)
def test_the_api_classes_say_what_they_hold_how_to_get_one_and_their_methods(name, getter):
    cls = getattr(zcam, name)
    doc = cls.__doc__ or ""
    assert len(doc.strip().splitlines()) >= 6, doc
    assert getter in doc
    # Every method the docstring names as `name(...)` is one the class has.
    named = set(re.findall(r"`(\w+)\(", doc)) - {getter.split(".")[-1]}
    named -= {"ideal_calibration", "validate_profile"}  # module functions, named as such
    assert named, doc
    assert all(hasattr(cls, method) for method in named), sorted(
        m for m in named if not hasattr(cls, m)
    )
