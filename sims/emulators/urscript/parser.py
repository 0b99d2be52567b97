"""Tokens -> :class:`~.syntax.Program`: URScript's statements and expressions.

Definitions (``def``/``thread``) may be nested, as in ur_rtde's and Polyscope's programs;
like the controller, every one of them is visible to the whole program.
"""

from __future__ import annotations

from errloop.sims.emulators.urscript.lexer import ScriptSyntaxError, Token, tokenize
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
    PoseLit,
    Program,
    Return,
    Run,
    Simple,
    Stmt,
    UnaryOp,
    While,
)  # fmt: skip

__all__ = ["parse"]

_COMPARE = ("==", "!=", "<", ">", "<=", ">=")
_AUGMENTED = {"+=": "+", "-=": "-", "*=": "*", "/=": "/"}


def parse(source: str) -> Program:
    """Parse a whole program; raises :class:`ScriptSyntaxError` naming the line."""
    return _Parser(tokenize(source)).program()


class _Parser:
    def __init__(self, tokens: list[Token]) -> None:
        self.tokens = tokens
        self.i = 0
        self.functions: dict[str, FunctionDef] = {}
        self.nesting = 0
        self.entry: str | None = None

    # -- token helpers -----------------------------------------------------------------

    @property
    def tok(self) -> Token:
        return self.tokens[self.i]

    def peek(self, ahead: int = 1) -> Token:
        return self.tokens[min(self.i + ahead, len(self.tokens) - 1)]

    def at(self, text: str) -> bool:
        return self.tok.text == text and self.tok.kind in ("OP", "KEYWORD")

    def take(self, text: str | None = None, kind: str | None = None) -> Token:
        tok = self.tok
        if (text is not None and (tok.text != text or tok.kind in ("STRING", "NUMBER"))) or (
            kind is not None and tok.kind != kind
        ):
            want = repr(text) if text is not None else (kind or "").lower()
            got = "end of line" if tok.kind == "NEWLINE" else repr(tok.text or "end of program")
            raise ScriptSyntaxError(tok.line, f"expected {want}, found {got}")
        self.i += 1
        return tok

    def end_of_statement(self) -> None:
        """A statement ends at a newline, or where the next one starts on the same line.

        The controller's parser reads ``x = 1    y = 2`` as two statements and continues an
        expression on the next line (ur_rtde's script relies on both); so does this one.
        """
        if self.tok.kind == "NEWLINE":
            self.i += 1
        elif self.tok.kind in ("OP",) and self.tok.text not in ("(", "[", "-", "+"):
            got = repr(self.tok.text)
            raise ScriptSyntaxError(self.tok.line, f"expected end of line, found {got}")

    def skip_newlines(self) -> None:
        while self.tok.kind == "NEWLINE":
            self.i += 1

    # -- statements ----------------------------------------------------------------------

    def program(self) -> Program:
        body = self.block(("",), top=True)
        return Program(1, self.functions, body, self.entry)

    def block(self, enders: tuple[str, ...], top: bool = False) -> Block:
        body: Block = []
        while True:
            self.skip_newlines()
            if self.tok.kind == "EOF":
                if top:
                    return body
                raise ScriptSyntaxError(self.tok.line, f"missing {enders[0]!r}: program ended")
            if self.tok.kind == "KEYWORD" and self.tok.text in enders:
                return body
            stmt = self.statement()
            if stmt is not None:
                body.append(stmt)

    def statement(self) -> Stmt | None:
        tok = self.tok
        if tok.kind == "KEYWORD":
            word = tok.text
            if word in ("def", "thread"):
                self.definition()
                return None
            if word == "if":
                return self.if_statement()
            if word == "while":
                self.take("while")
                cond = self.expression()
                self.take(":")
                self.end_of_statement()
                body = self.block(("end",))
                self.take("end")
                self.end_of_statement()
                return While(tok.line, cond, body)
            if word == "return":
                self.take("return")
                value = None if self.tok.kind == "NEWLINE" else self.expression()
                self.end_of_statement()
                return Return(tok.line, value)
            if word in ("global", "local"):
                self.take(word)
                name = self.take(kind="NAME").text
                if self.at("="):
                    self.take("=")
                    value = self.expression()
                    self.end_of_statement()
                    return Assign(tok.line, Name(tok.line, name), value, word)
                self.end_of_statement()
                return Global(tok.line, name, word)
            if word in ("join", "kill"):
                self.take(word)
                handle = self.expression()
                self.end_of_statement()
                return (Join if word == "join" else Kill)(tok.line, handle)
            if word in ("halt", "break", "continue", "pass", "enter_critical", "exit_critical"):
                self.take(word)
                self.end_of_statement()
                return Simple(tok.line, word)
            if word not in ("run", "not", "True", "False"):
                raise ScriptSyntaxError(tok.line, f"unexpected {word!r}")
        expr = self.expression()
        if self.tok.text in _AUGMENTED and self.tok.kind == "OP":
            op = _AUGMENTED[self.take().text]
            value = self.expression()
            self.end_of_statement()
            self._check_target(expr)
            return Assign(tok.line, expr, BinOp(tok.line, op, expr, value))
        if self.at("="):
            self.take("=")
            value = self.expression()
            self.end_of_statement()
            self._check_target(expr)
            return Assign(tok.line, expr, value)
        self.end_of_statement()
        return ExprStmt(tok.line, expr)

    @staticmethod
    def _check_target(expr: Expr) -> None:
        if not isinstance(expr, Name | Index):
            raise ScriptSyntaxError(expr.line, "can only assign to a variable or an element")

    def definition(self) -> None:
        kw = self.take()
        name_tok = self.take(kind="NAME")
        self.take("(")
        params: list[tuple[str, Expr | None]] = []
        while not self.at(")"):
            pname = self.take(kind="NAME").text
            default = None
            if self.at("="):
                self.take("=")
                default = self.expression()
            params.append((pname, default))
            if not self.at(")"):
                self.take(",")
        self.take(")")
        self.take(":")
        self.end_of_statement()
        self.nesting += 1
        body = self.block(("end",))
        self.nesting -= 1
        self.take("end")
        self.end_of_statement()
        if kw.text == "def" and self.nesting == 0 and self.entry is None:
            self.entry = name_tok.text
        if kw.text == "thread" and params:
            raise ScriptSyntaxError(kw.line, f"thread {name_tok.text!r} cannot take arguments")
        if name_tok.text in self.functions:
            raise ScriptSyntaxError(name_tok.line, f"{name_tok.text!r} is defined twice")
        self.functions[name_tok.text] = FunctionDef(
            kw.line, name_tok.text, params, body, kw.text == "thread"
        )

    def if_statement(self) -> If:
        line = self.take("if").line
        branches: list[tuple[Expr, Block]] = []
        cond = self.expression()
        self.take(":")
        self.end_of_statement()
        branches.append((cond, self.block(("elif", "else", "end"))))
        orelse: Block = []
        while self.at("elif"):
            self.take("elif")
            cond = self.expression()
            self.take(":")
            self.end_of_statement()
            branches.append((cond, self.block(("elif", "else", "end"))))
        if self.at("else"):
            self.take("else")
            self.take(":")
            self.end_of_statement()
            orelse = self.block(("end",))
        self.take("end")
        self.end_of_statement()
        return If(line, branches, orelse)

    # -- expressions (lowest precedence first) ---------------------------------------------

    def expression(self) -> Expr:
        return self.or_expr()

    def or_expr(self) -> Expr:
        left = self.and_expr()
        while self.at("or") or self.at("xor"):
            op = self.take()
            left = BinOp(op.line, op.text, left, self.and_expr())
        return left

    def and_expr(self) -> Expr:
        left = self.not_expr()
        while self.at("and"):
            op = self.take()
            left = BinOp(op.line, "and", left, self.not_expr())
        return left

    def not_expr(self) -> Expr:
        if self.at("not"):
            op = self.take()
            return UnaryOp(op.line, "not", self.not_expr())
        return self.comparison()

    def comparison(self) -> Expr:
        left = self.additive()
        while self.tok.kind == "OP" and self.tok.text in _COMPARE:
            op = self.take()
            left = BinOp(op.line, op.text, left, self.additive())
        return left

    def additive(self) -> Expr:
        left = self.term()
        while self.at("+") or self.at("-"):
            op = self.take()
            left = BinOp(op.line, op.text, left, self.term())
        return left

    def term(self) -> Expr:
        left = self.unary()
        while self.at("*") or self.at("/") or self.at("%"):
            op = self.take()
            left = BinOp(op.line, op.text, left, self.unary())
        return left

    def unary(self) -> Expr:
        if self.at("-") or self.at("+"):
            op = self.take()
            operand = self.unary()
            return operand if op.text == "+" else UnaryOp(op.line, "-", operand)
        return self.postfix()

    def postfix(self) -> Expr:
        expr = self.primary()
        while self.at("["):
            line = self.take("[").line
            indices = self.items("]")
            if not indices:
                raise ScriptSyntaxError(line, "empty index")
            expr = Index(line, expr, indices)
        return expr

    def items(self, closer: str) -> list[Expr]:
        out: list[Expr] = []
        while not self.at(closer):
            out.append(self.expression())
            if not self.at(closer):
                self.take(",")
        self.take(closer)
        return out

    def primary(self) -> Expr:
        self.skip_newlines()  # an expression may continue on the next line
        tok = self.tok
        if tok.kind == "NUMBER":
            self.i += 1
            text = tok.text
            is_float = any(c in text for c in ".eE")
            return Const(tok.line, float(text) if is_float else int(text))
        if tok.kind == "STRING":
            self.i += 1
            return Const(tok.line, _unquote(tok.text))
        if tok.kind == "KEYWORD" and tok.text in ("True", "False"):
            self.i += 1
            return Const(tok.line, tok.text == "True")
        if tok.kind == "KEYWORD" and tok.text == "run":
            self.take("run")
            name = self.take(kind="NAME").text
            self.take("(")
            self.take(")")
            return Run(tok.line, name)
        if self.at("("):
            self.take("(")
            inner = self.expression()
            self.take(")")
            return inner
        if self.at("["):
            self.take("[")
            return ListLit(tok.line, self.items("]"))
        if tok.kind == "NAME":
            self.i += 1
            nxt = self.tok
            if tok.text == "p" and nxt.text == "[" and nxt.kind == "OP" and self._pose_ahead():
                self.take("[")
                items = self.items("]")
                if len(items) != 6:
                    raise ScriptSyntaxError(tok.line, f"a pose has 6 values, got {len(items)}")
                return PoseLit(tok.line, items)
            if nxt.text == "(" and nxt.kind == "OP":
                self.take("(")
                args: list[Expr] = []
                kwargs: dict[str, Expr] = {}
                while not self.at(")"):
                    if (
                        self.tok.kind == "NAME"
                        and self.peek().text == "="
                        and self.peek().kind == "OP"
                    ):
                        key = self.take().text
                        self.take("=")
                        kwargs[key] = self.expression()
                    elif kwargs:
                        raise ScriptSyntaxError(
                            self.tok.line, "positional argument after a named one"
                        )
                    else:
                        args.append(self.expression())
                    if not self.at(")"):
                        self.take(",")
                self.take(")")
                return Call(tok.line, tok.text, args, kwargs)
            return Name(tok.line, tok.text)
        got = "end of line" if tok.kind == "NEWLINE" else repr(tok.text or "end of program")
        raise ScriptSyntaxError(tok.line, f"expected a value, found {got}")

    def _pose_ahead(self) -> bool:
        """``p[`` opens a pose unless it indexes a variable p (``p[0]``): a pose has commas."""
        depth, j = 0, self.i
        while j < len(self.tokens):
            t = self.tokens[j]
            if t.kind == "OP" and t.text in "([":
                depth += 1
            elif t.kind == "OP" and t.text in ")]":
                depth -= 1
                if depth == 0:
                    return False
            elif t.kind == "OP" and t.text == "," and depth == 1:
                return True
            elif t.kind in ("NEWLINE", "EOF"):
                return False
            j += 1
        return False


def _unquote(text: str) -> str:
    body = text[1:-1]
    return body.encode("latin-1", "backslashreplace").decode("unicode_escape")
