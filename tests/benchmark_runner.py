"""Running a ``benchmarks/`` script the way a user does, for the tests of its output."""

from __future__ import annotations

import contextlib
import importlib
import subprocess
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).parents[1] / "benchmarks"


def run_benchmark(script: str, *args, check: bool = True) -> subprocess.CompletedProcess:
    """``python benchmarks/<script> <args>`` -> the finished process (text stdout and stderr);
    ``check`` raises on a non-zero exit."""
    return subprocess.run([sys.executable, str(BENCHMARKS / script), *map(str, args)],
                          capture_output=True, text=True, check=check)


@contextlib.contextmanager
def imported_benchmark(script: str):
    """The module of ``benchmarks/<script>.py``, importable while the block runs (a test's
    fixture body: ``with imported_benchmark("policy_signal") as m: yield m``)."""
    sys.path.insert(0, str(BENCHMARKS))
    try:
        yield importlib.import_module(script)
    finally:
        sys.path.remove(str(BENCHMARKS))
