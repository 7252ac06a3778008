"""The sequence notation of design.md §1.

::

    sequence := unit ( "-" unit )*
    unit     := kind k [ "(" param ( "," param )* ")" ]
    kind     := "H" | "L"              (or any actuator letter a catalogue adds)
    k        := "1" | "2" | "3" | "4"  (or any unit type a catalogue adds)
    param    := ( "pivot" | "port" ) "=" number      # degrees

``format_sequence(parse_sequence(s))`` is canonical and stable: zero twists are
left out, ``pivot`` comes before ``port``, and numbers are written in their
shortest exact form (``90``, ``22.5``).

Angles here are in degrees, as people write them; :mod:`common.model.kinematics`
converts them to radians.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING

from common.fabric.exceptions import SequenceError

if TYPE_CHECKING:
    from common.model.catalogue import Catalogue

__all__ = [
    "Sequence",
    "Unit",
    "format_number",
    "format_sequence",
    "format_unit",
    "model_id",
    "parse_sequence",
    "parse_unit",
]

_DEFAULT_KINDS = ("H", "L")
_DEFAULT_UNIT_TYPES = (1, 2, 3, 4)
#: unit types whose output carries a link module, and so a port twist (eq. 6)
_DEFAULT_LINKED_TYPES = (3, 4)
_PARAMS = ("pivot", "port")
_UNIT_RE = re.compile(r"^\s*([A-Za-z]+)\s*(\S*?)\s*(?:\((.*)\))?\s*$", re.DOTALL)
_NUMBER_RE = re.compile(r"^[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?$")


@dataclass(frozen=True, slots=True)
class Unit:
    """One modular unit: a joint module of actuator ``kind`` mounted as unit type ``k``.

    ``pivot_deg`` is alpha_t2, the rotation about y at the unit's input (eq. 4);
    ``port_deg`` is alpha_t1, the rotation about x at the end of the link module
    (eq. 6), so it exists only on unit types that carry a link (3 and 4).
    """

    kind: str
    k: int
    pivot_deg: float = 0.0
    port_deg: float = 0.0

    def __str__(self) -> str:
        return format_unit(self)


@dataclass(frozen=True, slots=True)
class Sequence:
    """A serial chain of units, base first. Unit ``i`` (1-based) drives joint ``i``."""

    units: tuple[Unit, ...]

    @property
    def dof(self) -> int:
        return len(self.units)

    def __len__(self) -> int:
        return len(self.units)

    def __str__(self) -> str:
        return format_sequence(self)


def format_number(value: float) -> str:
    """Shortest exact decimal form: ``90``, ``-45``, ``22.5`` (never ``-0``)."""
    if value == 0:
        return "0"
    if float(value).is_integer() and abs(value) < 1e15:
        return str(int(value))
    return repr(float(value))


def format_unit(unit: Unit) -> str:
    params = []
    if unit.pivot_deg != 0:
        params.append(f"pivot={format_number(unit.pivot_deg)}")
    if unit.port_deg != 0:
        params.append(f"port={format_number(unit.port_deg)}")
    suffix = f"({','.join(params)})" if params else ""
    return f"{unit.kind}{unit.k}{suffix}"


def format_sequence(sequence: Sequence) -> str:
    return "-".join(format_unit(u) for u in sequence.units)


def model_id(sequence: Sequence) -> str:
    """A stable id of the arm: ``mod<n>-`` and 12 hex digits of the canonical string's SHA-256."""
    digest = hashlib.sha256(format_sequence(sequence).encode()).hexdigest()[:12]
    return f"mod{sequence.dof}-{digest}"


def _split_tokens(text: str) -> list[tuple[str, int]]:
    """Split at ``-`` outside parentheses, so ``pivot=-45`` stays whole.

    Returns (token text, character offset) pairs.
    """
    tokens: list[tuple[str, int]] = []
    depth = 0
    start = 0
    for i, ch in enumerate(text):
        if ch == "(":
            depth += 1
        elif ch == ")":
            depth -= 1
            if depth < 0:
                raise SequenceError(
                    f"unbalanced ')' at position {i}: expected '(' before it",
                    token=text[start : i + 1].strip(),
                    token_index=len(tokens) + 1,
                    position=i,
                )
        elif ch == "-" and depth == 0:
            tokens.append((text[start:i], start))
            start = i + 1
    if depth != 0:
        raise SequenceError(
            f"unclosed '(' in token {len(tokens) + 1} {text[start:].strip()!r}: expected ')'",
            token=text[start:].strip(),
            token_index=len(tokens) + 1,
            position=text.rfind("("),
        )
    tokens.append((text[start:], start))
    return tokens


def _allowed(
    catalogue: Catalogue | None,
) -> tuple[tuple[str, ...], tuple[int, ...], tuple[int, ...]]:
    if catalogue is None:
        return _DEFAULT_KINDS, _DEFAULT_UNIT_TYPES, _DEFAULT_LINKED_TYPES
    kinds = tuple(catalogue.actuators)
    types = tuple(sorted(catalogue.unit_types))
    linked = tuple(k for k in types if catalogue.unit_types[k].link is not None)
    return kinds, types, linked


def _describe_range(values: tuple[int, ...]) -> str:
    if values and list(values) == list(range(values[0], values[-1] + 1)) and len(values) > 2:
        return f"{values[0]}-{values[-1]}"
    return ", ".join(str(v) for v in values)


def _parse_token(raw: str, index: int, offset: int, catalogue: Catalogue | None) -> Unit:
    kinds, types, linked = _allowed(catalogue)
    token = raw.strip()
    where = f"token {index} {token!r}"

    def fail(message: str) -> SequenceError:
        return SequenceError(message, token=token, token_index=index, position=offset)

    if not token:
        return_hint = "a unit such as 'H1' or 'L4(port=30)'"
        raise fail(f"empty token {index} at position {offset}: expected {return_hint}")
    match = _UNIT_RE.match(raw)
    if match is None:
        raise fail(f"malformed {where} at position {offset}: expected KIND TYPE[(params)]")
    kind, type_text, params_text = match.group(1), match.group(2), match.group(3)
    if kind not in kinds:
        raise fail(f"unit kind {kind!r} in {where}: expected {' or '.join(kinds)}")
    if not type_text:
        raise fail(f"missing unit type in {where}: expected {_describe_range(types)}")
    if not type_text.isdigit() or int(type_text) not in types:
        raise fail(f"unit type {type_text} in {where}: expected {_describe_range(types)}")
    k = int(type_text)

    values: dict[str, float] = {}
    if params_text is not None:
        if not params_text.strip():
            raise fail(f"empty parameter list in {where}: expected pivot=DEG and/or port=DEG")
        for item in params_text.split(","):
            name, eq, value_text = item.partition("=")
            name, value_text = name.strip(), value_text.strip()
            if not eq:
                raise fail(f"parameter {item.strip()!r} in {where}: expected NAME=DEGREES")
            if name not in _PARAMS:
                raise fail(f"unknown parameter {name!r} in {where}: expected pivot or port")
            if name in values:
                raise fail(f"parameter {name!r} given twice in {where}: expected it once")
            if not _NUMBER_RE.match(value_text):
                raise fail(
                    f"value {value_text!r} of {name} in {where}: expected a number in degrees"
                )
            value = float(value_text)
            if not math.isfinite(value):
                raise fail(f"value {value_text!r} of {name} in {where}: expected a finite number")
            values[name] = value + 0.0  # normalise -0.0

    port = values.get("port", 0.0)
    if port != 0 and k not in linked:
        raise fail(
            f"port twist {format_number(port)} on unit type {k} in {where}: a port twist needs "
            f"a link module, expected unit type {' or '.join(str(t) for t in linked)}"
        )
    return Unit(kind=kind, k=k, pivot_deg=values.get("pivot", 0.0), port_deg=port)


def parse_unit(text: str, catalogue: Catalogue | None = None) -> Unit:
    """Parse one unit such as ``L4(port=30)``."""
    tokens = _split_tokens(text)
    if len(tokens) != 1:
        raise SequenceError(
            f"{text.strip()!r} holds {len(tokens)} units: expected exactly one", token=text
        )
    return _parse_token(tokens[0][0], 1, tokens[0][1], catalogue)


def parse_sequence(text: str, catalogue: Catalogue | None = None) -> Sequence:
    """Parse a sequence string. Raises :class:`SequenceError` naming the bad token.

    With a ``catalogue``, the actuator kinds and unit types it defines are accepted;
    without one, the paper's H/L and 1-4.
    """
    if not isinstance(text, str):
        raise SequenceError(f"sequence {text!r}: expected a string such as 'H1-H4-L4'")
    if not text.strip():
        raise SequenceError("empty sequence: expected units such as 'H1-H4-L4'", position=0)
    units = tuple(
        _parse_token(raw, i, offset, catalogue)
        for i, (raw, offset) in enumerate(_split_tokens(text), start=1)
    )
    return Sequence(units=units)
