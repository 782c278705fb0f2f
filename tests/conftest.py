"""Shared fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

from activegeo.data.build import build_dataset


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """Root of the ``tiny`` SynthGeo preset (seed 0), built once per test session."""
    root = tmp_path_factory.mktemp("tiny_dataset") / "tiny"
    return build_dataset("tiny", root, workers=1, seed=0, progress=False)
