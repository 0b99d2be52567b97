"""Every benchmark module imports and has a main() (they run with `make bench`, not in tests)."""

import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BENCHMARKS = sorted(p.stem for p in (ROOT / "benchmarks").glob("bench_*.py"))


@pytest.mark.parametrize("name", BENCHMARKS)
def test_benchmark_module_imports(name, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT))  # `python -m benchmarks` runs from the repository
    module = importlib.import_module(f"benchmarks.{name}")
    assert callable(module.main)
