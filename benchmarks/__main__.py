"""Run the benchmarks: ``python -m benchmarks [NAME ...]`` (NAME = bench_<NAME>.py).

Each ``bench_*.py`` module has a ``main() -> None`` that prints its own table. Figures are
measured side by side in one run; nothing here is asserted by the tests.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    here = Path(__file__).parent
    names = argv or sorted(p.stem.removeprefix("bench_") for p in here.glob("bench_*.py"))
    for name in names:
        module = importlib.import_module(f"benchmarks.bench_{name}")
        print(f"\n## {name}\n", flush=True)
        module.main()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
