"""One vocabulary: each shared concept is defined once in the package."""

from __future__ import annotations

import ast
from pathlib import Path

import errloop

PACKAGE_ROOT = Path(errloop.__file__).resolve().parent.parent


def _package_modules() -> list[Path]:
    folders = ("core", "devices", "protocol", "sims", "ui", "cli")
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
