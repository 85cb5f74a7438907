"""Distributions of a campaign spec: a fixed value, a uniform range or a choice.

In TOML a parameter is a plain value (``0.4``, ``"px4_sih"``), ``{ uniform = [lo, hi] }``
or ``{ choice = [a, b, ...], weights = [...] }`` (weights optional, normalised). Ranges
are validated per key; a uniform range cannot hold strings and a choice cannot mix types.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

KINDS = ("fixed", "uniform", "choice")


class SpecError(ValueError):
    """An invalid spec entry; ``key`` is its dotted path in the TOML file."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key}: {reason}")
        self.key = key
        self.reason = reason


@dataclass(frozen=True)
class Dist:
    """One parameter's distribution."""

    kind: str
    values: tuple[Any, ...]
    weights: tuple[float, ...] | None = None

    def draw(self, rng: np.random.Generator) -> Any:
        """One value; a fixed value consumes no random number."""
        if self.kind == "fixed":
            return self.values[0]
        if self.kind == "uniform":
            return float(rng.uniform(self.values[0], self.values[1]))
        i = int(rng.choice(len(self.values), p=None if self.weights is None
                           else np.asarray(self.weights)))
        return self.values[i]

    @property
    def low(self) -> float:
        return float(min(self.values))

    @property
    def high(self) -> float:
        return float(max(self.values))

    def as_json(self) -> Any:
        if self.kind == "fixed":
            return self.values[0]
        out: dict[str, Any] = {self.kind: list(self.values)}
        if self.weights is not None:
            out["weights"] = list(self.weights)
        return out


def fixed(value: Any) -> Dist:
    return Dist("fixed", (value,))


def uniform(lo: float, hi: float) -> Dist:
    return Dist("uniform", (float(lo), float(hi)))


def choice(*values: Any, weights: tuple[float, ...] | None = None) -> Dist:
    return Dist("choice", tuple(values), weights)


def _scalar(key: str, value: Any, kind: type) -> Any:
    if kind is str:
        if not isinstance(value, str):
            raise SpecError(key, f"expected a string, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SpecError(key, f"expected a number, got {value!r}")
    if not math.isfinite(value):
        raise SpecError(key, f"must be finite, got {value!r}")
    if kind is int:
        if float(value) != int(value):
            raise SpecError(key, f"expected an integer, got {value!r}")
        return int(value)
    return float(value)


def parse(key: str, raw: Any, kind: type, *, lo: float | None = None,
          hi: float | None = None, options: tuple[str, ...] | None = None) -> Dist:
    """Parse one spec entry; values outside [lo, hi] or ``options`` raise SpecError."""
    if isinstance(raw, dict):
        unknown = set(raw) - {"uniform", "choice", "weights"}
        if unknown or ("uniform" in raw) == ("choice" in raw):
            raise SpecError(key, "expected a value, { uniform = [lo, hi] } or "
                                 "{ choice = [...], weights = [...] }")
        if "uniform" in raw:
            if kind is str:
                raise SpecError(key, "a uniform range needs numbers; use choice")
            if "weights" in raw:
                raise SpecError(key, "weights belong to a choice")
            r = raw["uniform"]
            if not isinstance(r, list) or len(r) != 2:
                raise SpecError(key, f"uniform needs [lo, hi], got {r!r}")
            a, b = (_scalar(key, v, float) for v in r)
            if not a <= b:
                raise SpecError(key, f"uniform needs lo <= hi, got {r!r}")
            dist = uniform(a, b)
        else:
            vals = raw["choice"]
            if not isinstance(vals, list) or not vals:
                raise SpecError(key, f"choice needs a non-empty list, got {vals!r}")
            vals = [_scalar(key, v, kind) for v in vals]
            weights = raw.get("weights")
            if weights is not None:
                if not isinstance(weights, list) or len(weights) != len(vals):
                    raise SpecError(key, "weights must be a list as long as the choice")
                w = [_scalar(key, v, float) for v in weights]
                if any(v < 0 for v in w) or sum(w) <= 0:
                    raise SpecError(key, "weights must be >= 0 with a positive sum")
                weights = tuple(v / sum(w) for v in w)
            dist = choice(*vals, weights=weights)
    else:
        dist = fixed(_scalar(key, raw, kind))
    check(key, dist, lo=lo, hi=hi, options=options)
    return dist


def check(key: str, dist: Dist, *, lo: float | None = None, hi: float | None = None,
          options: tuple[str, ...] | None = None) -> None:
    """SpecError when a value the distribution can take lies outside the bounds."""
    if options is not None:
        bad = [v for v in dist.values if v not in options]
        if bad:
            raise SpecError(key, f"unknown value(s) {bad}; known: {', '.join(options)}")
        return
    if isinstance(dist.values[0], str):
        return
    if lo is not None and dist.low < lo:
        raise SpecError(key, f"must be >= {lo:g}, got {dist.low:g}")
    if hi is not None and dist.high > hi:
        raise SpecError(key, f"must be <= {hi:g}, got {dist.high:g}")
