"""Distributions of the drawn scene parameters of a dataset config (``Dist``), their TOML forms and
their schema type (``Annotated[Dist, Drawn(float, ge=0.0, le=1.0)]``)."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import ConfigDict, Field, TypeAdapter, ValidationError
from pydantic_core import CoreSchema, core_schema

from cloudfit.config import describe, fail


@dataclass(frozen=True)
class Dist:
    """A distribution of one scene parameter: ``fixed`` (value), ``uniform`` / ``log_uniform``
    (lo, hi; for integers uniform over lo..hi inclusive) or ``choice`` (values, weights)."""

    kind: str
    values: tuple
    weights: tuple | None = None

    def draw(self, rng: np.random.Generator, integer: bool = False):
        if self.kind == "fixed":
            return self.values[0]
        if self.kind == "uniform":
            lo, hi = self.values
            if integer:
                return int(rng.integers(lo, hi, endpoint=True))
            return float(rng.uniform(lo, hi))
        if self.kind == "log_uniform":
            lo, hi = self.values
            return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
        if self.kind == "choice":
            p = None if self.weights is None else np.asarray(self.weights, float) / float(sum(self.weights))
            return self.values[int(rng.choice(len(self.values), p=p))]
        raise AssertionError(self.kind)  # pragma: no cover

    def support(self) -> list:
        """Values that bound the support (endpoints, or every choice with non-zero weight)."""
        if self.kind == "choice" and self.weights is not None:
            return [v for v, w in zip(self.values, self.weights, strict=True) if w > 0]
        return list(self.values)

    def to_toml(self):
        if self.kind == "fixed":
            return self.values[0]
        if self.kind == "choice":
            out: dict[str, Any] = {"choice": list(self.values)}
            if self.weights is not None:
                out["weights"] = list(self.weights)
            return out
        return {self.kind: list(self.values)}


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _to_toml(value: Any) -> Any:
    return value.to_toml() if isinstance(value, Dist) else value


@dataclass(frozen=True)
class Drawn:
    """The schema of a drawn parameter, ``Annotated[Dist, Drawn(base, ...)]``: every value it can
    take is a ``base`` (float, int or str) within the limits, or one of ``choices`` (a tuple, or a
    function giving it, called when first needed: the lists of the forward model import torch)."""

    base: type
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple | Callable[[], tuple] | None = None

    def allowed(self) -> tuple | None:
        return self.choices() if callable(self.choices) else self.choices

    @functools.cached_property
    def _type(self) -> Any:
        choices = self.allowed()
        return Literal[choices] if choices else Annotated[self.base, Field(ge=self.ge, gt=self.gt, le=self.le, lt=self.lt)]

    @functools.cached_property
    def _scalar(self) -> TypeAdapter:
        return TypeAdapter(self._type, config=ConfigDict(strict=True, allow_inf_nan=False))

    def check(self, value: Any) -> Any:
        """One value a distribution can take (a float given as an integer becomes a float)."""
        try:
            return self._scalar.validate_python(value)
        except ValidationError as exc:
            raise fail("invalid value", expected=describe(exc, self._type), got=value) from None

    def parse(self, value: Any) -> "Dist":
        return _parse_dist(value, self)

    def __get_pydantic_core_schema__(self, source: Any, handler: Any) -> CoreSchema:
        return core_schema.no_info_plain_validator_function(
            self.parse, serialization=core_schema.plain_serializer_function_ser_schema(_to_toml))

    def __get_pydantic_json_schema__(self, schema: Any, handler: Any) -> dict[str, Any]:
        one = self._scalar.json_schema()
        pair = {"type": "array", "items": one, "minItems": 2, "maxItems": 2}
        forms: list[dict[str, Any]] = [one, {"type": "array", "items": one, "minItems": 1} if self.base is str else pair]
        forms.append({"type": "object", "additionalProperties": False, "properties": {
            **({} if self.base is str else {"uniform": pair, "log_uniform": pair}),
            "choice": {"type": "array", "items": one, "minItems": 1},
            "weights": {"type": "array", "items": {"type": "number", "minimum": 0}}}})
        return {"drawn": True, "anyOf": forms}


def _parse_dist(value: Any, drawn: Drawn) -> Dist:
    """A scalar (fixed), ``[lo, hi]`` (uniform), a list of strings (uniform choice) or an inline
    table ``{uniform = [lo, hi]}``, ``{log_uniform = [lo, hi]}``, ``{choice = [...], weights = [...]}``."""
    base = drawn.base
    form = "a number, [lo, hi], {uniform = [lo, hi]}, {log_uniform = [lo, hi]} or {choice = [...], weights = [...]}"
    if base is str:
        form = "a string, a list of strings, or {choice = [...], weights = [...]}"

    if isinstance(value, dict):
        keys = set(value)
        forms = keys & {"uniform", "log_uniform", "choice"}
        extra = keys - {"uniform", "log_uniform", "choice", "weights"}
        if extra:
            raise fail("unknown key in a distribution", expected="uniform, log_uniform or choice (+ weights)",
                       got=sorted(extra)[0])
        if len(forms) != 1:
            raise fail("a distribution needs exactly one of uniform, log_uniform, choice", expected=form, got=value)
        name = forms.pop()
        if "weights" in value and name != "choice":
            raise fail("weights belong to a choice", expected="{choice = [...], weights = [...]}", got=value)
        args = value[name]
        if name == "choice":
            if not isinstance(args, list) or not args:
                raise fail("empty or invalid choice", expected="a non-empty list of values", got=args)
            vals = tuple(drawn.check(v) for v in args)
            weights = value.get("weights")
            if weights is not None:
                if not (isinstance(weights, list) and len(weights) == len(vals) and all(_is_num(w) for w in weights)):
                    raise fail("bad weights", expected=f"a list of {len(vals)} numbers", got=weights)
                if any(w < 0 or not math.isfinite(w) for w in weights) or sum(weights) <= 0:
                    raise fail("impossible weights", expected="finite weights >= 0 with a positive sum", got=weights)
                weights = tuple(float(w) for w in weights)
            return Dist("choice", vals, weights)
        if base is str:
            raise fail(f"{name} is for numbers", expected="a string or {choice = [...]}", got=value)
        return _parse_range(name, args, drawn)
    if isinstance(value, list):
        if value and all(isinstance(v, str) for v in value):
            if base is not str:
                raise fail("invalid value", expected=form, got=value)
            return Dist("choice", tuple(drawn.check(v) for v in value))
        if base is str:
            raise fail("invalid value", expected=form, got=value)
        return _parse_range("uniform", value, drawn)
    return Dist("fixed", (drawn.check(value),))


def _parse_range(name: str, args: Any, drawn: Drawn) -> Dist:
    if not (isinstance(args, list) and len(args) == 2 and all(_is_num(v) for v in args)):
        raise fail("invalid range", expected=f"[lo, hi] (two numbers) for {name}", got=args)
    if drawn.base is int and not all(isinstance(v, int) for v in args):
        raise fail("invalid range", expected="two integers [lo, hi]", got=args)
    lo, hi = (drawn.check(v) for v in args)
    if lo > hi:
        raise fail("impossible range", expected="lo <= hi", got=args, fix=f"write [{args[1]}, {args[0]}]")
    if name == "log_uniform" and lo <= 0:
        raise fail("impossible range", expected="0 < lo <= hi for log_uniform", got=args)
    return Dist(name, (lo, hi))
