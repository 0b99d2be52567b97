"""URScript source -> tokens, each with its line, so every later error can name the line.

URScript is line-oriented: a newline ends a statement, indentation means nothing, ``#``
starts a comment. Newlines inside brackets continue the statement.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from errloop.core.runtime.errors import DeviceError

__all__ = ["KEYWORDS", "ScriptSyntaxError", "Token", "tokenize"]

KEYWORDS = frozenset(
    {
        "def", "thread", "end", "if", "elif", "else", "while", "return", "global", "local",
        "run", "join", "kill", "and", "or", "xor", "not", "True", "False", "halt", "break",
        "continue", "enter_critical", "exit_critical", "pass",
    }
)  # fmt: skip


class ScriptSyntaxError(DeviceError, ValueError):
    """The program text is not URScript; the message names the line."""

    def __init__(self, line: int, message: str) -> None:
        super().__init__(f"line {line}: {message}")
        self.line = line


@dataclass(frozen=True)
class Token:
    kind: str  # NUMBER, STRING, NAME, KEYWORD, OP, NEWLINE, EOF
    text: str
    line: int


_TOKEN = re.compile(
    r"""
    (?P<space>[ \t\r\f]+|\\\n)
  | (?P<comment>\#[^\n]*)
  | (?P<newline>\n)
  | (?P<number>(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?)
  | (?P<string>"(?:[^"\\\n]|\\.)*"|'(?:[^'\\\n]|\\.)*')
  | (?P<name>[A-Za-z_][A-Za-z_0-9]*)
  | (?P<op>==|!=|<=|>=|\+=|-=|\*=|/=|[-+*/%<>=()\[\],:;])
    """,
    re.VERBOSE,
)


def tokenize(source: str) -> list[Token]:
    tokens: list[Token] = []
    line, pos, depth = 1, 0, 0
    while pos < len(source):
        m = _TOKEN.match(source, pos)
        if m is None:
            raise ScriptSyntaxError(line, f"unexpected character {source[pos]!r}")
        kind, text = m.lastgroup, m.group()
        pos = m.end()
        if kind == "newline":
            if depth == 0 and tokens and tokens[-1].kind != "NEWLINE":
                tokens.append(Token("NEWLINE", "\n", line))
            line += 1
        elif kind == "space":
            line += text.count("\n")
        elif kind == "comment":
            pass
        elif kind == "op" and text == ";":
            if tokens and tokens[-1].kind != "NEWLINE":
                tokens.append(Token("NEWLINE", ";", line))
        else:
            if kind == "op":
                if text in ("(", "["):
                    depth += 1
                elif text in (")", "]"):
                    depth = max(depth - 1, 0)
            if kind == "name" and text in KEYWORDS:
                kind = "keyword"
            tokens.append(Token(kind.upper(), text, line))
    if tokens and tokens[-1].kind != "NEWLINE":
        tokens.append(Token("NEWLINE", "\n", line))
    tokens.append(Token("EOF", "", tokens[-1].line if tokens else line))
    return tokens
