"""One vocabulary: each shared concept is defined once in the package, and fields typed
with an enum get its members in the code, never their recorded words (a device condition is
a :class:`~errloop.core.runtime.events.Condition`, a phase a ``SessionPhase`` /
``ControlState`` / ``MachineState``). The events still accept the words, since a recording
is read back through them, so only the source can tell; ``tests/core/test_event_labels.py``
checks that the recorded words stay the same."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import errloop

PACKAGE_ROOT = Path(errloop.__file__).resolve().parent.parent


def _package_modules() -> list[Path]:
    folders = ("core", "devices", "protocol", "sims", "ui", "cli", "errloop/testing")
    return sorted(p for folder in folders for p in (PACKAGE_ROOT / folder).rglob("*.py"))


def _top_level_assignments(path: Path, name: str) -> list[int]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    lines = []
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else []
        if isinstance(node, ast.AnnAssign):
            targets = [node.target]
        if isinstance(node, ast.ClassDef) and node.name == name:
            lines.append(node.lineno)
        lines += [node.lineno for t in targets if isinstance(t, ast.Name) and t.id == name]
    return lines


def test_cell_is_defined_once_in_core() -> None:
    where = {
        str(p.relative_to(PACKAGE_ROOT)): lines
        for p in _package_modules()
        if (lines := _top_level_assignments(p, "Cell"))
    }
    assert list(where) == ["core/learning/grids.py"], where


def test_every_cell_user_shares_the_one_definition() -> None:
    from errloop.core.learning.grids import Cell
    from errloop.core.robot import overlay
    from errloop.core.runtime import events
    from errloop.devices.ur import ur5_rtde

    assert events.Cell is Cell and overlay.Cell is Cell and ur5_rtde.Cell is Cell


#: Event -> its enum-typed fields.
ENUM_FIELDS = {"DeviceCondition": ("condition",), "PhaseChanged": ("phase", "previous")}


def _words(tree: ast.AST) -> list[tuple[int, str, str]]:
    """(line, event.field, word) of every string literal given to an enum-typed field."""
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        name = func.id if isinstance(func, ast.Name) else getattr(func, "attr", None)
        for keyword in node.keywords:
            if keyword.arg in ENUM_FIELDS.get(name, ()):
                found += [(c.lineno, f"{name}.{keyword.arg}", c.value)
                          for c in ast.walk(keyword.value)
                          if isinstance(c, ast.Constant) and isinstance(c.value, str)]
    return found


def test_enum_fields_get_enum_members() -> None:
    bad = [f"  {p.relative_to(PACKAGE_ROOT)}:{line}: {field}={word!r}"
           for p in _package_modules()
           for line, field, word in _words(ast.parse(p.read_text(encoding="utf-8")))]
    assert not bad, "recorded words where an enum member belongs:\n" + "\n".join(bad)


@pytest.mark.parametrize(("source", "expected"), [
    ('DeviceCondition(t=0.0, device="a", condition="ok")',
     [(1, "DeviceCondition.condition", "ok")]),
    ('ev.PhaseChanged(t=0.0, phase="training")', [(1, "PhaseChanged.phase", "training")]),
    ('DeviceCondition(t=0.0, device="a",\n condition="ok" if up else Condition.LINK_LOST)',
     [(2, "DeviceCondition.condition", "ok")]),
    ('DeviceCondition(t=0.0, device="a", condition=Condition.OK, detail="fine")', []),
    ('PhaseChanged(t=0.0, phase=SessionPhase.DONE, previous=None)', []),
])
def test_the_checker_finds_words_in_enum_fields(source: str,
                                                 expected: list[tuple[int, str, str]]) -> None:
    assert _words(ast.parse(source)) == expected
