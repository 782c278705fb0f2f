"""Open the policy a trained SFT or GRPO run serves."""

from __future__ import annotations

from pathlib import Path

from activegeo.models.checkpoint import model_dir, read_run_config
from activegeo.policy.policy import ActionPolicy

BEST_DIR = "best"
"""The selected policy of a run (by its val rule); the newest checkpoint stands in until then."""


def load_trained_policy(run: str | Path, device="cpu") -> tuple[ActionPolicy, dict]:
    """(selected policy in eval mode, the run's train config) of an SFT or GRPO run: the
    ``best`` folder, or the newest checkpoint when there is none yet."""
    run = Path(run)
    folder = run / BEST_DIR if (run / BEST_DIR).is_dir() else model_dir(run)
    return ActionPolicy.load(folder, device=device).eval(), read_run_config(run)
