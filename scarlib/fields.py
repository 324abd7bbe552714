"""Typed config fields with a domain (a range or a closed choice), and the checks that enforce them at load.

Every config schema (the dataclasses of :mod:`scarlib.config.schema`, and a user's own task schema) declares its
fields with :func:`ranged`, :func:`positive`, :func:`one_of` or :func:`identifier`; the YAML files set the
values. :func:`check_domains` names the first key outside its domain before any work starts.

Example::

    @dataclass
    class SpreadConfig(TaskConfig):
        pull: float = positive()     # > 0
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf

INF = math.inf
#: torch, numpy and Python all accept seeds in this range.
MAX_SEED = 2**63 - 1


@dataclass(frozen=True)
class Domain:
    """The allowed values of one field: a closed choice, or a numeric range (``None`` passes where typed
    optional; a list is checked element by element)."""

    low: float = -INF
    high: float = INF
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] | None = None
    identifier: bool = False  # a name that becomes part of a path: letters, digits and _, a letter first

    def describe(self) -> str:
        if self.identifier:
            return "allowed values: an identifier (letters, digits and _, starting with a letter)"
        if self.choices is not None:
            return f"allowed values: {list(self.choices)}"
        lo = "(" if self.low_open or math.isinf(self.low) else "["
        hi = ")" if self.high_open or math.isinf(self.high) else "]"
        return f"allowed range: {lo}{_num(self.low)}, {_num(self.high)}{hi}"

    def admits(self, value: Any) -> bool:
        if self.identifier:
            return isinstance(value, str) and re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", value) is not None
        if self.choices is not None:
            return value in self.choices
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if isinstance(value, float) and not math.isfinite(value):
            return False
        above = value > self.low if self.low_open else value >= self.low
        below = value < self.high if self.high_open else value <= self.high
        return above and below


def _num(x: float) -> str:
    if math.isinf(x):
        return "-inf" if x < 0 else "inf"
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else repr(x)


def ranged(
    default: Any = MISSING,
    low: float = -INF,
    high: float = INF,
    *,
    low_open: bool = False,
    high_open: bool = False,
    factory: Any = None,
) -> Any:
    """A dataclass field with a numeric domain, e.g. ``gamma: float = ranged(0.9, 0, 1)``."""
    meta = {"domain": Domain(low, high, low_open, high_open)}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def identifier(default: Any = MISSING) -> Any:
    """A name that becomes part of a path (a run directory's name), e.g. ``name: str = identifier("dqn")``."""
    return field(default=default, metadata={"domain": Domain(identifier=True)})


def positive(default: Any = MISSING) -> Any:
    """A field that must be > 0 (and finite)."""
    return ranged(default, 0, INF, low_open=True)


def one_of(default: Any, *choices: str, factory: Any = None) -> Any:
    """A dataclass field with a closed set of values, e.g. ``optimizer: str = one_of("adam", "adam", "sgd")``."""
    meta = {"domain": Domain(choices=tuple(choices))}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def _violations(node: DictConfig, prefix: str) -> Iterator[str]:
    schema = OmegaConf.get_type(node)
    fields = {f.name: f for f in dataclasses.fields(schema)} if dataclasses.is_dataclass(schema) else {}
    for key in node:
        name = f"{prefix}{key!s}"
        if OmegaConf.is_missing(node, key):  # no value yet: check_required names it
            continue
        value = node[key]
        if isinstance(value, DictConfig):
            yield from _violations(value, f"{name}.")
            continue
        spec = fields.get(str(key))
        domain = spec.metadata.get("domain") if spec is not None else None
        if domain is None or value is None:
            continue
        values = list(value) if isinstance(value, ListConfig) else [value]
        for v in values:
            if not domain.admits(v):
                shown = list(value) if isinstance(value, ListConfig) else value
                yield f"{name}={shown!r} is not valid; {domain.describe()}"
                break


def check_required(cfg: DictConfig, hint: str) -> None:
    """Raise ``ValueError`` naming every key of ``cfg`` left without a value (``???``), then ``hint``."""
    missing = sorted(OmegaConf.missing_keys(cfg))
    if missing:
        raise ValueError(f"{', '.join(missing)}: no value set; {hint}")


def check_domains(cfg: DictConfig) -> None:
    """Raise ``ValueError`` naming the first key whose value lies outside its schema's domain.

    Example::

        check_domains(compose_config(["algorithm.gamma=1.5"]))
        # ValueError: algorithm.gamma=1.5 is not valid; allowed range: [0, 1]
    """
    for message in _violations(cfg, ""):
        raise ValueError(message)
