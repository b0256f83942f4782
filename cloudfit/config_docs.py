"""The docs' key tables, generated from the configuration schema (``cloudfit.config``).

docs/scene-format.md (every scene key), docs/fitting.md (the fit options) and docs/dataset.md (the
dataset config keys) hold their tables between ``<!-- BEGIN generated: NAME -->`` and
``<!-- END generated -->``; everything around the markers is hand-written. The tables are made
from each section's JSON schema (``model_json_schema()``), so what they say (type, default, unit,
limits, choices, meaning) is what the validator checks; tests/test_config_docs.py fails when a table
is stale.

    python -m cloudfit.config_docs            # rewrite the tables in docs/
    python -m cloudfit.config_docs --check    # exit 1 if a table is stale
    python -m cloudfit.config_docs --json-schema scene|fit|dataset   # print a JSON schema
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import BaseModel

DOCS = Path(__file__).resolve().parents[1] / "docs"
END = "<!-- END generated -->"

_TYPES = {"number": "float", "integer": "int", "boolean": "bool", "string": "str", "object": "table", "null": "none"}


def _resolve(prop: dict, defs: dict) -> dict:
    ref = prop.get("$ref")
    return defs[ref.rsplit("/", 1)[-1]] if ref else prop


def _members(prop: dict, defs: dict) -> list[dict]:
    """The non-null alternatives of a property (``X | None`` -> [X])."""
    options = prop.get("anyOf") if not prop.get("drawn") else None
    if options is None:
        return [_resolve(prop, defs)]
    return [_resolve(p, defs) for p in options if p.get("type") != "null"]


def _type(p: dict, defs: dict) -> str:
    if "kind" in p:
        return p["kind"]
    if "anyOf" in p:
        return " or ".join(_type(_resolve(m, defs), defs) for m in p["anyOf"] if m.get("type") != "null")
    t = p.get("type")
    if t == "array":
        item = _resolve(p.get("items", {}), defs)
        return "list of " + ("tables" if item.get("type") == "object" else _type(item, defs))
    if t == "object" and isinstance(p.get("additionalProperties"), dict):
        return "table of " + _type(p["additionalProperties"], defs)
    return _TYPES.get(str(t), str(t))


def _num(v: Any) -> str:
    if isinstance(v, float) and v.is_integer() and abs(v) < 1e5:
        return str(int(v))
    return f"{v:g}".replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


def _limits(p: dict) -> str:
    lo, lo_open = (p["exclusiveMinimum"], True) if "exclusiveMinimum" in p else (p.get("minimum"), False)
    hi, hi_open = (p["exclusiveMaximum"], True) if "exclusiveMaximum" in p else (p.get("maximum"), False)
    if lo is not None and hi is not None:
        return f"{'(' if lo_open else '['}{_num(lo)}, {_num(hi)}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {_num(lo)}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {_num(hi)}"
    return ""


def _allowed(p: dict, defs: dict) -> str:
    if "enum" in p:
        return "one of " + ", ".join(f"`{v}`" for v in p["enum"])
    if p.get("type") == "array":
        item = _resolve(p.get("items", {}), defs)
        inner = _allowed(item, defs) if item.get("type") != "object" else ""
        return f"each {inner}" if inner else ""
    if p.get("type") == "object" and isinstance(p.get("additionalProperties"), dict):
        inner = _allowed(p["additionalProperties"], defs)
        return f"each {inner}" if inner else ""
    return _limits(p)


def toml_value(v: Any) -> str:
    """A default as it is written in TOML."""
    if v is None:
        return "unset"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    return str(v)  # pragma: no cover - TOML has no other types


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def rows(model: type[BaseModel]) -> list[tuple[str, str, str, str, str, str]]:
    """(key, type, default, unit, allowed, meaning) of every key of a section, from its JSON schema;
    a list of tables (``metaballs``) is followed by the keys of one entry (``metaballs[i].radius``)."""
    schema = model.model_json_schema()
    return _rows(schema, schema.get("$defs", {}), "")


def _rows(schema: dict, defs: dict, prefix: str) -> list[tuple[str, str, str, str, str, str]]:
    required = set(schema.get("required", []))
    out = []
    for name, prop in schema["properties"].items():
        members = _members(prop, defs)
        if prop.get("drawn"):
            one = prop["anyOf"][0]
            kind, allowed = "drawn " + _type(one, defs), _allowed(one, defs)
        else:
            kind = " or ".join(_type(m, defs) for m in members)
            allowed = "; ".join(a for a in (_allowed(m, defs) for m in members) if a)
        default = "required" if name in required else f"`{toml_value(prop.get('default'))}`"
        out.append((prefix + name, kind, default.replace("`unset`", "unset"), prop.get("unit", ""), allowed,
                    _cell(prop.get("description", ""))))
        for m in members:
            item = _resolve(m.get("items", {}), defs) if m.get("type") == "array" else {}
            if "properties" in item:
                out += _rows(item, defs, f"{prefix}{name}[i].")
    return out


def table(model: type[BaseModel], first: str = "key") -> str:
    lines = [f"| {first} | type | default | unit | allowed | meaning |", "|---|---|---|---|---|---|"]
    lines += [f"| `{k}` | {t} | {d} | {u} | {a} | {m} |" for k, t, d, u, a, m in rows(model)]
    return "\n".join(lines)


def _sections(file_model: type[BaseModel]) -> list[tuple[str, type[BaseModel], bool]]:
    """(name, section model, required) of a file of sections."""
    out = []
    for name, f in file_model.model_fields.items():
        section = next(a for a in _flatten(f.annotation) if isinstance(a, type) and issubclass(a, BaseModel))
        out.append((name, section, f.is_required()))
    return out


def _flatten(tp: Any) -> list:
    from typing import get_args

    args = get_args(tp)
    return [tp] if not args else [x for a in args for x in _flatten(a)]


def section_tables(file_model: type[BaseModel], mark_required: bool = True) -> str:
    parts = []
    for name, section, req in _sections(file_model):
        parts.append(f"### [{name}]{' (required)' if req and mark_required else ''}\n\n{table(section)}\n")
    return "\n".join(parts)


def scene_tables() -> str:
    """docs/scene-format.md: every key of every scene section."""
    from cloudfit.scene import SceneFile

    return section_tables(SceneFile)


def options_table() -> str:
    """docs/fitting.md: every fit option."""
    from cloudfit.fit.options import FitOptions

    return table(FitOptions, first="option") + "\n"


def dataset_tables() -> str:
    """docs/dataset.md: every key of the dataset config."""
    from cloudfit.dataset.config import DatasetFile

    return section_tables(DatasetFile, mark_required=False)


GENERATED: dict[str, tuple[str, Callable[[], str]]] = {
    "scene-format.md": ("scene", scene_tables),
    "fitting.md": ("fit-options", options_table),
    "dataset.md": ("dataset", dataset_tables),
}


def fill(text: str, name: str, body: str) -> str:
    """``text`` with the block between ``<!-- BEGIN generated: name -->`` and the next END marker
    replaced by ``body``."""
    begin = f"<!-- BEGIN generated: {name} -->"
    pattern = re.compile(re.escape(begin) + r"\n.*?" + re.escape(END), re.S)
    if len(pattern.findall(text)) != 1:
        raise ValueError(f"expected one '{begin}' ... '{END}' block")
    return pattern.sub(lambda _: f"{begin}\n{body.strip()}\n{END}", text)


def generated(docs: Path = DOCS) -> dict[Path, tuple[str, str]]:
    """Every generated page: path -> (its text now, its text with fresh tables)."""
    out = {}
    for page, (name, make) in GENERATED.items():
        path = docs / page
        text = path.read_text(encoding="utf-8")
        out[path] = (text, fill(text, name, make()))
    return out


def json_schema(which: str) -> dict:
    if which == "scene":
        from cloudfit.scene import SceneFile

        return SceneFile.model_json_schema()
    if which == "fit":
        from cloudfit.fit.options import FitOptions

        return FitOptions.model_json_schema()
    from cloudfit.dataset.config import DatasetFile

    return DatasetFile.model_json_schema()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m cloudfit.config_docs", description=__doc__.split("\n\n")[0])
    p.add_argument("--check", action="store_true", help="only check: exit 1 if a generated table is stale")
    p.add_argument("--json-schema", choices=["scene", "fit", "dataset"], help="print that JSON schema instead")
    args = p.parse_args(argv)
    if args.json_schema:
        print(json.dumps(json_schema(args.json_schema), indent=1))
        return 0
    stale = [path for path, (old, new) in generated().items() if old != new]
    if args.check:
        for path in stale:
            print(f"stale: {path} (run python -m cloudfit.config_docs)", file=sys.stderr)
        return 1 if stale else 0
    for path, (old, new) in generated().items():
        if old != new:
            path.write_text(new, encoding="utf-8")
            print(f"updated {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
