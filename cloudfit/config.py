"""Typed configuration sections that reject unknown keys.

Each section is a dataclass whose fields carry their kind and limits in ``metadata``; ``parse_section``
turns a TOML table into it and raises one ``CloudfitInputError`` line naming the file, the key, what
was expected and what was found."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from cloudfit.errors import CloudfitInputError

MISSING = dataclasses.MISSING


def spec(kind: str, default: Any = MISSING, *, min: float | None = None, max: float | None = None,
         min_exclusive: bool = False, max_exclusive: bool = False, choices: tuple | None = None,
         unit: str = "", doc: str = ""):
    """A dataclass field with a kind (float, int, str, bool, vec3, rgb, float|vec3, path) and limits."""
    meta = dict(kind=kind, min=min, max=max, min_exclusive=min_exclusive, max_exclusive=max_exclusive,
                choices=choices, unit=unit, doc=doc)
    if default is MISSING:
        return dataclasses.field(metadata=meta)
    if isinstance(default, (list, dict)):
        def copy_default(d: Any = default) -> Any:  # a fresh list / dict per instance
            return list(d) if isinstance(d, list) else dict(d)

        return dataclasses.field(default_factory=copy_default, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_value(value: Any, meta: dict, where: str, file: str | None) -> Any:
    kind = meta["kind"]

    def fail(expected: str, fix: str | None = None):
        raise CloudfitInputError("invalid value", file=file, key=where, expected=expected, got=value, fix=fix)

    if value is None:
        return None
    if kind == "float":
        if not _is_number(value):
            fail("a number" + (f" in {meta['unit']}" if meta["unit"] else ""))
        value = float(value)
        if not math.isfinite(value):
            fail("a finite number")
    elif kind == "int":
        if not isinstance(value, int) or isinstance(value, bool):
            fail("an integer")
    elif kind == "bool":
        if not isinstance(value, bool):
            fail("true or false")
    elif kind in ("str", "path"):
        if not isinstance(value, str):
            fail("a string")
    elif kind in ("vec3", "rgb"):
        if _is_number(value) and kind == "rgb":
            value = [float(value)] * 3
        if not (isinstance(value, (list, tuple)) and len(value) == 3 and all(_is_number(x) for x in value)):
            fail("a list of 3 numbers")
        value = [float(x) for x in value]
        if not all(math.isfinite(x) for x in value):
            fail("3 finite numbers")
    elif kind == "list":
        if not isinstance(value, list):
            fail("a list")
        return value
    else:  # pragma: no cover - schema error
        raise AssertionError(kind)
    if meta["choices"] is not None and value not in meta["choices"]:
        fail("one of " + ", ".join(repr(c) for c in meta["choices"]))
    nums = value if isinstance(value, list) else [value] if _is_number(value) else []
    for x in nums:
        lo, hi = meta["min"], meta["max"]
        if lo is not None and (x < lo or (meta["min_exclusive"] and x == lo)):
            fail(f"{'>' if meta['min_exclusive'] else '>='} {lo}")
        if hi is not None and (x > hi or (meta["max_exclusive"] and x == hi)):
            fail(f"{'<' if meta['max_exclusive'] else '<='} {hi}")
    return value


def parse_section(cls, data: Any, section: str, file: str | None = None, extra_kinds: dict | None = None):
    """Build dataclass ``cls`` from a TOML table, rejecting unknown keys and checking every value.

    ``extra_kinds`` maps a field-kind prefix to a parser ``(value, metadata, where, file) -> value``
    for kinds this module does not know (e.g. the dataset's drawn distributions)."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise CloudfitInputError("must be a table", file=file, key=section, expected="a [section] table", got=type(data).__name__)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields:
            raise CloudfitInputError(f"unknown key in [{section}]", file=file, key=f"{section}.{key}",
                                     fix="known keys: " + ", ".join(sorted(fields)))
    kwargs = {}
    for name, f in fields.items():
        where = f"{section}.{name}"
        meta = dict(f.metadata)
        parser = next((fn for prefix, fn in (extra_kinds or {}).items() if meta["kind"].startswith(prefix)), _check_value)
        if name in data:
            kwargs[name] = parser(data[name], meta, where, file)
        elif parser is not _check_value and f.default is not MISSING:
            kwargs[name] = parser(f.default, meta, where, file)
        elif parser is not _check_value and f.default_factory is not MISSING:  # type: ignore[misc]
            kwargs[name] = parser(f.default_factory(), meta, where, file)  # type: ignore[misc]
        elif f.default is MISSING and f.default_factory is MISSING:  # type: ignore[misc]
            raise CloudfitInputError(f"missing required key in [{section}]", file=file, key=where,
                                     expected=f.metadata.get("doc") or f.metadata["kind"], got=None,
                                     fix=f"add '{name} = ...' to [{section}]")
    return cls(**kwargs)


def section_doc(cls) -> list[tuple[str, str, str, str, str]]:
    """(key, kind, default, unit, doc) rows for the docs."""
    rows = []
    for f in dataclasses.fields(cls):
        m = f.metadata
        if f.default is not MISSING:
            default = repr(f.default)
        elif f.default_factory is not MISSING:  # type: ignore[misc]
            default = repr(f.default_factory())  # type: ignore[misc]
        else:
            default = "required"
        rows.append((f.name, m["kind"], default, m["unit"], m["doc"]))
    return rows


def parse_set(text: str, *, dotted: bool = True) -> tuple[list[str], Any]:
    """One ``--set KEY=VALUE`` (the same syntax for ``render``, ``fit`` and ``generate``): the key
    split at dots (``section.key``; with ``dotted=False`` a bare ``key`` is allowed too) and the
    value parsed as TOML (``0.8``, ``[1, 2]``, ``"auto"``), a bare word read as a string."""
    import tomllib

    key, eq, value = text.partition("=")
    parts = [p.strip() for p in key.split(".")]
    if not eq or not all(parts) or (dotted and len(parts) < 2):
        raise CloudfitInputError("bad --set", key="--set", expected="section.key=value" if dotted else "key=value",
                                 got=text)
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    return parts, parsed


def apply_set(data: dict, text: str, *, file: str | None = None) -> dict:
    """Apply one ``--set section.key=value`` to a configuration dictionary in place (and return it).
    A section that is an array of tables (``[[camera]]``) takes the value in every entry."""
    parts, value = parse_set(text)
    node: Any = data
    for i, name in enumerate(parts[:-1]):
        if isinstance(node, list):
            for entry in node:
                apply_set(entry, ".".join(parts[i:]) + "=" + text.partition("=")[2], file=file)
            return data
        nxt = node.setdefault(name, {})
        if not isinstance(nxt, (dict, list)):
            raise CloudfitInputError("must be a table", file=file, key=".".join(parts[: i + 1]),
                                     expected="a [section] table", got=type(nxt).__name__)
        node = nxt
    if isinstance(node, list):
        for entry in node:
            entry[parts[-1]] = value
    else:
        node[parts[-1]] = value
    return data
