"""The layers flow one way (README "Layers"): every ``errloop`` import of every module is
checked against what its folder may import, so the diagram stays true.

``core`` <- ``devices`` <- ``sims``; ``protocol`` knows ``core`` and ``devices`` only (it
runs against either device set, so it names no simulator); ``ui`` knows ``core``,
``devices`` and ``protocol``; ``cli`` assembles everything. ``firmware`` runs on the cuff
board and imports nothing of the project; the drivers and emulators share its wire code.
Imports inside functions and under ``TYPE_CHECKING`` count as well: a lazy import is still
a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: What each layer may import besides itself.
MAY_IMPORT: dict[str, frozenset[str]] = {
    "firmware": frozenset(),
    "core": frozenset(),
    "devices": frozenset({"core", "firmware"}),
    "sims": frozenset({"core", "devices", "firmware"}),
    "protocol": frozenset({"core", "devices"}),
    "ui": frozenset({"core", "devices", "protocol"}),
    "testing": frozenset({"core", "devices", "sims", "firmware"}),
    "cli": frozenset({"core", "devices", "sims", "protocol", "ui", "firmware"}),
}

def _modules() -> list[tuple[str, str, Path]]:
    """(layer, dotted module name, path) of every module of the package."""
    found = []
    for layer in MAY_IMPORT:
        base = ROOT / layer if layer != "testing" else ROOT / "errloop" / "testing"
        for path in sorted(base.rglob("*.py")):
            rel = path.relative_to(base).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            found.append((layer, ".".join(["errloop", layer, *parts]), path))
    return found


def _imports(module: str, path: Path) -> set[str]:
    """Every module ``module`` imports, absolute and relative, at any depth of the code."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package[: len(package) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            names.add(base)
    return names


def _layer_of(name: str) -> str | None:
    parts = name.split(".")
    if parts[0] != "errloop" or len(parts) < 2:
        return None
    return parts[1] if parts[1] in MAY_IMPORT else None


def _violations() -> list[tuple[str, str]]:
    bad = []
    for layer, module, path in _modules():
        for name in sorted(_imports(module, path)):
            target = _layer_of(name)
            if target is not None and target != layer and target not in MAY_IMPORT[layer]:
                bad.append((module, name))
    return bad


def test_the_checker_sees_every_layer():
    layers = {layer for layer, _, _ in _modules()}
    assert {"core", "devices", "sims", "protocol", "ui", "cli", "firmware"} <= layers


def test_imports_follow_the_layers():
    bad = _violations()
    assert not bad, "imports against the layering (README 'Layers'):\n" + "\n".join(
        f"  {module} imports {name}: {module.split('.')[1]} may import "
        f"{', '.join(sorted(MAY_IMPORT[module.split('.')[1]])) or 'nothing of errloop'}"
        for module, name in bad
    )


@pytest.mark.parametrize(
    ("source", "module", "expected"),
    [
        ("from errloop.sims.devices import wiring\n", "errloop.protocol.x", "errloop.sims.devices"),
        ("def f():\n    import errloop.ui.server\n", "errloop.protocol.x", "errloop.ui.server"),
        ("from ..sims import camera\n", "errloop.devices.x", "errloop.sims"),
    ],
)
def test_the_checker_finds_lazy_and_relative_imports(tmp_path, source, module, expected):
    path = tmp_path / "x.py"
    path.write_text(source)
    names = _imports(module, path)
    assert expected in names
    layer = module.split(".")[1]
    assert _layer_of(expected) not in MAY_IMPORT[layer]
