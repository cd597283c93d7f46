"""How a validation error reads: one line per problem, `dotted.field: expected …, got …`.

`validation_lines(exc, model)` turns a pydantic `ValidationError` of `model` (a profile, one of
its blocks, a scene file, the API's arguments) into those lines: pydantic's words rewritten as a
profile's reader knows them ("expected a number", "unknown key (check its spelling)"), the field
dotted from the model down (the tags of a discriminated union left out), and the value given
quoted as the profile wrote it (true, not True). A value still holding the bundled templates'
placeholder asks for the bench value instead.
"""

from __future__ import annotations

import re
from typing import Any

import pydantic

from zcam.config.stage import PLACEHOLDER

_MESSAGE_REWRITES = [
    (re.compile(r"^Value error, "), ""),
    (re.compile(r"^Assertion failed, "), ""),
    (re.compile(r"^Input should be a valid number.*$"), "expected a number"),
    (re.compile(r"^Input should be a valid integer.*$"), "expected an integer"),
    (re.compile(r"^Input should be a valid boolean.*$"), "expected true or false"),
    (re.compile(r"^Input should be a valid string$"), "expected a string (in quotes)"),
    (re.compile(r"^Input should be a valid (tuple|list|array)$"), "expected a list [..]"),
    (
        re.compile(r"^Input should be a valid dictionary.*$"),
        "expected a table of keys ([section] or {key = value})",
    ),
    (re.compile(r"^Input should be less than or equal to "), "expected at most "),
    (re.compile(r"^Input should be greater than or equal to "), "expected at least "),
    (re.compile(r"^Input should be "), "expected "),
    (re.compile(r"^Extra inputs are not permitted$"), "unknown key (check its spelling)"),
    (re.compile(r"^Field required$"), "missing (a value is required)"),
    (
        re.compile(
            r"^(Tuple|List|Value) should have at most (\d+) items? after validation, not (\d+)$"
        ),
        r"expected at most \2 items",
    ),
    (
        re.compile(
            r"^Input tag '(.*)' found using 'kind' does not match any of the expected tags: (.*)$"
        ),
        r"kind: expected one of \2, got '\1'",
    ),
]
MAX_SHOWN = 80
"""Characters of a given value that a message quotes."""


def _readable(message: str) -> str:
    for pattern, replacement in _MESSAGE_REWRITES:
        message = pattern.sub(replacement, message)
    return message


def _shown(value: Any) -> str:
    """A value as the profile wrote it (true, not True), cut to `MAX_SHOWN` characters."""

    def toml(item: Any) -> str:
        if isinstance(item, bool):
            return "true" if item else "false"
        if isinstance(item, list | tuple):
            return "[" + ", ".join(toml(v) for v in item[: MAX_SHOWN // 2]) + "]"
        return repr(item)

    text = toml(value)
    return text if len(text) <= MAX_SHOWN else text[: MAX_SHOWN - 1] + "…"


def _dotted(loc: tuple[Any, ...], model: type[pydantic.BaseModel]) -> tuple[list[str], Any]:
    """Dotted field path, dropping the tags pydantic inserts for discriminated unions.

    Also returns what the path leads to: a model class, a {tag: model} dict or None.
    """
    parts: list[str] = []
    current: Any = model
    for item in loc:
        fields = getattr(current, "model_fields", None)
        if isinstance(item, int):
            parts[-1:] = [f"{parts[-1]}[{item}]"] if parts else [f"[{item}]"]
            continue
        if fields is not None and item in fields:
            parts.append(str(item))
            current = _member_type(fields[item].annotation)
        elif isinstance(current, dict) and item in current:
            current = current[item]
        else:
            parts.append(str(item))
            current = None
    return parts, current


def _member_type(annotation: Any) -> Any:
    """A model class, or a {tag: model} dict for a discriminated union, or None."""
    if isinstance(annotation, type) and issubclass(annotation, pydantic.BaseModel):
        return annotation
    members = [a for a in getattr(annotation, "__args__", ()) if a is not type(None)]
    models = [_member_type(a) for a in members]
    models = [m for m in models if m is not None]
    if not models:
        return None
    if len(models) == 1:
        return models[0]
    tagged: dict[str, Any] = {}
    for m in models:
        if isinstance(m, dict):
            tagged.update(m)
        elif "kind" in m.model_fields:
            tagged[m.model_fields["kind"].default] = m
    return tagged


def _line(error: Any, model: type[pydantic.BaseModel]) -> str:
    loc = tuple(error["loc"])
    given = error.get("input")
    if error["type"] == "missing" and loc and isinstance(loc[-1], int):
        parts, _ = _dotted(loc[:-1], model)
        return f"{'.'.join(parts)}: expected at least {loc[-1] + 1} items, got {_shown(given)}"
    parts, target = _dotted(loc, model)
    if error["type"] == "union_tag_not_found":
        tags = ", ".join(repr(tag) for tag in target) if isinstance(target, dict) else "a kind"
        return f"{'.'.join([*parts, 'kind'])}: missing; expected one of {tags}"
    message = _readable(error["msg"])
    if isinstance(given, str) and given.startswith(PLACEHOLDER):
        message = "fill in this bench value (see the comment above it in the profile)"
    named = re.match(r"^([a-z_][a-z0-9_.]*): (.*)$", message)
    if named:
        parts.append(named.group(1))
        message = named.group(2)
    if error["type"] != "missing" and not isinstance(given, dict) and "got " not in message:
        message = f"{message}, got {_shown(given)}"
    return f"{'.'.join(parts) or '(top level)'}: {message}"


def validation_lines(exc: pydantic.ValidationError, model: type[pydantic.BaseModel]) -> list[str]:
    """One line per validation error: `dotted.field: expected …, got …`."""
    return [_line(error, model) for error in exc.errors(include_url=False)]
