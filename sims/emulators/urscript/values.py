"""URScript values in Python: numbers, booleans, strings, arrays (lists) and poses."""

from __future__ import annotations

import math
from typing import Any

from errloop.core.runtime.errors import DeviceError

__all__ = ["Pose", "ScriptRuntimeError", "binary", "copy_value", "render", "truth"]


class ScriptRuntimeError(DeviceError):
    """A runtime exception of the program: the controller stops it and reports the line."""

    def __init__(self, line: int, message: str) -> None:
        super().__init__(f"line {line}: {message}")
        self.line = line
        self.message = message


class Pose(list):
    """``p[x, y, z, rx, ry, rz]``: a list of six floats that knows it is a pose."""

    def __repr__(self) -> str:
        return "p" + render(list(self))


def copy_value(value: Any) -> Any:
    """URScript assigns arrays by value."""
    if isinstance(value, Pose):
        return Pose(value)
    if isinstance(value, list):
        return [copy_value(v) for v in value]
    return value


def truth(value: Any, line: int) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, int | float):
        return value != 0
    raise ScriptRuntimeError(line, f"expected a boolean, got {render(value)}")


def render(value: Any) -> str:
    """The text ``textmsg``/``to_str`` make of a value."""
    if isinstance(value, bool):
        return "True" if value else "False"
    if isinstance(value, Pose):
        return "p[" + ", ".join(render(v) for v in value) + "]"
    if isinstance(value, list):
        return "[" + ", ".join(render(v) for v in value) + "]"
    if isinstance(value, float):
        return f"{value:.6g}" if math.isfinite(value) else str(value)
    return str(value)


def _number(value: Any, op: str, line: int) -> float | int:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScriptRuntimeError(line, f"operator {op!r} needs numbers, got {render(value)}")
    return value


def _arith(op: str, a: float, b: float, line: int) -> float | int:
    if op == "+":
        return a + b
    if op == "-":
        return a - b
    if op == "*":
        return a * b
    if b == 0:
        raise ScriptRuntimeError(line, "division by zero")
    if op == "/":
        return a / b
    return math.fmod(a, b) if isinstance(a, float) or isinstance(b, float) else a % b


def binary(op: str, a: Any, b: Any, line: int) -> Any:
    """Arithmetic and comparisons (``and``/``or`` short-circuit in the interpreter)."""
    if op == "==":
        return _equal(a, b)
    if op == "!=":
        return not _equal(a, b)
    if op in ("<", ">", "<=", ">="):
        x, y = _number(a, op, line), _number(b, op, line)
        return {"<": x < y, ">": x > y, "<=": x <= y, ">=": x >= y}[op]
    if op == "xor":
        return truth(a, line) != truth(b, line)
    if op == "+" and isinstance(a, str) and isinstance(b, str):
        return a + b
    if isinstance(a, list) or isinstance(b, list):
        return _elementwise(op, a, b, line)
    return _arith(op, _number(a, op, line), _number(b, op, line), line)


def _elementwise(op: str, a: Any, b: Any, line: int) -> list:
    kind = Pose if isinstance(a, Pose) or isinstance(b, Pose) else list
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            raise ScriptRuntimeError(line, f"{op!r} on arrays of lengths {len(a)} and {len(b)}")
        return kind(binary(op, x, y, line) for x, y in zip(a, b, strict=True))
    if isinstance(a, list):
        return kind(binary(op, x, b, line) for x in a)
    return kind(binary(op, a, y, line) for y in b)


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, list) or isinstance(b, list) or isinstance(a, str) != isinstance(b, str):
        return False
    return bool(a == b)
