"""The validation toolkit of study files: one-line messages with the field path.

Every check raises :class:`~calib.errors.StudyError` with the file label, the
dotted field path, what was expected and what was found, and "did you mean"
for a misspelt key or choice.

A section whose keys are plain values is declared once as a table of
:class:`Field` rows; :func:`read_fields` validates a mapping against that
table and :mod:`calib.study.schema` turns the same table into JSON Schema, so
the validator and the published schema cannot drift apart.
"""

from __future__ import annotations

import difflib
import json
import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

from calib.errors import StudyError
from calib.lab import parse_number


class Ctx:
    """The file label every message starts with."""

    def __init__(self, label: str) -> None:
        self.label = label

    def at(self, path: str) -> str:
        return f"{self.label}: {path}" if path else self.label

    def fail(self, path: str, msg: str) -> StudyError:
        return StudyError(f"{self.at(path)} {msg}")


def join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def hint(word: str, choices: Iterable[str]) -> str:
    choices = list(choices)
    close = difflib.get_close_matches(word, choices, n=1, cutoff=0.6)
    if close:
        return f"; did you mean '{close[0]}'?"
    return f"; expected one of {', '.join(choices)}"


def type_name(value: Any) -> str:
    if value is None:
        return "nothing (null)"
    if isinstance(value, bool):
        return f"boolean {value}"
    if isinstance(value, (list, tuple)):
        return "a list"
    if isinstance(value, dict):
        return "a mapping"
    return f"{type(value).__name__} {value!r}"


def mapping(
    ctx: Ctx,
    node: Any,
    path: str,
    allowed: Iterable[str],
    required: Iterable[str] = (),
    hints: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    allowed = list(allowed)
    if not isinstance(node, dict):
        what = f"a mapping with keys {', '.join(allowed)}"
        raise StudyError(f"{ctx.at(path) if path else ctx.label + ': the top level'} must be {what}, got {type_name(node)}")
    for key in node:
        if not isinstance(key, str):
            raise ctx.fail(path, f"has a key {key!r} that is not a name; keys are {', '.join(allowed)}")
        if key not in allowed:
            if hints and key in hints:
                raise StudyError(f"{ctx.label}: {join(path, key)} is not allowed here; {hints[key]}")
            raise StudyError(f"{ctx.label}: unknown key {join(path, key)}{hint(key, allowed)}")
    for key in required:
        if key not in node or node[key] is None:
            raise StudyError(f"{ctx.label}: {join(path, key)} is required but missing")
    return node


def num(ctx: Ctx, value: Any, path: str, **kw: Any) -> float:
    return parse_number(value, ctx.at(path), **kw)  # type: ignore[return-value]


def opt_num(ctx: Ctx, node: Mapping[str, Any], key: str, path: str, default: Any, **kw: Any) -> Any:
    if key not in node or node[key] is None:
        return default
    return parse_number(node[key], ctx.at(join(path, key)), **kw)


def integer(ctx: Ctx, value: Any, path: str, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (
        isinstance(value, float) and not (math.isfinite(value) and value.is_integer())
    ):
        raise ctx.fail(path, f"must be an integer, got {type_name(value)}")
    v = int(value)
    if minimum is not None and v < minimum:
        raise ctx.fail(path, f"must be >= {minimum}, got {v}")
    return v


def boolean(ctx: Ctx, value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise ctx.fail(path, f"must be true or false, got {type_name(value)}")
    return value


def string(ctx: Ctx, value: Any, path: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ctx.fail(path, f"must be a non-empty string, got {type_name(value)}")
    return value.strip()


def label(ctx: Ctx, value: Any, path: str) -> str:
    """A name written as text or as a whole number (``replicate: 2``), as text."""
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value)
    if not isinstance(value, str) or not value.strip():
        raise ctx.fail(path, f"must be a non-empty name or a whole number, got {type_name(value)}")
    return value.strip()


def choice(ctx: Ctx, value: Any, path: str, choices: Iterable[str]) -> str:
    choices = list(choices)
    if not isinstance(value, str):
        raise ctx.fail(path, f"must be one of {', '.join(choices)}, got {type_name(value)}")
    if value not in choices:
        same_case = [c for c in choices if c.lower() == value.lower()]
        close = same_case or difflib.get_close_matches(value, choices, n=1, cutoff=0.6)
        tip = f"; did you mean '{close[0]}'?" if close else ""
        raise ctx.fail(path, f"must be one of {', '.join(choices)}, got '{value}'{tip}")
    return value


def listing(ctx: Ctx, value: Any, path: str) -> list:
    if not isinstance(value, list):
        raise ctx.fail(path, f"must be a list, got {type_name(value)}")
    return value


def angle(ctx: Ctx, value: Any, path: str) -> float:
    a = num(ctx, value, path, nonnegative=True)
    if not a < 90:
        raise ctx.fail(path, f"must be an angle in degrees below 90, got {a:g}")
    return a


def jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, sort_keys=True))


# --------------------------------------------------------------------------- declared fields


@dataclass(frozen=True)
class Field:
    """One plain-valued key of a section: its type, bounds and meaning.

    ``kind`` is ``number``, ``integer``, ``boolean``, ``string``, ``label``
    (a string or a whole number, kept as text), ``choice`` or ``angle``
    (degrees in [0, 90)). ``below`` is an exclusive upper bound
    of a number, ``why`` the reason quoted when it is broken. An ``integer``
    with ``choices`` also takes those words (``threads: auto``).
    """

    name: str
    kind: str
    doc: str
    required: bool = False
    positive: bool = False
    nonnegative: bool = False
    minimum: int | None = None
    below: float | None = None
    why: str = ""
    choices: tuple[str, ...] = ()

    def read(self, ctx: Ctx, value: Any, path: str) -> Any:
        """The validated value of this field (``value`` is not None)."""
        if self.kind == "number":
            x = num(ctx, value, path, positive=self.positive, nonnegative=self.nonnegative)
            if self.below is not None and not x < self.below:
                low = "0" if self.nonnegative else "-inf"
                why = f" ({self.why})" if self.why else ""
                raise ctx.fail(path, f"must be in [{low}, {self.below:g}){why}, got {x:g}")
            return x
        if self.kind == "integer":
            if self.choices and isinstance(value, str):  # an integer or one of these words
                if value in self.choices:
                    return value
                words = " or ".join(self.choices)
                raise ctx.fail(path, f"must be an integer{'' if self.minimum is None else f' >= {self.minimum}'} or {words}, "
                                     f"got '{value}'")
            return integer(ctx, value, path, self.minimum)
        if self.kind == "boolean":
            return boolean(ctx, value, path)
        if self.kind == "string":
            return string(ctx, value, path)
        if self.kind == "label":
            return label(ctx, value, path)
        if self.kind == "choice":
            return choice(ctx, value, path, self.choices)
        if self.kind == "angle":
            return angle(ctx, value, path)
        raise AssertionError(f"unknown field kind {self.kind!r}")  # a table of ours is wrong


def names(fields: Iterable[Field]) -> tuple[str, ...]:
    return tuple(f.name for f in fields)


def read_fields(
    ctx: Ctx,
    node: Any,
    path: str,
    fields: Iterable[Field],
    extra: Iterable[str] = (),
    hints: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """The given (non-null) keys of ``node`` read by their :class:`Field`; unknown keys refused.

    Args:
        extra: further allowed keys that the caller reads itself (returned as given).
        hints: messages for keys that belong elsewhere.
    """
    fields = list(fields)
    table = {f.name: f for f in fields}
    node = mapping(ctx, node, path, [*table, *extra], [f.name for f in fields if f.required], hints)
    out: dict[str, Any] = {}
    for key, value in node.items():
        if value is None:
            continue
        out[key] = table[key].read(ctx, value, join(path, key)) if key in table else value
    return out
