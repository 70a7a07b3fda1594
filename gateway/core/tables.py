"""Car-file tables whose keys only their owner knows: kept as written, checked by it.

The config loader parses a field of one of these types with its ``parse``; the driver or
model that owns the field validates the names (the DAQ its channels, the twin its car).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass
from typing import Any

from gateway.core.errors import ConfigError


@dataclass(frozen=True, slots=True)
class TableMap:
    """Named sub-tables whose keys depend on a kind (the DAQ's channels, by sensor): kept
    as written, in order, and validated by their owner."""

    tables: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()

    def as_dict(self) -> dict[str, dict[str, Any]]:
        """``{name: {key: value}}``."""
        return {name: dict(items) for name, items in self.tables}

    @classmethod
    def parse(cls, value: Any, key: str, source: str) -> TableMap:
        """From the TOML table ``[key]`` whose entries are tables."""
        if not isinstance(value, dict) or not all(isinstance(v, dict) for v in value.values()):
            raise ConfigError(f"{source}: [{key}] must hold one table per name, e.g. "
                              f"[{key}.bus_voltage]")
        return cls(tuple((n, tuple(t.items())) for n, t in value.items()))


@dataclass(frozen=True, slots=True)
class ParamMap:
    """A flat table of named values (the twin's car parameters): kept as written and
    validated by their owner, which knows the names."""

    items: tuple[tuple[str, Any], ...] = ()

    def as_dict(self) -> dict[str, Any]:
        """``{name: value}``."""
        return dict(self.items)

    @classmethod
    def of(cls, **items: Any) -> ParamMap:
        """From keyword arguments (in code; a car file gives a TOML table)."""
        return cls(tuple(items.items()))

    @classmethod
    def parse(cls, value: Any, key: str, source: str) -> ParamMap:
        """From the TOML table ``[key]`` of scalar values."""
        if not isinstance(value, dict) or any(isinstance(v, (dict, list)) for v in
                                              value.values()):
            raise ConfigError(f"{source}: [{key}] must hold plain values, e.g. mass_kg = 600")
        return cls(tuple(value.items()))


def choices(hint: Any) -> tuple[Any, ...] | None:
    """The allowed values of a ``Literal[...]`` type hint (also inside ``X | None``)."""
    if typing.get_origin(hint) is typing.Literal:
        return typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        for arg in typing.get_args(hint):
            found = choices(arg)
            if found is not None:
                return found
    return None


def check_choices(obj: Any, where: str) -> None:
    """Every ``Literal``-typed field of the dataclass ``obj`` (and of the dataclasses in
    it) holds one of its values; ConfigError naming ``where.field`` and the allowed ones."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            check_choices(value, f"{where}.{f.name}")
            continue
        allowed = choices(hints[f.name])
        if allowed is not None and value not in allowed and value is not None:
            raise ConfigError(f"{where}.{f.name} = {value!r}; allowed: "
                              f"{', '.join(map(str, allowed))}")
