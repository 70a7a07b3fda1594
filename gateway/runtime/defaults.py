"""The annotated default car file (``sungate config --defaults``), made from the config
dataclasses themselves: each table's docstring and each key's comment in the source are
its documentation, so the reference cannot drift from what the loader accepts."""

from __future__ import annotations

import dataclasses
import inspect
import io
import textwrap
import tokenize
import typing
from collections.abc import Iterator
from typing import Any

from gateway.core.tables import ParamMap, TableMap
from gateway.runtime.config import CarConfig

WIDTH = 92  # comment lines are wrapped to this
HEX_SUFFIXES = ("_address", "_id", "_mask", "rsw")  # ids and bit fields read best in hex


def field_comments(cls: type) -> dict[str, str]:
    """``{field: comment}`` from the ``# ...`` comments on (and right after) each field's
    line in ``cls``'s source; a comment line of its own above a field belongs to it."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    names = {f.name for f in dataclasses.fields(cls)}
    out: dict[str, str] = {}
    pending: list[str] = []
    current: str | None = None
    tokens = tokenize.generate_tokens(io.StringIO(source).readline)
    line_start = True
    for tok in tokens:
        if tok.type == tokenize.COMMENT:
            text = tok.string.lstrip("#").strip()
            if line_start:
                pending.append(text)  # a comment line of its own: for the next field
            elif current is not None:
                out[current] = " ".join(filter(None, (out.get(current, ""), text)))
            continue
        if tok.type in (tokenize.NL, tokenize.NEWLINE):
            line_start = True
            continue
        if tok.type in (tokenize.INDENT, tokenize.DEDENT):
            continue
        if line_start:
            line_start = False
            current = tok.string if tok.type == tokenize.NAME and tok.string in names else None
            if current is not None and pending:
                out[current] = " ".join(pending)
            if tok.type != tokenize.STRING:
                pending = []
    return out


def leaf_keys(obj: Any, path: str = "") -> list[tuple[str, type, str]]:
    """(dotted key, owning class, field name) of every key of the car file under ``obj``
    (tables of their owner's own keys, such as ``[devices.daq.channels]``, count as one)."""
    out: list[tuple[str, type, str]] = []
    for f, value, key in _entries(obj, path):
        if _is_table(value):
            out += leaf_keys(value, key)
        else:
            out.append((key, type(obj), f.name))
    return out


def _entries(obj: Any, path: str) -> Iterator[tuple[dataclasses.Field[Any], Any, str]]:
    """(field, value, dotted key) of a config table's keys (not the loader's bookkeeping)."""
    for f in dataclasses.fields(obj):
        if f.name not in ("source", "text"):
            yield f, getattr(obj, f.name), f"{path}.{f.name}" if path else f.name


def _is_table(value: Any) -> bool:
    """A nested config table (not a table its owner parses itself)."""
    return dataclasses.is_dataclass(value) and not isinstance(value, (TableMap, ParamMap))


def _value(value: Any, *, hexadecimal: bool = False) -> str | None:
    """``value`` in TOML, or None when TOML cannot spell it (unset)."""
    if value is None:
        return None
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, int):
        return f"0x{value:X}" if hexadecimal else str(value)
    return None


def _comment(text: str, indent: str = "") -> list[str]:
    return [f"{indent}# {line}" for line in textwrap.wrap(text, WIDTH - len(indent) - 2)]


def _doc(cls: type) -> str:
    doc = inspect.getdoc(cls) or ""
    return " ".join(doc.split())


def _table(obj: Any, path: str, out: list[str]) -> None:
    cls = type(obj)
    hints = typing.get_type_hints(cls)
    comments = field_comments(cls)
    sub: list[tuple[str, Any]] = []
    lines: list[str] = []
    for f, value, key in _entries(obj, path):
        if _is_table(value):
            sub.append((key, value))
            continue
        note = comments.get(f.name, "")
        allowed = typing.get_args(hints[f.name]) if typing.get_origin(
            hints[f.name]) is typing.Literal else ()
        if allowed:
            note = f"{note} (one of: {', '.join(map(str, allowed))})".strip()
        if isinstance(value, (TableMap, ParamMap)):
            lines += _comment(f"[{key}]: {note or 'a table of its own'}")
            continue
        spelled = _value(value, hexadecimal=f.name.endswith(HEX_SUFFIXES))
        lines += _comment(note) if note else []
        lines.append(f"{f.name} = {spelled}" if spelled is not None
                     else f"# {f.name} = (unset)")
    if path and lines:
        out.append("")
        out += _comment(_doc(cls))
        out.append(f"[{path}]")
        out += lines
    for key, value in sub:
        _table(value, key, out)


def defaults_toml() -> str:
    """The reference car as a commented TOML file that loads to the built-in default."""
    out = ["# sungate car file: every key with the reference car's default (the paper's Sun",
           "# Shuttle III on emulated devices). A car file sets only what differs; errors",
           "# name the file, the key and the allowed values."]
    _table(CarConfig(), "", out)
    return "\n".join(out) + "\n"
