"""Registries of the device backends a profile's blocks name by `kind` (cameras, stages).

A registry maps each `kind` to its backend entry, which carries the settings model of that kind
(a `Settings` subclass whose `kind` field is `Literal[KIND] = KIND`) and whatever else the
backend declares about itself. The profile's block for it (`[camera]`, `[stage]`) is typed with
`registry.block()`: its base settings model, validated by looking up the registered model for
the block's `kind` when the profile is validated, and serialized as that model (pydantic's
`SerializeAsAny`). So a kind registered at any time, by zcam or by a caller of
`register`, is accepted by every profile validated from then on; nothing is rebuilt.

Problems read as the rest of a profile's do (config.profile): a block without a kind is
`stage.kind: missing; expected one of 'grbl', 'zaber'`, an unknown kind `stage.kind: expected
one of 'grbl', 'zaber', got 'grbll'`, and a problem inside the block names its key
(`stage.soft_limits_mm: …`), the kinds listed in sorted order.
"""

from __future__ import annotations

from typing import Annotated, Any, Generic, Protocol, TypeVar

from pydantic import SerializeAsAny, ValidationInfo, ValidatorFunctionWrapHandler, WrapValidator
from pydantic_core import PydanticCustomError

from zcam.config.base import Settings
from zcam.config.errors import InputError


class Backend(Protocol):
    """What every registry entry has: its kind and its settings model."""

    @property
    def kind(self) -> str: ...

    @property
    def settings(self) -> type[Settings]: ...


E = TypeVar("E", bound=Backend)


class Registry(Generic[E]):
    """The backends of one profile block (`section`, e.g. "stage"), by kind."""

    def __init__(self, section: str, base: type[Settings]) -> None:
        self.section = section
        self.base = base
        self._entries: dict[str, E] = {}

    def register(self, entry: E) -> E:
        """Add (or replace) a backend; profiles accept its kind from then on."""
        kind_field = entry.settings.model_fields.get("kind")
        if kind_field is None or kind_field.default != entry.kind:
            raise InputError(
                f"{self.section} backend {entry.kind!r}: its settings model needs "
                f"kind: Literal[{entry.kind!r}] = {entry.kind!r}"
            )
        if not issubclass(entry.settings, self.base):
            raise InputError(
                f"{self.section} backend {entry.kind!r}: its settings model must be a "
                f"{self.base.__name__}, got {entry.settings.__name__}"
            )
        self._entries[entry.kind] = entry
        return entry

    def unregister(self, kind: str) -> None:
        """Remove a backend (a test's own, when it is done)."""
        self._entries.pop(kind, None)

    def kinds(self) -> list[str]:
        """The registered kinds, sorted."""
        return sorted(self._entries)

    def values(self) -> list[E]:
        """The registered backends, in the order of `kinds`."""
        return [self._entries[kind] for kind in self.kinds()]

    def __contains__(self, kind: object) -> bool:
        return kind in self._entries

    def get(self, kind: str) -> E | None:
        """The backend of a kind, or None."""
        return self._entries.get(kind)

    def __getitem__(self, kind: str) -> E:
        """The backend of a kind; InputError listing the registered kinds when unknown."""
        entry = self._entries.get(kind)
        if entry is None:
            raise InputError(f"{self.section}.kind: {self.expected()}, got {kind!r}")
        return entry

    def expected(self) -> str:
        """`expected one of 'a', 'b'`: the registered kinds, as a message says them."""
        return f"expected one of {', '.join(map(repr, self.kinds()))}"

    def validate_block(
        self, value: Any, handler: ValidatorFunctionWrapHandler, info: ValidationInfo
    ) -> Any:
        """Validate a block with the settings model its `kind` names (a wrap validator)."""
        if isinstance(value, self.base):
            return value
        if not isinstance(value, dict):
            return handler(value)  # refused as the base model refuses a non-table
        if "kind" not in value:
            raise PydanticCustomError("kind_missing", f"kind: missing; {self.expected()}")
        kind = value["kind"]
        entry = self._entries.get(kind) if isinstance(kind, str) else None
        if entry is None:
            raise PydanticCustomError("kind_unknown", f"kind: {self.expected()}, got {kind!r}")
        return entry.settings.model_validate(value, context=info.context)

    def block(self) -> Any:
        """The type of the profile's block: the base model, validated by kind (see above)."""
        return Annotated[self.base, SerializeAsAny(), WrapValidator(self.validate_block)]
