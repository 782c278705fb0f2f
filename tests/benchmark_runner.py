"""Running a ``benchmarks/`` script the way a user does, for the tests of its output."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).parents[1] / "benchmarks"


def run_benchmark(script: str, *args, check: bool = True) -> subprocess.CompletedProcess:
    """``python benchmarks/<script> <args>`` -> the finished process (text stdout and stderr);
    ``check`` raises on a non-zero exit."""
    return subprocess.run([sys.executable, str(BENCHMARKS / script), *map(str, args)],
                          capture_output=True, text=True, check=check)
