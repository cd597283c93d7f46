"""Arguments of the Python API, checked as strictly as a profile's values.

An API function checks its arguments before any work with an `Arguments` model whose fields
are its parameters, with the value types of `config.base` (DESIGN.md §8): `"0.5"` or `True` is
not a number, 2.5 is not an integer, 1 reads as 1.0. A wrong value is an `InputError`, one line
per parameter, `NAME: expected …, got …`, with the value as Python writes it. A parameter that
takes one of several forms (a depth, or one depth per run) says so in its field's
`description`, which the line quotes instead of each form's complaint. A numpy scalar or array
counts as the number or list it holds (`np.int64(30)` is an integer, `np.float64(2.5)` is not). A path argument is a `str`
or an `os.PathLike` (`PathArgument` in a model, `as_path` alone). A line names the parameter as
its reader knows it (`zcam.config.names.option`): on the command line, by its flag.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any, Self

import pydantic
from pydantic import BaseModel, BeforeValidator, ConfigDict

from zcam.config.errors import InputError
from zcam.config.messages import validation_lines
from zcam.config.names import option

MAX_SHOWN = 80
"""Characters of a given value that a message quotes."""


def checked_bool(name: str, value: Any) -> bool:
    """`value` when it is a bool, else InputError naming the parameter `name`."""
    if isinstance(value, bool):
        return value
    raise InputError(f"{name}: expected True or False, got {shown(value)}")


def shown(value: Any) -> str:
    """`value` as Python writes it, cut to `MAX_SHOWN` characters."""
    text = repr(value)
    return text if len(text) <= MAX_SHOWN else text[: MAX_SHOWN - 1] + "…"


def as_path(name: str, value: Any, expected: str = "a path") -> Path:
    """`value` as a Path, or InputError naming the parameter `name` (and what it is, `expected`)
    unless it is a `str` or an `os.PathLike`."""
    if isinstance(value, str | os.PathLike):
        return Path(value)
    raise InputError(f"{name}: expected {expected} (a str or a pathlib.Path), got {shown(value)}")


def _path_argument(value: Any) -> Path:
    if isinstance(value, str | os.PathLike):
        return Path(value)
    raise ValueError("expected a path (a str or a pathlib.Path)")


PathArgument = Annotated[Path, BeforeValidator(_path_argument)]
"""A path argument: a `str` or an `os.PathLike`, as a Path."""


class Arguments(BaseModel):
    """The checked arguments of one API function (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)

    @classmethod
    def checked(cls, **values: Any) -> Self:
        """The arguments validated, or InputError with one line per wrong parameter."""
        try:
            return cls.model_validate({name: _plain(value) for name, value in values.items()})
        except pydantic.ValidationError as exc:
            raise InputError("\n".join(_lines(cls, exc, values))) from None


def _plain(value: Any) -> Any:
    """A numpy scalar or array as the Python number or list it holds (`tolist`), so that
    `np.int64(30)` is an integer and `np.arange(3)` a list, also inside a list or a tuple;
    anything else as it is."""
    if isinstance(value, list):
        return [_plain(item) for item in value]
    if isinstance(value, tuple):
        return tuple(_plain(item) for item in value)
    tolist = getattr(value, "tolist", None)
    return tolist() if callable(tolist) and not isinstance(value, str | bytes) else value


_PYTHON_WORDS = (
    ("expected true or false", "expected True or False"),
    ("expected a string (in quotes)", "expected a str"),
    ("expected a list [..]", "expected a sequence"),
)
"""A profile's words for a type (`config.profile`) and a Python caller's."""


def _lines(
    model: type[Arguments], exc: pydantic.ValidationError, values: dict[str, Any]
) -> list[str]:
    """One line per wrong parameter: its field's description when it has one, else the line a
    profile would get, in a Python caller's words and with the value as Python writes it."""
    lines: list[str] = []
    for error, line in zip(
        exc.errors(include_url=False), validation_lines(exc, model), strict=True
    ):
        name = str(error["loc"][0]) if error["loc"] else ""
        field = model.model_fields.get(name)
        if field is not None and field.description:
            line = f"{name}: expected {field.description}, got {shown(values[name])}"
        else:
            for profile_words, python_words in _PYTHON_WORDS:
                line = line.replace(profile_words, python_words)
            head, sep, _ = line.rpartition(", got ")
            given = error.get("input")
            if sep and not isinstance(given, dict):
                line = f"{head}, got {shown(given)}"
        head, sep, rest = line.partition(": ")
        if sep and head in model.model_fields:
            line = f"{option(head)}: {rest}"
        if line not in lines:
            lines.append(line)
    return lines
