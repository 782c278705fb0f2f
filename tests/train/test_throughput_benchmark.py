"""benchmarks/train_throughput.py runs every stage on tiny data and reports positive FLOPs and times."""

from __future__ import annotations

import re

from benchmark_runner import run_benchmark


def test_the_throughput_benchmark_measures_every_stage_in_both_precisions(tiny_dataset):
    out = run_benchmark("train_throughput.py", "--data", tiny_dataset, "--steps", 1, "--batch-size", 2,
                        "--threads", 1).stdout.splitlines()
    rows = {line[:40].strip(): line[40:].split() for line in out[2:-1]}
    assert set(rows) == {"base step (stage 0, batch 2)", "the same, satellite embeddings cached",
                         "multi-view step (stage 1, batch 2)", "SFT step (batch 256)", "GRPO rollout batch (8 x 32)",
                         "batched evaluation (256 eps, 2 views)"}
    for name, (gflop, fp32_s, bf16_s, speedup, *utils) in rows.items():
        assert float(gflop) > 0 and float(fp32_s) > 0 and float(bf16_s) > 0, name
        ratio = float(fp32_s) / float(bf16_s)  # of seconds printed to 4 decimals: a few % off for ms steps
        assert abs(float(speedup.rstrip("x")) - ratio) <= 0.01 + 0.05 * ratio, name
        assert all(u.endswith("%") for u in utils), name
    assert re.fullmatch(r"base training step at the default precision \((fp32|bf16)\): [\d.]+% of the \1 "
                        r"matmul peak \(\d+ GFLOP/s\)", out[-1])
