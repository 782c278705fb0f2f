"""Determinism: the same seed gives the same dataset bytes and the same evaluation results."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from activegeo.cli.main import main
from activegeo.data.build import build_dataset


def test_two_builds_of_tiny_are_byte_identical(tiny_dataset, tmp_path, digests):
    # the fixture rendered in this process; this one in 2 worker processes
    again = build_dataset("tiny", tmp_path / "tiny", workers=2, seed=0, progress=False)
    got = digests(again)
    assert got == digests(tiny_dataset)  # the builder's .build records included
    assert len(got) > 500 and "manifest.json" in got


def _eval(tiny_dataset, localizer, policy: str, out: Path, seed: int = 0) -> tuple[dict, bytes]:
    assert main(["eval", "--localizer", str(localizer), "--data", str(tiny_dataset), "--split", "test",
                 "--policy", policy, "--seed", str(seed), "--max-episodes", "16", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    metrics.pop("seconds")  # wall time, the one field allowed to differ
    return metrics, (out / "episodes.jsonl").read_bytes()


@pytest.mark.parametrize("policy", ["sft", "random"])
def test_two_evaluations_give_the_same_metrics(tiny_dataset, rel_localizer, rel_sft, tmp_path, policy):
    name = str(rel_sft) if policy == "sft" else policy
    a = _eval(tiny_dataset, rel_localizer, name, tmp_path / "a")
    b = _eval(tiny_dataset, rel_localizer, name, tmp_path / "b")
    assert a == b
    assert a[0]["episodes"] > 0 and 0.0 <= a[0]["miou"] <= 1.0
    if policy == "random":  # the seed is what fixes the outcome
        assert _eval(tiny_dataset, rel_localizer, name, tmp_path / "c", seed=1)[1] != a[1]
