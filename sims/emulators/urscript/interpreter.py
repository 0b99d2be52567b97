"""Runs a parsed URScript program one controller cycle at a time, threads as on the robot.

Every thread (the main program and each ``run``) is a Python generator. In each cycle the
scheduler resumes the threads in the order they were started; a thread runs until it waits
(``sync()``, ``sleep()``, a move, ``join``) and continues in the next cycle. A thread that
runs on without waiting for :data:`STATEMENTS_PER_CYCLE` statements is an infinite loop:
a runtime exception, as is anything else the program gets wrong. A runtime exception stops
the program; :attr:`Interpreter.error` names the line.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, field
from typing import Any

from errloop.sims.emulators.urscript.parser import parse
from errloop.sims.emulators.urscript.syntax import (
    Assign,
    BinOp,
    Block,
    Call,
    Const,
    Expr,
    ExprStmt,
    FunctionDef,
    Global,
    If,
    Index,
    Join,
    Kill,
    ListLit,
    Name,
    Node,
    PoseLit,
    Program,
    Return,
    Run,
    Simple,
    Stmt,
    UnaryOp,
    While,
)  # fmt: skip
from errloop.sims.emulators.urscript.values import (
    Pose,
    ScriptRuntimeError,
    binary,
    copy_value,
    render,
    truth,
)

__all__ = ["STATEMENTS_PER_CYCLE", "Builtin", "Interpreter", "ScriptRuntimeError"]

#: Statements a thread may run in one cycle without waiting before it counts as stuck.
STATEMENTS_PER_CYCLE = 100_000

Wait = Generator[None, None, Any]


@dataclass(frozen=True)
class Builtin:
    """A built-in function: ``fn(line, *args, **kwargs)``; ``waits``: it is a generator."""

    fn: Callable[..., Any]
    waits: bool = False


class _Break(Exception):
    pass


class _Continue(Exception):
    pass


class _Return(Exception):
    def __init__(self, value: Any) -> None:
        self.value = value


class _Halt(Exception):
    pass


class _Killed(Exception):
    """A thread killed itself."""


@dataclass
class _Frame:
    names: dict[str, Any]
    local: set[str] = field(default_factory=set)
    results: dict[int, Any] = field(default_factory=dict)  # waited-for calls of one expression


@dataclass
class _Thread:
    handle: int
    name: str
    run: Iterator[None]
    line: int = 0
    done: bool = False


class Interpreter:
    """``Interpreter(source, builtins)``; :meth:`cycle` once per control cycle.

    ``builtins`` maps names to :class:`Builtin`; calling a name that is neither defined in
    the program nor there is a runtime exception naming the function and the line.
    """

    def __init__(self, source: str, builtins: dict[str, Builtin]) -> None:
        self.program: Program = parse(source)
        self.builtins = builtins
        self.globals: dict[str, Any] = {}
        self.error: ScriptRuntimeError | None = None
        self.finished = False
        self._threads: list[_Thread] = []
        self._next_handle = 1
        self._budget = STATEMENTS_PER_CYCLE
        # which functions may wait: the least fixpoint over the call graph, so a function
        # that never waits runs as a plain call (no generator per statement)
        self._function_waits = dict.fromkeys(self.program.functions, False)
        changed = True
        while changed:
            changed = False
            for fn in self.program.functions.values():
                waits = False
                for stmt in fn.body:
                    waits |= _mark(stmt, self._waits)
                if waits and not self._function_waits[fn.name]:
                    self._function_waits[fn.name] = changed = True
        for stmt in self.program.body:
            _mark(stmt, self._waits)
        body = self.program.body
        if not body and self.program.entry is not None:  # only definitions: run the first
            body = [ExprStmt(1, Call(1, self.program.entry, [], {}))]
            _mark(body[0], self._waits)
        self._spawn("main", self._exec_block(body, _Frame(self.globals)))
        #: Line of the statement each thread is at (``script_control_line``).
        self.line = 0

    # ------------------------------------------------------------------ scheduling

    @property
    def running(self) -> bool:
        return not self.finished

    def cycle(self) -> None:
        """Run every thread until it waits; the program ends when its main thread does."""
        if self.finished:
            return
        for thread in list(self._threads):
            if thread.done:
                continue
            self._budget = STATEMENTS_PER_CYCLE
            self._current = thread
            try:
                next(thread.run)
            except StopIteration:
                thread.done = True
            except _Halt:
                self.stop()
                return
            except ScriptRuntimeError as exc:
                self.error = exc
                self.stop()
                return
            except (_Break, _Continue) as exc:
                self.error = ScriptRuntimeError(
                    thread.line, f"{type(exc).__name__[1:].lower()} outside a loop"
                )
                self.stop()
                return
            except (_Return, _Killed):
                thread.done = True
            if thread.done and thread.handle == 1:
                self.stop()
                return
        self._threads = [t for t in self._threads if not t.done]

    def stop(self) -> None:
        """End the program: every thread is killed."""
        for thread in self._threads:
            thread.done = True
            close = getattr(thread.run, "close", None)
            if close is not None:
                close()
        self._threads = []
        self.finished = True

    def _spawn(self, name: str, body: Iterator[None]) -> int:
        handle = self._next_handle
        self._next_handle += 1
        self._threads.append(_Thread(handle, name, body))
        return handle

    def _thread(self, handle: Any, line: int) -> _Thread | None:
        if isinstance(handle, bool) or not isinstance(handle, int):
            raise ScriptRuntimeError(line, f"{render(handle)} is not a thread handle")
        for thread in self._threads:
            if thread.handle == handle:
                return thread
        return None

    # ------------------------------------------------------------------ statements

    def _exec_block(self, block: Block, frame: _Frame) -> Wait:
        for stmt in block:
            if stmt.waits:
                yield from self._exec(stmt, frame)
            else:
                self._run_now(stmt, frame)

    def _count(self, stmt: Stmt) -> None:
        self._current.line = self.line = stmt.line
        self._budget -= 1
        if self._budget < 0:
            raise ScriptRuntimeError(
                stmt.line, f"infinite loop: {STATEMENTS_PER_CYCLE} statements without a wait"
            )

    def _exec(self, stmt: Stmt, frame: _Frame) -> Wait:
        """A statement that may wait (the others run in :meth:`_run_now`, without generators)."""
        self._count(stmt)
        if isinstance(stmt, Assign):
            value = copy_value((yield from self._eval_waiting(stmt.value, frame)))
            self._assign(stmt, value, frame)
        elif isinstance(stmt, ExprStmt):
            yield from self._eval_waiting(stmt.expr, frame)
        elif isinstance(stmt, If):
            for condition, body in stmt.branches:
                if truth((yield from self._eval_waiting(condition, frame)), stmt.line):
                    yield from self._exec_block(body, frame)
                    break
            else:
                yield from self._exec_block(stmt.orelse, frame)
        elif isinstance(stmt, While):
            while truth((yield from self._eval_waiting(stmt.condition, frame)), stmt.line):
                try:
                    yield from self._exec_block(stmt.body, frame)
                except _Break:
                    break
                except _Continue:
                    continue
        elif isinstance(stmt, Return):
            raise _Return((yield from self._eval_waiting(stmt.value, frame)))  # type: ignore[arg-type]
        elif isinstance(stmt, Join):
            handle = self._eval(stmt.handle, frame)
            while (thread := self._thread(handle, stmt.line)) is not None and not thread.done:
                yield
        else:  # pragma: no cover - _mark marks no other statement as waiting
            raise ScriptRuntimeError(stmt.line, f"cannot run {type(stmt).__name__}")

    def _run_now(self, stmt: Stmt, frame: _Frame) -> None:
        self._count(stmt)
        if isinstance(stmt, Assign):
            self._assign(stmt, copy_value(self._eval(stmt.value, frame)), frame)
        elif isinstance(stmt, ExprStmt):
            self._eval(stmt.expr, frame)
        elif isinstance(stmt, If):
            for condition, body in stmt.branches:
                if truth(self._eval(condition, frame), stmt.line):
                    self._run_block(body, frame)
                    break
            else:
                self._run_block(stmt.orelse, frame)
        elif isinstance(stmt, While):
            while truth(self._eval(stmt.condition, frame), stmt.line):
                try:
                    self._run_block(stmt.body, frame)
                except _Break:
                    break
                except _Continue:
                    continue
        elif isinstance(stmt, Return):
            raise _Return(None if stmt.value is None else self._eval(stmt.value, frame))
        elif isinstance(stmt, Global):
            if stmt.scope == "global":
                self.globals.setdefault(stmt.name, 0)
                frame.local.discard(stmt.name)
            else:
                frame.local.add(stmt.name)
                frame.names.setdefault(stmt.name, 0)
        elif isinstance(stmt, Kill):
            thread = self._thread(self._eval(stmt.handle, frame), stmt.line)
            if thread is not None and not thread.done:
                thread.done = True
                if thread is self._current:
                    raise _Killed
                thread.run.close()  # type: ignore[attr-defined]
        elif isinstance(stmt, Simple):
            if stmt.word == "halt":
                raise _Halt
            if stmt.word == "break":
                raise _Break
            if stmt.word == "continue":
                raise _Continue
        else:  # pragma: no cover - the parser builds no other statement
            raise ScriptRuntimeError(stmt.line, f"cannot run {type(stmt).__name__}")

    def _run_block(self, block: Block, frame: _Frame) -> None:
        for stmt in block:
            self._run_now(stmt, frame)

    def _assign(self, stmt: Assign, value: Any, frame: _Frame) -> None:
        target = stmt.target
        if isinstance(target, Name):
            name = target.name
            if stmt.scope == "global":
                frame.local.discard(name)
                self._scope_of(name, frame, want_global=True)[name] = value
            elif stmt.scope == "local":
                frame.local.add(name)
                frame.names[name] = value
            else:
                self._scope_of(name, frame)[name] = value
            return
        assert isinstance(target, Index)
        container = self._eval(target.target, frame)
        *outer, last = [self._eval(i, frame) for i in target.indices]
        for i in outer:
            container = _element(container, i, stmt.line)
        if not isinstance(container, list):
            raise ScriptRuntimeError(stmt.line, f"cannot index {render(container)}")
        _element(container, last, stmt.line)
        container[int(last)] = value

    def _scope_of(self, name: str, frame: _Frame, want_global: bool = False) -> dict[str, Any]:
        if want_global:
            return self.globals
        if name in frame.local or name in frame.names:
            return frame.names
        return self.globals if name in self.globals else frame.names

    # ----------------------------------------------------------------- expressions

    def _eval_waiting(self, expr: Expr, frame: _Frame) -> Wait:
        """Evaluate ``expr``, first running (and waiting in) the calls inside it that wait."""
        if not expr.blocks:
            return self._eval(expr, frame)
        for call in _waiting_calls(expr):
            args = [self._eval(a, frame) for a in call.args]
            kwargs = {k: self._eval(v, frame) for k, v in call.kwargs.items()}
            frame.results[id(call)] = yield from self._call_waiting(call, args, kwargs)
        try:
            return self._eval(expr, frame)
        finally:
            frame.results.clear()

    def _call_waiting(self, call: Call, args: list[Any], kwargs: dict[str, Any]) -> Wait:
        fn = self.program.functions.get(call.name)
        if fn is not None:
            if fn.is_thread:
                raise ScriptRuntimeError(call.line, f"thread {call.name!r} is started with run")
            return (yield from self._call_user(fn, call, args, kwargs))
        builtin = self._builtin(call)
        if not builtin.waits:
            return self._invoke(builtin, call, args, kwargs)
        try:
            return (yield from builtin.fn(call.line, *args, **kwargs))
        except (TypeError, ValueError) as exc:
            raise _call_error(call, exc) from None

    def _call_user(self, fn: FunctionDef, call: Call, args: list[Any], kwargs: dict) -> Wait:
        names: dict[str, Any] = {}
        if len(args) > len(fn.params):
            raise ScriptRuntimeError(
                call.line, f"{fn.name}() takes {len(fn.params)} arguments, got {len(args)}"
            )
        for (pname, default), value in zip(
            fn.params, args + [_MISSING] * len(fn.params), strict=False
        ):
            if pname in kwargs:
                value = kwargs.pop(pname)
            if value is _MISSING:
                if default is None:
                    raise ScriptRuntimeError(call.line, f"{fn.name}() needs argument {pname!r}")
                value = self._eval(default, _Frame(self.globals))
            names[pname] = copy_value(value)
        if kwargs:
            raise ScriptRuntimeError(
                call.line, f"{fn.name}() has no argument {next(iter(kwargs))!r}"
            )
        frame = _Frame(names, set(names))
        try:
            yield from self._exec_block(fn.body, frame)
        except _Return as ret:
            return ret.value
        return None

    def _builtin(self, call: Call) -> Builtin:
        builtin = self.builtins.get(call.name)
        if builtin is None:
            raise ScriptRuntimeError(
                call.line, f"{call.name}() is not supported by this controller"
            )
        return builtin

    @staticmethod
    def _invoke(builtin: Builtin, call: Call, args: list[Any], kwargs: dict) -> Any:
        try:
            return builtin.fn(call.line, *args, **kwargs)
        except (TypeError, ValueError) as exc:
            raise _call_error(call, exc) from None

    def _eval(self, expr: Expr, frame: _Frame) -> Any:
        if isinstance(expr, Const):
            return expr.value
        if isinstance(expr, Name):
            if expr.name in frame.names:
                return frame.names[expr.name]
            if expr.name in self.globals:
                return self.globals[expr.name]
            raise ScriptRuntimeError(expr.line, f"variable {expr.name!r} is not defined")
        if isinstance(expr, BinOp):
            if expr.op == "and":
                return truth(self._eval(expr.left, frame), expr.line) and truth(
                    self._eval(expr.right, frame), expr.line
                )
            if expr.op == "or":
                return truth(self._eval(expr.left, frame), expr.line) or truth(
                    self._eval(expr.right, frame), expr.line
                )
            return binary(
                expr.op, self._eval(expr.left, frame), self._eval(expr.right, frame), expr.line
            )
        if isinstance(expr, UnaryOp):
            value = self._eval(expr.operand, frame)
            if expr.op == "not":
                return not truth(value, expr.line)
            return (
                binary("-", 0, value, expr.line)
                if not isinstance(value, list)
                else binary("*", value, -1, expr.line)
            )
        if isinstance(expr, Index):
            value = self._eval(expr.target, frame)
            for i in expr.indices:
                value = _element(value, self._eval(i, frame), expr.line)
            return value
        if isinstance(expr, ListLit):
            return [self._eval(i, frame) for i in expr.items]
        if isinstance(expr, PoseLit):
            items = [self._eval(i, frame) for i in expr.items]
            for v in items:
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise ScriptRuntimeError(expr.line, f"a pose holds numbers, got {render(v)}")
            return Pose(float(v) for v in items)
        if isinstance(expr, Run):
            fn = self.program.functions.get(expr.name)
            if fn is None or not fn.is_thread:
                raise ScriptRuntimeError(expr.line, f"{expr.name!r} is not a thread")
            return self._spawn(fn.name, self._exec_block(fn.body, _Frame({})))
        if isinstance(expr, Call):
            if id(expr) in frame.results:
                return frame.results[id(expr)]
            args = [self._eval(a, frame) for a in expr.args]
            kwargs = {k: self._eval(v, frame) for k, v in expr.kwargs.items()}
            fn = self.program.functions.get(expr.name)
            if fn is None:
                return self._invoke(self._builtin(expr), expr, args, kwargs)
            run = self._call_waiting(expr, args, kwargs)  # a function that never waits
            try:
                next(run)
            except StopIteration as done:
                return done.value
            raise AssertionError(f"{fn.name}() waited although it cannot")
        raise ScriptRuntimeError(expr.line, f"cannot evaluate {type(expr).__name__}")

    def _waits(self, call: Call) -> bool:
        if call.name in self.program.functions:
            return self._function_waits[call.name]
        builtin = self.builtins.get(call.name)
        return builtin is not None and builtin.waits


_MISSING = object()


def _element(container: Any, index: Any, line: int) -> Any:
    if not isinstance(container, list | str):
        raise ScriptRuntimeError(line, f"cannot index {render(container)}")
    if isinstance(index, bool) or not isinstance(index, int | float) or int(index) != index:
        raise ScriptRuntimeError(line, f"index must be an integer, got {render(index)}")
    if not 0 <= int(index) < len(container):
        raise ScriptRuntimeError(
            line, f"index {int(index)} out of range for an array of length {len(container)}"
        )
    return container[int(index)]


def _call_error(call: Call, exc: Exception) -> ScriptRuntimeError:
    text = str(exc)
    if isinstance(exc, TypeError) and "() " in text:  # the Python signature's complaint
        text = text.split("() ", 1)[1].replace("positional ", "")
    return ScriptRuntimeError(call.line, f"{call.name}(): {text}")


def _children(node: Node) -> list[Node]:
    if isinstance(node, BinOp):
        return [node.left, node.right]
    if isinstance(node, UnaryOp):
        return [node.operand]
    if isinstance(node, Index):
        return [node.target, *node.indices]
    if isinstance(node, ListLit | PoseLit):
        return list(node.items)
    if isinstance(node, Call):
        return [*node.args, *node.kwargs.values()]
    if isinstance(node, Assign):
        return [node.target, node.value]
    if isinstance(node, ExprStmt):
        return [node.expr]
    if isinstance(node, If):
        out: list[Node] = []
        for cond, body in node.branches:
            out += [cond, *body]
        return out + list(node.orelse)
    if isinstance(node, While):
        return [node.condition, *node.body]
    if isinstance(node, Return):
        return [] if node.value is None else [node.value]
    if isinstance(node, Join | Kill):
        return [node.handle]
    return []


def _mark(node: Node, waits: Callable[[Call], bool]) -> bool:
    """Set ``blocks`` on every expression under ``node``; True if any of them waits."""
    any_child = False
    for child in _children(node):
        any_child |= _mark(child, waits)
    if isinstance(node, Expr):
        node.blocks = any_child or (isinstance(node, Call) and waits(node))
        return node.blocks
    if isinstance(node, Stmt):
        node.waits = any_child or isinstance(node, Join)
        return node.waits
    return any_child


def _waiting_calls(expr: Expr) -> list[Call]:
    """The calls in ``expr`` that wait, innermost first (the order they are evaluated in)."""
    out: list[Call] = []
    for child in _children(expr):
        if isinstance(child, Expr) and child.blocks:
            out += _waiting_calls(child)
    if isinstance(expr, Call):
        out.append(expr)
    return out
