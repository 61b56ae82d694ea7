"""Fields that say what they accept, and the one validator that reads them.

Each field of a scenario table (``[rules]``, ``[sensors]``, ...) and of an inventory (its top level, its
``[[host]]`` tables) is a dataclass field: its type is the annotation, its limits and allowed values are declared
where it is defined with ``spec``::

    Lr: float = spec(1.5, gt=0)                                       # [m] rest length of the spring
    saturation: str = spec("prioritized", choices=("prioritized", "uniform"))

``build(cls, table, where, error)`` turns a TOML table into ``cls``: an unknown field names the allowed ones, a
missing required field is named, a wrong type says what was expected, a limit or a choice says what is allowed.
Both TOML formats (mavswarm.scenario, mavswarm.deploy.inventory) go through it; what relates several fields
(e.g. physics rate = sensor rate x substeps) stays with the format.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable
from dataclasses import MISSING
from typing import Any

SPEC = "mavswarm.spec"


@dataclasses.dataclass(frozen=True)
class Spec:
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    choices: tuple[Any, ...] | None = None
    # a check of its own: takes the value, returns it (normalised) or raises ValueError with what is allowed
    check: Callable[[Any], Any] | None = None

    def limits(self) -> str | None:
        """What the limits allow, as the error says it: "> 0", "in [0, 1)", "in 1..100"."""
        lo = (self.gt, "(") if self.gt is not None else (self.ge, "[") if self.ge is not None else None
        hi = (self.lt, ")") if self.lt is not None else (self.le, "]") if self.le is not None else None
        if lo and hi:
            if lo[1] == "[" and hi[1] == "]" and all(float(v).is_integer() for v in (lo[0], hi[0])):
                return f"in {lo[0]:g}..{hi[0]:g}"
            return f"in {lo[1]}{lo[0]:g}, {hi[0]:g}{hi[1]}"
        if lo:
            return f"{'>' if lo[1] == '(' else '>='} {lo[0]:g}"
        if hi:
            return f"{'<' if hi[1] == ')' else '<='} {hi[0]:g}"
        return None

    def allows(self, v: float) -> bool:
        return ((self.gt is None or v > self.gt) and (self.ge is None or v >= self.ge)
                and (self.lt is None or v < self.lt) and (self.le is None or v <= self.le))


def spec(default: Any = MISSING, *, default_factory: Any = MISSING, gt: float | None = None, ge: float | None = None,
         lt: float | None = None, le: float | None = None, choices: tuple[Any, ...] | None = None,
         check: Callable[[Any], Any] | None = None) -> Any:
    """A dataclass field with its limits (``gt``/``ge``/``lt``/``le``, on each number of a list), its allowed values
    (``choices``) or a ``check`` of its own; no default: the field is required."""
    meta = {SPEC: Spec(gt, ge, lt, le, tuple(choices) if choices is not None else None, check)}
    return dataclasses.field(default=default, default_factory=default_factory, metadata=meta)


def type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {type_name(args[0])}"
        return f"a list of {len(args)} numbers"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(type_name(a) for a in typing.get_args(tp) if a is not type(None))
    if dataclasses.is_dataclass(tp):
        return "a table"
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false"}.get(tp, str(tp))


def coerce(value: Any, tp: Any, where: str, error: type[Exception] = ValueError) -> Any:
    """``value`` as type ``tp`` (float, int, str, bool, tuples of them, a dataclass from a table, X | None), or
    ``error`` naming ``where`` and what was expected."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        (inner,) = [a for a in typing.get_args(tp) if a is not type(None)]
        return None if value is None else coerce(value, inner, where, error)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise error(f"{where}: expected {type_name(tp)}, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], f"{where}[{k}]", error) for k, v in enumerate(value))
        if len(value) != len(args):
            raise error(f"{where}: expected {type_name(tp)}, got {len(value)} values")
        return tuple(coerce(v, a, f"{where}[{k}]", error) for k, (v, a) in enumerate(zip(value, args)))
    if dataclasses.is_dataclass(tp):
        return build(tp, value, where, error)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise error(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise error(f"{where}: expected an integer, got {value!r}")
        return value
    expected = {str: "a string", bool: "true or false"}
    if tp in expected:
        if not isinstance(value, tp):
            raise error(f"{where}: expected {expected[tp]}, got {value!r}")
        return value
    raise error(f"{where}: unsupported field type {tp}")  # pragma: no cover


def _numbers(v: Any):
    if isinstance(v, tuple):
        for item in v:
            yield from _numbers(item)
    elif isinstance(v, (int, float)) and not isinstance(v, bool):
        yield v


def check(value: Any, s: Spec, where: str, error: type[Exception] = ValueError) -> Any:
    """``value`` held to its field's ``Spec``: limits on each of its numbers, allowed values, its own check."""
    shown = list(value) if isinstance(value, tuple) else value
    limits = s.limits()
    if limits and not all(s.allows(x) for x in _numbers(value)):
        raise error(f"{where}: must be {limits}, got {shown!r}")
    if s.choices is not None and value not in s.choices:
        raise error(f"{where}: must be one of {', '.join(map(str, s.choices))}, got {shown!r}")
    if s.check is not None:
        try:
            value = s.check(value)
        except ValueError as exc:
            raise error(f"{where}: {exc}") from None
    return value


def fields_of(cls: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.init]


def build(cls: type, table: Any, where: str, error: type[Exception] = ValueError,
          name: Callable[[str], str] | None = None) -> Any:
    """The dataclass ``cls`` from a TOML ``table``, every field validated by its annotation and ``spec``; errors
    are ``error``, naming the field as ``name(field)`` (default ``where.field``)."""
    name = name or (lambda key: f"{where}.{key}")
    if not isinstance(table, dict):
        raise error(f"{where}: expected a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    known = fields_of(cls)
    names = [f.name for f in known]
    for key in table:
        if key not in names:
            raise error(f"{where}: unknown field {key!r}; allowed: {', '.join(names)}")
    kwargs = {}
    for f in known:
        if f.name not in table:
            if f.default is MISSING and f.default_factory is MISSING:
                raise error(f"{where}: missing field {f.name!r}")
            continue
        v = coerce(table[f.name], hints[f.name], name(f.name), error)
        s = f.metadata.get(SPEC)
        kwargs[f.name] = v if s is None or v is None else check(v, s, name(f.name), error)
    return cls(**kwargs)


def check_version(data: dict, where: str, allowed: int, error: type[Exception]) -> None:
    """The one check both TOML formats make before any other: a ``version`` they know."""
    if "version" not in data:
        raise error(f"{where}: missing field 'version' (allowed: {allowed})")
    if data["version"] != allowed or isinstance(data["version"], bool):
        raise error(f"{where}: version {data['version']!r} is not supported (allowed: {allowed})")
