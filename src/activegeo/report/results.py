"""Reading a run folder's evaluations (``RUN_DIR/eval/<name>/``) for the report.

Each evaluation folder holds ``metrics.json`` and ``episodes.jsonl`` as written by
``activegeo.eval.run.write_results``; rows are ordered by split (test, zeroshot, others),
prompt (P, B, L, P+B, P+L, B+L, P+B+L) and policy kind (baselines, learned, oracle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

from activegeo.utils.errors import UserError
from activegeo.utils.io import read_json, read_jsonl

SPLIT_ORDER = ("test", "zeroshot")
PROMPT_ORDER = ("P", "B", "L", "P+B", "P+L", "B+L", "P+B+L")
BASELINE_ORDER = ("passive", "fixed-", "random", "best-order")
REQUIRED_KEYS = ("split", "prompt", "policy", "episodes", "miou", "acc25", "acc50", "avg_views")


@dataclass
class Evaluation:
    """One evaluation folder: its metrics and (lazily) its per-episode rows."""

    name: str
    """Folder name under ``RUN_DIR/eval``."""
    path: Path
    metrics: dict

    @property
    def split(self) -> str:
        return str(self.metrics["split"])

    @property
    def prompt(self) -> str:
        return str(self.metrics["prompt"])

    @property
    def label(self) -> str:
        """Row name: metrics' ``label``, else the folder name."""
        return str(self.metrics.get("label") or self.name)

    @property
    def lam(self) -> float | None:
        """GRPO lambda of a learned policy, if the metrics give one."""
        lam = self.metrics.get("lam")
        return None if lam is None else float(lam)

    @property
    def kind(self) -> str:
        """``"oracle"``, ``"learned"`` or ``"baseline"`` (passive, fixed-k, random, best-order)."""
        if self.metrics["policy"] == "oracle":
            return "oracle"
        learned = self.metrics.get("learned", self.metrics.get("config", {}).get("learned"))
        return "learned" if learned or self.lam is not None else "baseline"

    @property
    def group(self) -> tuple[str, str]:
        return self.split, self.prompt

    @cached_property
    def episodes(self) -> list[dict]:
        """Rows of ``episodes.jsonl`` (EpisodeRecord.to_json), one per episode."""
        return read_jsonl(self.path / "episodes.jsonl")

    def sort_key(self) -> tuple:
        kind = {"baseline": 0, "learned": 1, "oracle": 2}[self.kind]
        policy = str(self.metrics["policy"])
        baseline = next((i for i, p in enumerate(BASELINE_ORDER) if policy.startswith(p)), len(BASELINE_ORDER))
        lam = -math.inf if self.lam is None else self.lam
        return (*group_key(self.group), kind, baseline, lam, self.label)


def group_key(group: tuple[str, str]) -> tuple:
    """Sort key of a (split, prompt) group: known splits and prompts first, in paper order."""
    split, prompt = group
    s = SPLIT_ORDER.index(split) if split in SPLIT_ORDER else len(SPLIT_ORDER)
    p = PROMPT_ORDER.index(prompt) if prompt in PROMPT_ORDER else len(PROMPT_ORDER)
    return s, split, p, prompt


def load_evaluations(run_dir: str | Path) -> list[Evaluation]:
    """Every ``RUN_DIR/eval/*/metrics.json``, in table order; none at all raises UserError."""
    eval_dir = Path(run_dir) / "eval"
    if not eval_dir.is_dir():
        raise UserError("no eval folder (run `activegeo eval --out RUN_DIR/eval/NAME` first)", eval_dir)
    evals = []
    for metrics_path in sorted(eval_dir.glob("*/metrics.json")):
        metrics = read_json(metrics_path)
        if not isinstance(metrics, dict):
            raise UserError("metrics.json is not a JSON object", metrics_path)
        missing = [k for k in REQUIRED_KEYS if k not in metrics]
        if missing:
            raise UserError(f"metrics.json lacks {', '.join(missing)}", metrics_path)
        evals.append(Evaluation(metrics_path.parent.name, metrics_path.parent, metrics))
    if not evals:
        raise UserError("eval folder holds no <name>/metrics.json", eval_dir)
    return sorted(evals, key=Evaluation.sort_key)


def gallery_source(evals: list[Evaluation]) -> Evaluation | None:
    """The evaluation the gallery shows: the best learned policy (highest mIoU, test split
    preferred), else the oracle, else None."""
    for kind in ("learned", "oracle"):
        pool = [e for e in evals if e.kind == kind]
        if pool:
            return max(pool, key=lambda e: (e.split == "test", e.metrics["miou"]))
    return None
