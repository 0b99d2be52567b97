"""The syntax tree of a URScript program: what the parser builds and the interpreter runs."""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = [
    "Assign", "BinOp", "Block", "Call", "Const", "Expr", "ExprStmt", "FunctionDef", "Global",
    "If", "Index", "Join", "Kill", "ListLit", "Name", "Node", "PoseLit", "Program", "Return",
    "Run", "Simple", "Stmt", "UnaryOp", "While",
]  # fmt: skip


@dataclass(eq=False)
class Node:
    line: int


# ---------------------------------------------------------------- expressions


@dataclass(eq=False)
class Expr(Node):
    #: True when evaluating it may wait (it calls a user function or a waiting built-in).
    blocks: bool = field(default=False, init=False)


@dataclass(eq=False)
class Const(Expr):
    value: object


@dataclass(eq=False)
class Name(Expr):
    name: str


@dataclass(eq=False)
class ListLit(Expr):
    items: list[Expr]


@dataclass(eq=False)
class PoseLit(Expr):
    items: list[Expr]


@dataclass(eq=False)
class Index(Expr):
    target: Expr
    indices: list[Expr]


@dataclass(eq=False)
class UnaryOp(Expr):
    op: str
    operand: Expr


@dataclass(eq=False)
class BinOp(Expr):
    op: str
    left: Expr
    right: Expr


@dataclass(eq=False)
class Call(Expr):
    name: str
    args: list[Expr]
    kwargs: dict[str, Expr]


@dataclass(eq=False)
class Run(Expr):
    """``run thread_name()``: starts a thread, its value is the thread's handle."""

    name: str


# ---------------------------------------------------------------- statements


@dataclass(eq=False)
class Stmt(Node):
    #: True when running it may wait (a waiting expression, a join, or such a body).
    waits: bool = field(default=False, init=False)


Block = list[Stmt]


@dataclass(eq=False)
class Assign(Stmt):
    target: Expr  # Name or Index
    value: Expr
    scope: str | None = None  # "global" / "local" when declared here


@dataclass(eq=False)
class Global(Stmt):
    """``global x`` / ``local x`` without a value."""

    name: str
    scope: str


@dataclass(eq=False)
class ExprStmt(Stmt):
    expr: Expr


@dataclass(eq=False)
class If(Stmt):
    branches: list[tuple[Expr, Block]]
    orelse: Block


@dataclass(eq=False)
class While(Stmt):
    condition: Expr
    body: Block


@dataclass(eq=False)
class Return(Stmt):
    value: Expr | None


@dataclass(eq=False)
class Join(Stmt):
    handle: Expr


@dataclass(eq=False)
class Kill(Stmt):
    handle: Expr


@dataclass(eq=False)
class Simple(Stmt):
    """``halt``, ``break``, ``continue``, ``pass``, ``enter_critical``, ``exit_critical``."""

    word: str


@dataclass(eq=False)
class FunctionDef(Stmt):
    name: str
    params: list[tuple[str, Expr | None]]
    body: Block
    is_thread: bool


@dataclass(eq=False)
class Program(Node):
    functions: dict[str, FunctionDef]
    body: Block  # top-level statements (definitions hoisted into ``functions``)
    #: The first top-level ``def``: what a program of definitions only runs, as on the robot.
    entry: str | None = None
