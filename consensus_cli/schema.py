"""A small declarative checker for the parsed files of the toolkit (JSON manifests, the JSON metadata of
safetensors files, TOML recipes), run on every read before any field is used.

A schema is a tree of specs (`Int`, `Float`, `Str`, `Bool`, `Const`, `List`, `Map`, `Obj`, `Nullable`,
`Tagged`, `Anything`). `validate(value, spec, source=..., fix=...)` walks the value and returns it
normalized (an integer given for a number becomes a float), or raises one ConsensusError that names the
file, the field path (``experts[1].sha256``), what is wrong, and the fix:

    manifest 'policy.json': experts[1].sha256 is missing: it is required; recompose with `consensus compose`

Every size that drives an allocation or a loop has a bound in its spec (``Int(lo=1, hi=64)``), and a
list its longest length, so a hostile file is refused before it costs memory or time.

Unknown keys of an object: ``unknown="refuse"`` (a typo would silently change what runs: recipes, network
configs, noise schedules, samplers), ``"warn"`` (an `UnknownFieldWarning` through `warnings`, for fields a
newer consensus of the same format version may add and an older one can ignore), or ``"allow"`` (free-form
records such as a training's provenance). Nothing unknown is ignored silently.

This module sits below every layer: it imports nothing of the toolkit but the error type.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from consensus_cli.errors import ConsensusError

__all__ = ["Anything", "Bool", "Const", "Float", "Int", "List", "Map", "Nullable", "Obj", "SchemaError", "Spec", "Str",
           "Tagged", "UnknownFieldWarning", "validate", "check_number", "spec_of_type", "build_dataclass", "SHA256", "MAX_PATH_LEN"]

MAX_PATH_LEN = 4096  # a file path a file may name
_SHORT = 40


class UnknownFieldWarning(UserWarning):
    """A file holds a field this consensus does not know; it is ignored."""


class SchemaError(Exception):
    """Internal: one failed check at ``path``; `validate` turns it into a ConsensusError."""

    def __init__(self, path: str, problem: str):
        super().__init__(path, problem)
        self.path, self.problem = path, problem


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= _SHORT else text[:_SHORT - 3] + "..."


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


class Spec:
    desc = "a value"

    def check(self, value: Any, path: str, warn: Callable[[str], None]) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def fail(self, value: Any, path: str) -> SchemaError:
        return SchemaError(path, f"must be {self.desc}, got {_short(value)}")


class Anything(Spec):
    """Any JSON/TOML value (free-form records)."""

    def check(self, value, path, warn):
        return value


@dataclass
class Bool(Spec):
    desc = "true or false"

    def check(self, value, path, warn):
        if not isinstance(value, bool):
            raise self.fail(value, path)
        return value


@dataclass
class Const(Spec):
    value: Any

    @property
    def desc(self):
        return repr(self.value)

    def check(self, value, path, warn):
        if type(value) is not type(self.value) or value != self.value:
            raise self.fail(value, path)
        return value


def _bounds(value, path, lo, hi, lo_open=False, hi_open=False):
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise SchemaError(path, f"must be {'>' if lo_open else '>='} {lo:g}, got {value:g}" if isinstance(lo, float)
                          else f"must be {'>' if lo_open else '>='} {lo}, got {value}")
    if hi is not None and (value >= hi if hi_open else value > hi):
        raise SchemaError(path, f"must be {'<' if hi_open else '<='} {hi}, got {value}")


@dataclass
class Int(Spec):
    lo: int | None = None
    hi: int | None = None
    desc = "an integer"

    def check(self, value, path, warn):
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(value, path)
        _bounds(value, path, self.lo, self.hi)
        return value


@dataclass
class Float(Spec):
    """A finite number (an integer is taken as a float) in [lo, hi] (lo excluded with lo_open, hi with hi_open)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    desc = "a number"

    def check(self, value, path, warn):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(value, path)
        value = float(value)
        if not math.isfinite(value):
            raise SchemaError(path, f"must be a finite number, got {value}")
        _bounds(value, path, None if self.lo is None else float(self.lo), self.hi, self.lo_open, self.hi_open)
        return value


@dataclass
class Str(Spec):
    """A string: one of ``choices``, or matching ``pattern``, at most ``max_len`` characters."""

    choices: tuple[str, ...] | None = None
    max_len: int = 256
    pattern: str | None = None
    nonempty: bool = False
    what: str = ""  # how the pattern reads in a message, e.g. "64 hexadecimal digits"

    @property
    def desc(self):
        if self.choices:
            return "one of " + ", ".join(self.choices)
        return f"a string of {self.what}" if self.what else "a string"

    def check(self, value, path, warn):
        if not isinstance(value, str):
            raise self.fail(value, path)
        if self.choices is not None and value not in self.choices:
            raise self.fail(value, path)
        if len(value) > self.max_len:
            raise SchemaError(path, f"is {len(value)} characters long, at most {self.max_len} allowed")
        if self.nonempty and not value:
            raise SchemaError(path, "must not be empty")
        if self.pattern is not None and not re.fullmatch(self.pattern, value):
            raise self.fail(value, path)
        return value


SHA256 = Str(pattern="[0-9a-f]{64}", what="64 lowercase hexadecimal digits (a SHA-256)")


@dataclass
class Nullable(Spec):
    inner: Spec

    @property
    def desc(self):
        return f"null or {self.inner.desc}"

    def check(self, value, path, warn):
        if value is None:
            return None
        try:
            return self.inner.check(value, path, warn)
        except SchemaError as e:
            if e.path == path and e.problem.startswith(f"must be {self.inner.desc},"):  # the wrong type: say null is fine
                raise self.fail(value, path) from None
            raise


@dataclass
class List(Spec):
    item: Spec
    min_len: int = 0
    max_len: int = 1024

    @property
    def desc(self):
        return f"a list of {self.item.desc.removeprefix('a ').removeprefix('an ')}s" if isinstance(
            self.item, (Int, Float, Str)) and not getattr(self.item, "choices", None) else "a list"

    def check(self, value, path, warn):
        if isinstance(value, tuple):
            value = list(value)
        if not isinstance(value, list):
            raise self.fail(value, path)
        if len(value) < self.min_len:
            raise SchemaError(path, f"has {len(value)} entries, at least {self.min_len} needed")
        if len(value) > self.max_len:
            raise SchemaError(path, f"has {len(value)} entries, at most {self.max_len} allowed")
        return [self.item.check(v, f"{path}[{i}]", warn) for i, v in enumerate(value)]


@dataclass
class Map(Spec):
    """An object with free keys (``key`` checks them) and values of one spec."""

    value: Spec
    key: Str = field(default_factory=lambda: Str(max_len=128))
    max_len: int = 256
    desc: str = "an object"  # "a table" in a TOML file

    def check(self, value, path, warn):
        if not isinstance(value, dict):
            raise self.fail(value, path)
        if len(value) > self.max_len:
            raise SchemaError(path, f"has {len(value)} entries, at most {self.max_len} allowed")
        out = {}
        for k, v in value.items():
            self.key.check(k, _join(path, str(k)), warn)
            out[k] = self.value.check(v, _join(path, k), warn)
        return out


@dataclass
class Obj(Spec):
    """An object with known fields. ``required`` fields must be there; ``checks`` run on the checked object
    and return None or (relative field path, problem) for constraints between fields."""

    fields: Mapping[str, Spec]
    required: tuple[str, ...] = ()
    unknown: str = "refuse"  # refuse | warn | allow
    checks: tuple[Callable[[dict], tuple[str, str] | None], ...] = ()
    desc: str = "an object"  # "a table" in a TOML file

    def check(self, value, path, warn):
        if not isinstance(value, dict):
            raise self.fail(value, path)
        extra = [k for k in value if k not in self.fields]
        if extra and self.unknown != "allow":
            allowed = ", ".join(self.fields)
            if self.unknown == "refuse":
                raise SchemaError(path, f": unknown key {_short(extra[0])} (allowed: {allowed})")
            for k in extra:
                warn(f"{_join(path, str(k))}: unknown field ignored (this consensus reads {allowed})")
        for name in self.required:
            if name not in value:
                raise SchemaError(_join(path, name), "is missing: it is required")
        out = dict(value)
        for name, spec in self.fields.items():
            if name in value:
                out[name] = spec.check(value[name], _join(path, name), warn)
        for rule in self.checks:
            bad = rule(out)
            if bad is not None:
                raise SchemaError(_join(path, bad[0]) if bad[0] else path, bad[1])
        return out


@dataclass
class Tagged(Spec):
    """One of several object specs, chosen by the string value of ``tag``."""

    tag: str
    variants: Mapping[str, Obj]
    desc = "an object"

    def check(self, value, path, warn):
        if not isinstance(value, dict):
            raise self.fail(value, path)
        if self.tag not in value:
            raise SchemaError(_join(path, self.tag), "is missing: it is required")
        t = value[self.tag]
        if not isinstance(t, str) or t not in self.variants:
            raise SchemaError(_join(path, self.tag), f"must be one of {', '.join(self.variants)}, got {_short(t)}")
        return self.variants[t].check(value, path, warn)


def validate(value: Any, spec: Spec, *, source: str = "", fix: str = "", root: str = "") -> Any:
    """``value`` checked against ``spec`` and normalized, or one ConsensusError:
    "{source}: {path} {problem}; {fix}" (``root`` prefixes every path, e.g. "train[1]")."""
    prefix = f"{source}: " if source else ""

    def warn(msg: str) -> None:
        warnings.warn(f"{prefix}{msg}", UnknownFieldWarning, stacklevel=4)

    try:
        return spec.check(value, root, warn)
    except SchemaError as e:
        where = e.path or "the top level"
        sep = " " if not e.problem.startswith(":") else ""
        raise ConsensusError(f"{prefix}{where}{sep}{e.problem}" + (f"; {fix}" if fix else "")) from None


def check_number(value, option: str, *, low: float | None = None, high: float | None = None, low_open: bool = False,
                 high_open: bool = False, integer: bool = False, hint: str = "") -> None:
    """An option given in Python (a config's field, a function's argument) checked as a file's field is: one
    ConsensusError naming ``option`` unless the value is a finite number (an integer where ``integer``) in range.
    A numpy scalar counts as its number."""
    if hasattr(value, "item") and hasattr(value, "dtype") and getattr(value, "shape", None) == () \
            and value.dtype.kind in "iuf":
        value = value.item()
    validate(value, Int(low, high) if integer else Float(low, high, low_open, high_open), root=option, fix=hint)


# --- typed tables: a dataclass's fields as a schema ---------------------------------------------------
def spec_of_type(tp) -> Spec:
    """The checker of a field's type hint (TOML has no null, so ``X | None`` is an X when given)."""
    origin = typing.get_origin(tp)
    if origin is types.UnionType:
        (inner,) = [a for a in typing.get_args(tp) if a is not type(None)]
        return spec_of_type(inner)
    if origin is list:
        return List(spec_of_type(typing.get_args(tp)[0]), max_len=1024)
    return {int: Int(), float: Float(), str: Str(max_len=MAX_PATH_LEN), bool: Bool(),
            dict: Map(Anything(), desc="a table")}[tp]


def build_dataclass(cls, table: Any, where: str, bounds: Mapping[str, Spec] | None = None, skip: tuple = ()):
    """``cls(**table)`` once the table holds its fields alone, each of its type (or within its spec in
    ``bounds``), the required ones present; unknown keys refused (a typo in a config would silently run
    something else). ``skip``: fields a table never sets."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in skip}
    spec = Obj({n: (bounds or {}).get(n) or spec_of_type(hints[n]) for n in fields},
               required=tuple(n for n, f in fields.items()
                              if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING),
               unknown="refuse", desc="a table")
    return cls(**validate(table, spec, root=where))
