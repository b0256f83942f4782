"""One configuration schema (pydantic v2) for scene files, fit options and dataset configs.

Every section is a ``Schema`` (a pydantic model that rejects unknown keys); its fields carry their
type, default, limits (``Field(ge=..., gt=..., le=..., lt=...)``, ``Literal`` choices), doc
(``description``) and unit (``json_schema_extra={"unit": ...}``). The same models validate the TOML
tables, export a JSON schema (``model_json_schema()``) and generate the docs' key tables
(``cloudfit.config_docs``). A failed validation never shows pydantic's multi-line report: the first
error becomes one ``CloudfitInputError`` line naming the file, the dotted key (``render.step_voxels``,
``camera[1].fov_deg``, ``density.metaballs[3].radius``), what was expected, what was found and a fix
where there is one (``input_error``).

Also here: the one ``--set section.key=value`` parser of render, fit and generate (``parse_set``,
``apply_set``)."""

from __future__ import annotations

import difflib
import types
from typing import Annotated, Any, ClassVar, Literal, Self, Union, get_args, get_origin

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, Tag, ValidationError
from pydantic.fields import FieldInfo
from pydantic_core import PydanticCustomError

from cloudfit.errors import CloudfitInputError

__all__ = ["Schema", "key", "fail", "input_error", "describe", "Vec3", "Point", "RGB", "FilePath", "parse_set", "apply_set"]


def key(default: Any = ..., doc: str = "", *, unit: str = "", **constraints: Any) -> Any:
    """A schema field: ``default`` (``...`` = required), its doc, unit and pydantic constraints
    (``ge``, ``gt``, ``le``, ``lt``, ``min_length``, ...)."""
    if unit:  # (an explicit json_schema_extra=None would drop the one of an annotated type such as Point)
        constraints["json_schema_extra"] = {"unit": unit}
    return Field(default, description=doc, **constraints)


def fail(message: str, *, expected: str | None = None, got: Any = ..., fix: str | None = None,
         key: str | None = None) -> PydanticCustomError:
    """The error a validator raises for ``input_error`` to turn into one line (``key``: a sub-key
    below the location of the failing value, e.g. ``"look_at"`` from a camera's model validator)."""
    ctx: dict[str, Any] = {"message": message, "expected": expected, "fix": fix, "key": key}
    if got is not ...:
        ctx["got"] = got
    return PydanticCustomError("cloudfit", "{message}", ctx)


def _as_list(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _as_rgb(value: Any) -> Any:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return [float(value)] * 3  # a grey
    return _as_list(value)


def _vector(kind: str) -> Any:
    return Field(min_length=3, max_length=3, json_schema_extra={"kind": kind})


# the value types shared by the sections (lists of 3 finite numbers; tuples are accepted from Python)
Vec3 = Annotated[list[float], BeforeValidator(_as_list), _vector("vec3")]
Point = Annotated[list[Annotated[float, Field(ge=-1e6, le=1e6)]], BeforeValidator(_as_list), _vector("vec3")]
RGB = Annotated[list[Annotated[float, Field(ge=0.0, le=1e30)]], BeforeValidator(_as_rgb), _vector("rgb")]
FilePath = Annotated[str, Field(json_schema_extra={"kind": "path"})]


class Schema(BaseModel):
    """A configuration section: unknown keys rejected, strict types (an integer is accepted for a
    float, nothing else is converted), finite numbers, defaults validated, assignments validated.
    Every validation error is a ``CloudfitInputError`` (one line)."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, validate_default=True,
                              validate_assignment=True, protected_namespaces=(), defer_build=True)

    section: ClassVar[str] = ""  # the key prefix of its errors when validated on its own ("render", "fit")
    of_sections: ClassVar[bool] = False  # a file of [sections]: unknown / missing keys are sections
    unknown_message: ClassVar[str] = ""  # instead of "unknown key in [section]"

    def __init__(self, /, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as exc:
            raise input_error(exc, type(self)) from None

    # as pydantic's RootModel does: nested sections are validated by pydantic-core without calling
    # this __init__ (their errors keep their full location); it only converts a direct call's errors
    __init__.__pydantic_base_init__ = True  # type: ignore[attr-defined]

    def __setattr__(self, name: str, value: Any) -> None:
        try:
            super().__setattr__(name, value)
        except ValidationError as exc:
            raise input_error(exc, type(self)) from None

    @classmethod
    def load(cls, data: Any, file: str | None = None, prefix: str | None = None,
             error: type[CloudfitInputError] = CloudfitInputError) -> Self:
        """Validate a TOML table (errors: ``error``s naming ``file`` and keys below ``prefix``, by
        default the class's ``section``)."""
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise input_error(exc, cls, file=file, prefix=prefix, error=error) from None

    def replace(self, **changes: Any) -> Self:
        """A validated copy with some keys changed."""
        return type(self).load({**self.model_dump(), **changes})


# --------------------------------------------------------------------------------------------------
# pydantic's ValidationError -> one CloudfitInputError line
# --------------------------------------------------------------------------------------------------


def _strip(tp: Any) -> Any:
    """``Annotated[X, ...]`` -> X, ``X | None`` -> X."""
    while True:
        origin = get_origin(tp)
        if origin is Annotated:
            tp = get_args(tp)[0]
            continue
        if origin in (Union, types.UnionType):
            args = [a for a in get_args(tp) if a is not type(None)]
            if len(args) == 1:
                tp = args[0]
                continue
        return tp


def _tagged(tp: Any, tag: str) -> Any:
    """The member of a tagged union with ``Tag(tag)`` (None: not a tagged union)."""
    if get_origin(tp) not in (Union, types.UnionType):
        return None
    for member in get_args(tp):
        if get_origin(member) is Annotated and any(isinstance(m, Tag) and m.tag == tag for m in get_args(member)[1:]):
            return member
    return None


def _locate(model: type[BaseModel], loc: tuple) -> tuple[list[str], type[BaseModel], FieldInfo | None, Any]:
    """Walk an error location through the schema: (key parts, the model owning the last key, that
    key's FieldInfo, the type at the location)."""
    parts: list[str] = []
    tp: Any = model
    owner, info = model, None
    for p in loc:
        t = _strip(tp)
        if isinstance(p, int):
            if parts:
                parts[-1] += f"[{p}]"
            else:
                parts.append(f"[{p}]")
            tp = get_args(t)[0] if get_origin(t) is list and get_args(t) else Any
        elif isinstance(t, type) and issubclass(t, BaseModel):
            owner, info = t, t.model_fields.get(p)
            parts.append(p)
            tp = info.annotation if info is not None else Any
        elif (member := _tagged(t, p)) is not None:
            tp = member  # a union's tag (camera: 'table' or 'array') is no key
        else:
            parts.append(p)  # a table's key (fit.loss.l2)
            tp = get_args(t)[1] if get_origin(t) is dict and len(get_args(t)) == 2 else Any
    return parts, owner, info, _strip(tp)


def _join(prefix: str, parts: list[str]) -> str:
    out = prefix
    for p in parts:
        out = out + p if p.startswith("[") else (f"{out}.{p}" if out else p)
    return out


def _number(info: FieldInfo | None, what: str) -> str:
    extra = info.json_schema_extra if info is not None and isinstance(info.json_schema_extra, dict) else {}
    unit = extra.get("unit")
    return f"{what} in {unit}" if unit else what


def _choices(tp: Any) -> tuple:
    return get_args(tp) if get_origin(tp) is Literal else ()


def _did_you_mean(word: Any, options: list[str]) -> str:
    close = difflib.get_close_matches(str(word), options, n=1)
    return f"did you mean {close[0]!r}? " if close else ""


def input_error(exc: ValidationError, model: type[BaseModel], file: str | None = None, prefix: str | None = None,
                error: type[CloudfitInputError] = CloudfitInputError) -> CloudfitInputError:
    """The first error of a pydantic ``ValidationError`` as one ``CloudfitInputError`` line."""
    err = exc.errors(include_url=False)[0]
    kind, loc, ctx, got = err["type"], tuple(err["loc"]), err.get("ctx") or {}, err.get("input")
    parts, owner, info, tp = _locate(model, loc)
    base = getattr(model, "section", "") if prefix is None else prefix
    where = _join(base, parts)
    parent = _join(base, parts[:-1])
    sections = getattr(owner, "of_sections", False) and len(parts) == 1 and not base
    known = sorted(owner.model_fields)

    def line(message: str, expected: str | None = None, fix: str | None = None, value: Any = got) -> CloudfitInputError:
        return error(message, file=file, key=where or None, expected=expected, got=value, fix=fix)

    if kind == "cloudfit":
        sub = ctx.get("key")
        if sub:
            where = _join(where, [sub])
        return line(ctx["message"], ctx.get("expected"), ctx.get("fix"), ctx.get("got", got))
    if kind == "extra_forbidden":
        name = parts[-1] if parts else ""
        hint = _did_you_mean(name, known)
        if sections:
            return error("unknown section", file=file, key=where, fix=hint + "known sections: " + ", ".join(
                owner.model_fields))
        message = getattr(owner, "unknown_message", "") or (f"unknown key in [{parent}]" if parent else "unknown key")
        noun = "options" if getattr(owner, "unknown_message", "") else "keys"
        return error(message, file=file, key=where, fix=f"{hint}known {noun}: " + ", ".join(known))
    if kind == "missing":
        name = parts[-1] if parts else ""
        if sections:
            return error("missing section", file=file, key=where, fix=f"add a [{name}] table")
        doc = info.description if info is not None and info.description else "a value"
        fix = f"add '{name} = ...' to [{parent}]" if parent else None
        return line(f"missing required key in [{parent}]" if parent else "missing required key", doc, fix, None)
    if kind in ("model_type", "model_attributes_type", "dict_type", "dataclass_type"):
        table = tp if isinstance(tp, type) and issubclass(tp, BaseModel) else None
        if table is not None and (bool(getattr(table, "section", "")) or bool(getattr(table, "of_sections", False))):
            expected = "a [section] table"
        else:
            expected = "a table" + (" with keys " + ", ".join(sorted(table.model_fields)) if table is not None else "")
        return line("must be a table", expected, value=type(got).__name__ if isinstance(got, (dict, list)) else got)
    hint = _did_you_mean(got, [str(c) for c in _choices(tp)]).strip() if kind == "literal_error" else ""
    return line("invalid value", _expected(err, info, tp), hint or None)


def _expected(err: Any, info: FieldInfo | None, tp: Any) -> str:
    """What a value error expected, in words (``tp``: the type at the error's location)."""
    kind, ctx = err["type"], err.get("ctx") or {}
    extra = info.json_schema_extra if info is not None and isinstance(info.json_schema_extra, dict) else {}
    if kind == "literal_error":
        options = _choices(tp)
        return "one of " + (", ".join(repr(c) for c in options) if options else str(ctx.get("expected")))
    simple = {
        "float_type": _number(info, "a number"), "float_parsing": _number(info, "a number"),
        "finite_number": "a finite number", "int_type": "an integer", "int_parsing": "an integer",
        "int_from_float": "an integer", "bool_type": "true or false", "bool_parsing": "true or false",
        "string_type": "a string", "greater_than": f"> {ctx.get('gt')}", "greater_than_equal": f">= {ctx.get('ge')}",
        "less_than": f"< {ctx.get('lt')}", "less_than_equal": f"<= {ctx.get('le')}", "list_type": "a list",
    }
    if kind in ("list_type", "too_short", "too_long") and extra.get("kind") in ("vec3", "rgb"):
        return "a list of 3 numbers" + (" (or one number, a grey)" if extra["kind"] == "rgb" else "")
    if kind in simple:
        return simple[kind]
    if kind in ("too_short", "too_long"):
        limits = {type(m).__name__: m for m in (info.metadata if info is not None else [])}
        lo = getattr(limits.get("MinLen"), "min_length", ctx.get("min_length"))
        hi = getattr(limits.get("MaxLen"), "max_length", ctx.get("max_length"))
        return f"a list of {lo} items" if lo == hi else f"at least {lo} items" if kind == "too_short" else f"at most {hi} items"
    return " ".join(str(err.get("msg", kind)).split()).lower()


def describe(exc: ValidationError, tp: Any = Any) -> str:
    """What the first error of a ``ValidationError`` expected (e.g. of a ``TypeAdapter`` of one value
    of type ``tp``)."""
    return _expected(exc.errors(include_url=False)[0], None, _strip(tp))


# --------------------------------------------------------------------------------------------------
# --set section.key=value
# --------------------------------------------------------------------------------------------------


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
