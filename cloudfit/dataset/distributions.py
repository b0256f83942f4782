"""Distributions of the drawn scene parameters of a dataset config (``Dist``) and their TOML forms."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from cloudfit.config import _check_value, spec
from cloudfit.errors import CloudfitInputError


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


def _parse_dist(value: Any, meta: dict, where: str, file: str | None) -> Dist:
    """A scalar (fixed), ``[lo, hi]`` (uniform), a list of strings (uniform choice) or an inline
    table ``{uniform = [lo, hi]}``, ``{log_uniform = [lo, hi]}``, ``{choice = [...], weights = [...]}``."""
    kind = meta["kind"]  # dist_float, dist_int, dist_str
    base = kind[5:]
    form = "a number, [lo, hi], {uniform = [lo, hi]}, {log_uniform = [lo, hi]} or {choice = [...], weights = [...]}"
    if base == "str":
        form = "a string, a list of strings, or {choice = [...], weights = [...]}"

    def fail(msg: str, expected: str, got: Any = value, fix: str | None = None):
        raise CloudfitInputError(msg, file=file, key=where, expected=expected, got=got, fix=fix)

    def check(v: Any) -> Any:
        m = dict(meta, kind=base)
        if base == "float" and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        return _check_value(v, m, where, file)

    if isinstance(value, dict):
        keys = set(value)
        forms = keys & {"uniform", "log_uniform", "choice"}
        extra = keys - {"uniform", "log_uniform", "choice", "weights"}
        if extra:
            fail("unknown key in a distribution", "uniform, log_uniform or choice (+ weights)", sorted(extra)[0])
        if len(forms) != 1:
            fail("a distribution needs exactly one of uniform, log_uniform, choice", form)
        name = forms.pop()
        if "weights" in value and name != "choice":
            fail("weights belong to a choice", "{choice = [...], weights = [...]}")
        args = value[name]
        if name == "choice":
            if not isinstance(args, list) or not args:
                fail("empty or invalid choice", "a non-empty list of values", args)
            vals = tuple(check(v) for v in args)
            weights = value.get("weights")
            if weights is not None:
                if not (isinstance(weights, list) and len(weights) == len(vals) and all(_is_num(w) for w in weights)):
                    fail("bad weights", f"a list of {len(vals)} numbers", weights)
                if any(w < 0 or not math.isfinite(w) for w in weights) or sum(weights) <= 0:
                    fail("impossible weights", "finite weights >= 0 with a positive sum", weights)
                weights = tuple(float(w) for w in weights)
            return Dist("choice", vals, weights)
        if base == "str":
            fail(f"{name} is for numbers", "a string or {choice = [...]}", value)
        return _parse_range(name, args, meta, where, file, check, fail)
    if isinstance(value, list):
        if value and all(isinstance(v, str) for v in value):
            if base != "str":
                fail("invalid value", form)
            return Dist("choice", tuple(check(v) for v in value))
        if base == "str":
            fail("invalid value", form)
        return _parse_range("uniform", value, meta, where, file, check, fail)
    return Dist("fixed", (check(value),))


def _parse_range(name, args, meta, where, file, check, fail) -> Dist:
    base = meta["kind"][5:]
    if not (isinstance(args, list) and len(args) == 2 and all(_is_num(v) for v in args)):
        fail("invalid range", f"[lo, hi] (two numbers) for {name}", args)
    if base == "int" and not all(isinstance(v, int) for v in args):
        fail("invalid range", "two integers [lo, hi]", args)
    lo, hi = (check(v) for v in args)
    if lo > hi:
        fail("impossible range", "lo <= hi", args, fix=f"write [{args[1]}, {args[0]}]")
    if name == "log_uniform" and lo <= 0:
        fail("impossible range", "0 < lo <= hi for log_uniform", args)
    return Dist(name, (lo, hi))


def dist(kind: str, default: Any, **kw):
    """``spec`` for a drawn parameter: kind is float, int or str."""
    return spec(f"dist_{kind}", default, **kw)
